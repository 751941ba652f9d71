import pytest
import yaml

from onlinepg_ti.config import load_config, parse_override
from onlinepg_ti.errors import ConfigError


def test_defaults_are_the_papers_settings():
    cfg = load_config()
    assert cfg.mapping.keyframe_every == 20
    assert cfg.window.size == 12 and cfg.window.step == 7
    assert cfg.grid.voxel_size == pytest.approx(0.03)
    assert cfg.mapping.alpha == pytest.approx(0.9)
    assert cfg.clustering.lambda1 == pytest.approx(1.5) and cfg.clustering.lambda2 == pytest.approx(0.8)
    m = cfg.mapping
    assert (m.lr.position, m.lr.opacity, m.lr.scale, m.lr.color, m.lr.rotation) == (0.00015, 0.05, 0.001, 0.001, 0.01)
    assert m.iterations == 20 and m.history_keyframes == 5
    assert m.insert.every == 0 and not m.gap_history  # keyframes alone insert and are optimised on
    assert cfg.runtime.arch == "cpu"


def test_yaml_then_overrides(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("grid:\n  voxel_size: 0.05\ninput:\n  stride: 3\n")
    cfg = load_config([str(f)], ["input.stride=4", "clustering.cues=[O, X]"])
    assert cfg.grid.voxel_size == 0.05 and cfg.input.stride == 4 and cfg.clustering.cues == ["O", "X"]


def test_packaged_configs_resolve_by_name():
    assert load_config(["scannet.yaml"]).eval.exclude_classes == ["otherfurniture"]
    assert load_config(["replica.yaml"]).input.format == "replica"
    assert load_config(["fast.yaml"]).input.stride == 2


@pytest.mark.parametrize("bad, words", [
    ("grid.voxelsize=0.1", "unknown key grid.voxelsize"),
    ("nosuch.key=1", "unknown section"),
    ("input.stride=abc", "must be an integer"),
    ("runtime.arch=tpu", "must be one of"),
    ("grid.voxel_size=-1", "voxel_size must be > 0"),
    ("raster.backward=bins", "must be one of"),
    ("mapping.insert.shape=sphere", "mapping.insert.shape must be one of surface, isotropic"),
    ("mapping.insert.stretch_clearance=-1", "mapping.insert.stretch_clearance must be >= 0"),
    ("mapping.insert.every=-1", "mapping.insert.every must be >= 0"),
    ("mapping.insert=3", "section 'mapping.insert' must be a mapping"),
    ("mapping.insert.strid=3", "unknown key mapping.insert.strid"),
    ("mapping.render_scale=big", "must be auto or a number"),
    ("mapping.gap_history=true", "gap_history needs mapping.insert.every > 0"),
    ("raster.near=0", "raster.near must be > 0"),
    ("raster.splat_depth=plane", "must be one of"),
    ("raster.bin_cull=circle", "must be one of"),
    ("mapping.depth.render=surface", "must be one of"),  # an output reading only: it has no backward
    ("mapping.depth.surface_band=-0.1", "mapping.depth.surface_band and surface_band_rel must be >= 0"),
    ("novalue", "expected key=value"),
])
def test_bad_overrides_are_clear(bad, words):
    with pytest.raises(ConfigError, match=words):
        load_config([], [bad])


def test_missing_config_file_named(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config([str(tmp_path / "nope.yaml")])


def test_parse_override_types():
    assert parse_override("a.b=0.5") == {"a": {"b": 0.5}}
    assert parse_override("a.b=true") == {"a": {"b": True}}
    assert parse_override("a.b=[1, 2]") == {"a": {"b": [1, 2]}}
    assert parse_override("a.b.c=2") == {"a": {"b": {"c": 2}}}


def test_nested_sections_read_from_yaml_and_set():
    """``mapping.insert`` and its siblings are sections: set from a YAML file's nested mapping or ``--set
    a.b.c=v``, the later source winning, and dumped nested."""
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "c.yaml"
        f.write_text("mapping:\n  insert:\n    stride: 3\n    shape: isotropic\n  cull:\n    depth: false\n")
        cfg = load_config([str(f)], ["mapping.insert.stride=6"])
    assert (cfg.mapping.insert.stride, cfg.mapping.insert.shape, cfg.mapping.cull.depth) == (6, "isotropic", False)
    assert cfg.mapping.cull.occlusion and cfg.mapping.insert.every == 0  # the rest keep their defaults
    assert cfg.to_dict()["mapping"]["insert"]["stride"] == 6


def test_the_flat_names_before_nesting_still_read(tmp_path):
    """A config file or a run's config.yaml written with the flat mapping and clustering names
    (``insert_stride``, ``depth_cull``, ``lr_position``, ``vis_stride``, ...) reads into the nested places; giving both names in one file is an error."""
    from onlinepg_ti.config import RENAMED, Config, flatten, load_run_config

    new_paths = set(flatten(Config().to_dict()))
    assert set(RENAMED.values()) <= new_paths and not set(RENAMED) & new_paths
    old = {"mapping": {"insert_stride": 3, "depth_cull": False, "lr_position": 0.0003, "free_space_prune": "none",
                       "keyframe_every": 10}}
    (tmp_path / "config.yaml").write_text(yaml.safe_dump({**old, "run": {"dataset": "x"}}))
    cfg, extra = load_run_config(tmp_path / "config.yaml")
    m = cfg.mapping
    assert (m.insert.stride, m.cull.depth, m.lr.position, m.prune.free_space, m.keyframe_every) == (3, False, 0.0003,
                                                                                                   "none", 10)
    assert extra == {"dataset": "x"}
    assert load_config([], ["mapping.depth_eval=median"]).mapping.depth.eval == "median"
    c = load_config([], ["clustering.vis_stride=2", "clustering.min_pixels=50"]).clustering
    assert (c.visibility.stride, c.segments.min_pixels) == (2, 50)
    (tmp_path / "both.yaml").write_text("mapping:\n  insert_stride: 3\n  insert:\n    stride: 4\n")
    with pytest.raises(ConfigError, match="same setting"):
        load_config([str(tmp_path / "both.yaml")])


def test_choices_come_from_the_types():
    """Validation and the CLI's choices read one list per setting, its Literal type."""
    from onlinepg_ti.cli import build_parser
    from onlinepg_ti.config import choices

    assert choices("runtime.arch") == ("cpu", "cuda", "vulkan", "auto")
    assert choices("mapping.depth.eval") == ("normalized", "expected", "median", "surface")
    assert choices("mapping.render_scale") is None and choices("grid.voxel_size") is None  # numbers
    with pytest.raises(KeyError):
        choices("mapping.insert_stride")
    run = build_parser()._subparsers._group_actions[0].choices["run"]
    arch = next(a for a in run._actions if "--arch" in a.option_strings)
    assert tuple(arch.choices) == choices("runtime.arch")
    for value in choices("raster.backward"):
        assert load_config([], [f"raster.backward={value}"]).raster.backward == value


def test_dump_roundtrip(tmp_path):
    from onlinepg_ti.config import dump_config

    cfg = load_config([], ["grid.voxel_size=0.04"])
    dump_config(cfg, tmp_path / "cfg.yaml")
    again = load_config([str(tmp_path / "cfg.yaml")])
    assert again == cfg
    assert yaml.safe_load((tmp_path / "cfg.yaml").read_text())["grid"]["voxel_size"] == 0.04


def test_peak_rss_counts_this_process_not_the_parent():
    import subprocess
    import sys

    import numpy as np

    from onlinepg_ti.pipeline import peak_rss_mb

    big = np.ones(600 * 2 ** 20 // 8)  # 600 MiB resident here, in the parent
    code = "from onlinepg_ti.pipeline import peak_rss_mb; print(peak_rss_mb())"
    child = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert peak_rss_mb() > 600 and child < 400, (peak_rss_mb(), child)
    del big


def test_raster_section_reaches_the_rasterizer():
    """`--set raster.*` picks the rasterizer's schedules; auto leaves each arch its own."""
    from onlinepg_ti.raster.rasterizer import RasterConfig

    r = RasterConfig.from_settings(load_config([], ["raster.backward=tiles", "raster.near=0.05"]).raster)
    assert (r.schedule, r.near, r.forward, r.sort) == ("tiles", 0.05, "auto", "auto")
    assert r.resolved_schedule() == "tiles"
    assert RasterConfig.from_settings(load_config().raster) == RasterConfig()
    assert RasterConfig.from_settings(load_config([], ["raster.splat_depth=affine"]).raster).affine
    assert not RasterConfig().affine  # the centre depth is the default
    with pytest.raises(ValueError, match="splat_depth"):
        RasterConfig(splat_depth="plane")
    assert RasterConfig.from_settings(load_config([], []).raster).bin_cull == "ellipse"  # the default
    assert RasterConfig.from_settings(load_config([], ["raster.bin_cull=box"]).raster).bin_cull == "box"
    with pytest.raises(ValueError, match="bin_cull"):
        RasterConfig(bin_cull="circle")


# -- layout defaults (issue 29) -----------------------------------------------------------------------
def _layered(argv, capsys):
    from onlinepg_ti.cli import _overrides, _with_layout_defaults, build_parser

    args = build_parser().parse_args([str(a) for a in argv])
    cfg = _with_layout_defaults(args, load_config(args.config, _overrides(args)))
    return cfg, capsys.readouterr().err


def test_layout_defaults_apply_to_a_replica_folder_printed_and_overridable(tmp_path, capsys):
    from fixtures import write_replica

    rep = write_replica(tmp_path / "rep")
    cfg, err = _layered(["run", rep, "--out", tmp_path / "o"], capsys)
    assert cfg.grid.max_depth == 8.0 and cfg.input.format == "replica"
    assert "layout defaults" in err and "replica.yaml" in err and "grid.max_depth=8.0" in err
    cfg, _ = _layered(["run", rep, "--out", tmp_path / "o", "--set", "grid.max_depth=5"], capsys)
    assert cfg.grid.max_depth == 5.0  # the user's --set wins over the layout's file
    cfg, err = _layered(["run", rep, "--out", tmp_path / "o", "--set", "input.layout_defaults=false"], capsys)
    assert cfg.grid.max_depth == load_config().grid.max_depth and "layout defaults" not in err


def test_scannet_protocol_only_with_scannet_ground_truth(tmp_path, capsys):
    from fixtures import write_scannet

    from onlinepg_ti.config import layout_config

    scene = write_scannet(tmp_path / "scene0000_00")
    assert layout_config(str(scene)) is None  # no GT: nothing to evaluate, nothing to change
    (scene / "gt").mkdir()
    (scene / "gt" / "points.ply").write_bytes(b"")
    assert layout_config(str(scene)) is None  # points.ply GT keeps every class
    (scene / "gt" / "points.ply").unlink()
    (scene / "scene0000_00_vh_clean_2.labels.ply").write_bytes(b"")
    assert layout_config(str(scene)) == "scannet.yaml"
    cfg, err = _layered(["eval", tmp_path / "run", "--gt", scene], capsys)
    assert cfg.eval.exclude_classes == ["otherfurniture"] and "scannet.yaml" in err


def test_paper_config_is_one_switch_from_the_defaults():
    """``--config paper.yaml`` is the paper's method exactly: it changes the output instance layer, eq. 12's
    features (each window's F_l) and the optimisation's resolution (the input's) only."""
    d, p = load_config().to_dict(), load_config(["paper.yaml"]).to_dict()
    diff = {(s, k) for s in d for k in d[s] if d[s][k] != p[s][k]}
    assert diff == {("fusion", "instances"), ("fusion", "feature_keyframes"), ("mapping", "render_scale")}
    assert p["mapping"]["render_scale"] == 1.0 and d["mapping"]["render_scale"] == "auto"
    assert p["fusion"]["instances"] == "paper" and p["fusion"]["feature_keyframes"] == "window"
    assert d["fusion"]["instances"] == "completed" and d["fusion"]["feature_keyframes"] == "new"


def test_render_scale_auto_resolves_per_arch_and_numbers_stay_numbers(tmp_path):
    """``mapping.render_scale``: auto (the default) is half the input resolution on the CPU and lavapipe and the
    full one on CUDA; a number is taken as it is; anything else is a clear error."""
    from onlinepg_ti.config import AUTO_RENDER_SCALE, resolve_render_scale

    assert load_config().mapping.render_scale == "auto"
    assert [resolve_render_scale("auto", a) for a in ("cpu", "vulkan", "cuda", None)] == [0.5, 0.5, 1.0, 0.5]
    assert AUTO_RENDER_SCALE["cuda"] == 1.0
    cfg = load_config([], ["mapping.render_scale=0.25"])
    assert cfg.mapping.render_scale == 0.25 and resolve_render_scale(cfg.mapping.render_scale, "cuda") == 0.25
    assert load_config([], ["mapping.render_scale=1"]).mapping.render_scale == 1.0
    for bad, msg in (("fast", "auto or a number"), ("true", "auto or a number"), ("0.01", "auto or in")):
        with pytest.raises(ConfigError, match=msg):
            load_config([], [f"mapping.render_scale={bad}"])


def test_the_mapper_optimises_at_the_resolved_scale():
    """A mapper built with render_scale auto keeps views at the running arch's scale (cpu: half size)."""
    import numpy as np

    from onlinepg_ti import backend
    from onlinepg_ti.io.frame import Intrinsics
    from onlinepg_ti.mapping.mapper import GaussianMapper

    backend.init("cpu")
    m = GaussianMapper(load_config().mapping)
    assert m.cfg.render_scale == 0.5
    v = m.view(0, "0", np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.float32), np.eye(4),
               Intrinsics(60.0, 60.0, 32.0, 24.0, 64, 48))
    assert (v.camera.width, v.camera.height) == (32, 24) and v.rgb.shape[:2] == (24, 32)


def test_experimental_settings_are_named_when_used():
    """Every experimental entry names a real setting and a valid value; the defaults use none, and a run that
    sets one is told what was measured of it (cli prints the lines)."""
    from onlinepg_ti.config import EXPERIMENTAL, Config, choices, experimental_in_use, flatten, load_config

    assert experimental_in_use(load_config()) == []
    base = flatten(Config().to_dict())
    for (path, value), what in EXPERIMENTAL.items():
        assert path in base and what
        if value is None:
            v = base[path] + 2 if isinstance(base[path], int) else base[path] + 0.5  # another valid value
        else:
            assert value != base[path] and (value in (choices(path) or (True, False)))
            v = value
        text = str(v).lower() if isinstance(v, bool) else str(v)
        lines = experimental_in_use(load_config([], [f"{path}={text}"]))
        assert lines == [f"{path}={text}: {what}"], lines


def test_dataclass_defaults_are_the_packaged_yaml():
    """One value per setting: the dataclasses' defaults and configs/default.yaml agree."""
    from onlinepg_ti.config import Config, load_config

    assert Config().to_dict() == load_config().to_dict()


def test_a_finished_run_saved_with_the_flat_names_is_the_same_run(tmp_path):
    """A run folder whose config.yaml has the mapping and clustering names from before the nesting holds the
    same settings:
    `run` into it goes ahead without --overwrite, and a batch reuses it (``config.upgraded``)."""
    from onlinepg_ti.config import RENAMED, Config, upgraded
    from onlinepg_ti.io.run_folder import finished_run

    settings = yaml.safe_load(yaml.safe_dump(Config().to_dict()))
    flat = yaml.safe_load(yaml.safe_dump(settings))
    for old, new in RENAMED.items():
        section, group, key = new.split(".")
        flat[section][old.split(".", 1)[1]] = flat[section][group].pop(key)
    for section, group in {tuple(new.split(".")[:2]) for new in RENAMED.values()}:
        assert flat[section].pop(group) == {}
    dataset = str(tmp_path.resolve())
    (tmp_path / "config.yaml").write_text(yaml.safe_dump({**flat, "run": {"dataset": dataset}}))
    (tmp_path / "timings.json").write_text("{}")
    assert finished_run(tmp_path, dataset, settings, upgraded) == ""
    assert "other settings" in finished_run(tmp_path, dataset, settings)  # compared as written, they differ
    settings["grid"]["voxel_size"] = 0.05
    assert "grid.voxel_size" in finished_run(tmp_path, dataset, settings, upgraded)
