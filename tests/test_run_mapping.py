"""`onlinepg-ti run` with the 3DGS mapper: outputs, quality, `render`, and resume after a kill."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ARCHS, shared_scene
from fixtures import run_cli

# A schedule small enough for tests (not the paper's: that is the benchmark's business)
FAST = ["--set", "mapping.keyframe_every=5", "--set", "mapping.render_scale=0.25", "--set", "mapping.iterations=6",
        "--set", "mapping.history_keyframes=2", "--set", "mapping.quality_views=3"]


def test_run_writes_the_gaussian_map_and_quality(clean_small, tmp_path, capsys):
    from plyfile import PlyData

    from onlinepg_ti.io.gaussian_ply import COLUMNS

    out = tmp_path / "run"
    code, text, err = run_cli(["run", clean_small, "--out", out, "--no-eval", *FAST], capsys)
    assert code == 0, err
    v = PlyData.read(str(out / "map.ply"))["vertex"].data
    assert list(v.dtype.names) == COLUMNS and len(v) > 1000
    assert np.isfinite(np.stack([v[c] for c in COLUMNS])).all()
    t = json.loads((out / "timings.json").read_text())
    assert t["stages_s"]["optimize"] > 0 and t["gaussians"] == len(v) and t["rejected_steps"] == 0
    assert len(t["per_keyframe"]) == 8 and "optimize" in t["stages_run"]
    per = t["per_keyframe"]
    # the first keyframe's iterations see every Gaussian it inserted (pruning afterwards only removes)
    assert per[0]["optimised"] >= per[0]["gaussians"] > 0
    # each touching Gaussian covers a tile at least: a render has at least as many pairs as its Gaussians
    assert all(r["optimised"] > 0 and r["pairs_per_render"] >= r["optimised"] / 3 for r in per), per
    # 6 iterations over the keyframe and min(2, earlier keyframes) history keyframes, one render each
    assert [r["renders"] for r in per] == [6 * (1 + min(2, k)) for k in range(8)], per
    q = json.loads((out / "quality.json").read_text())
    assert q["keyframes"]["views"] == 3 and q["non_keyframes"]["views"] == 3
    # even this short schedule at a quarter resolution reproduces the views it mapped
    assert q["keyframes"]["psnr"] > 18 and q["keyframes"]["depth_l1_cm"] < 10, q
    # the headline depth L1 reads the depth the map outputs (mapping.depth.eval, default surface); every
    # reading is there, and neither the median nor the surface depth blends across depth edges as the
    # normalized reading does
    assert q["keyframes"]["depth_l1_cm"] == q["keyframes"]["depth_l1_cm_surface"]
    assert q["keyframes"]["depth_l1_cm_median"] < q["keyframes"]["depth_l1_cm_normalized"]
    assert 0 < q["keyframes"]["depth_l1_cm_surface"] < q["keyframes"]["depth_l1_cm_normalized"]
    assert all(f["depth_l1_cm_expected"] >= f["depth_l1_cm_normalized"] - 1.0 for f in q["keyframes"]["frames"])
    assert all(r["behind"] >= 0 for r in per)
    assert all(0 < r["map_wide_s"] < r["optimize_s"] for r in per), per
    # a keyframe view is seen by its own keyframe; the map cannot cover much more than the keyframes saw
    assert q["keyframes"]["kf_seen"] > 0.99
    assert 0 < q["non_keyframes"]["kf_seen"] <= 1 and q["non_keyframes"]["coverage"] <= q["non_keyframes"]["kf_seen"] + 0.05
    assert "read_seen" not in q["non_keyframes"]  # only keyframes were read: no second bound
    assert "PSNR" in text and "map.ply" in text
    # the window's segments know the Gaussians inserted from their (keyframe, mask id)
    w = json.loads((out / "windows.json").read_text())
    assert w and all(r["gaussians"] > 0 for r in w)
    # what holds the memory: the map's parts against their sizes computed from the outputs (MB of arrays)
    mem = t["memory_mb"]
    g = np.load(out / "grid.npz")
    voxel_mb = len(g["C"]) * (16 * -(-g["F"].shape[1] // 16) * 2 + 8 + 4 + 4 + 4 + 8 + 8) / 2**20  # F padded, ...
    assert abs(mem["global_map"] - voxel_mb) < 0.15, (mem, voxel_mb)
    assert mem["gaussians"] >= len(v) * 4 * (3 + 3 + 4 + 1 + 3) * 3 / 2**20  # parameters and 2 Adam moments
    assert mem["keyframe_views"] > 0 and mem["window_observations"] > 0 and mem["window_local_grid"] > 0
    assert all(set(r["memory_mb"]) == {"observations", "local_grid"} for r in w)
    assert t["peak_rss_mb"] > sum(mem.values()) * 0.5

    code, text, err = run_cli(["render", out, "--frame", "2", "7"], capsys)
    assert code == 0, err
    import cv2

    for stem in ("2", "7"):
        rgb = cv2.imread(str(out / "renders" / f"{stem}_rgb.png"))
        d = cv2.imread(str(out / "renders" / f"{stem}_depth.png"), cv2.IMREAD_UNCHANGED)
        s = cv2.imread(str(out / "renders" / f"{stem}_silhouette.png"), cv2.IMREAD_UNCHANGED)
        assert rgb.shape == (480, 640, 3) and d.dtype == np.uint16 and s.shape == (480, 640)
        assert np.median(d[d > 0]) > 500  # millimetres: the room is metres away
    assert "frame 7" in text and "PSNR" in text
    code, _, err = run_cli(["render", out, "--frame", "400"], capsys)
    assert code == 2 and "out of range" in err
    # every Gaussian carries the instance and class of its voxel, written with the map
    from onlinepg_ti.io.gaussian_ply import read_gaussian_ply
    from onlinepg_ti.render import gaussian_labels, grid_semantic

    tags = np.load(out / "map_tags.npz")
    grid = dict(np.load(out / "grid.npz"))
    want = gaussian_labels(read_gaussian_ply(out / "map.ply").means, grid, grid_semantic(out, grid)[0])
    assert np.array_equal(tags["instance"], want[0]) and np.array_equal(tags["semantic"], want[1])
    assert (tags["semantic"] >= 0).mean() > 0.9 and (tags["instance"] >= 0).any()
    code, text, err = run_cli(["render", out, "--frame", "7", "--panoptic"], capsys)
    assert code == 0, err
    sem = cv2.imread(str(out / "renders" / "7_semantic.png"))
    ins = cv2.imread(str(out / "renders" / "7_instance.png"))
    assert sem.shape[0] == 480 and sem.shape[1] > 640 and ins.shape == (480, 640, 3) and "labelled" in text


def test_gap_frames_and_the_held_out_quality_view():
    from onlinepg_ti.pipeline import gap_frames, held_out_frame

    assert gap_frames(40, 20, 0, 300) == []  # the paper: keyframes only
    assert gap_frames(40, 20, 5, 300) == [45, 50, 55]
    assert gap_frames(40, 20, 4, 300) == [44, 48, 52, 56]
    assert gap_frames(280, 20, 5, 290) == [285]  # the stream ends before the next keyframe
    assert held_out_frame(40, 20, 0, 300) == 50  # half-way, as without gap frames
    assert held_out_frame(40, 20, 4, 300) == 50  # 48 and 52 were read, 50 was not
    assert held_out_frame(40, 20, 5, 300) == 51  # 50 was read: the nearest unread one, the later first
    assert held_out_frame(40, 20, 1, 300) is None  # every frame between was read
    assert held_out_frame(280, 20, 0, 289) is None  # half-way is past the end
    assert held_out_frame(0, 1, 0, 10) is None  # no frame between keyframes


def test_gap_frames_insert_and_the_non_keyframe_views_stay_unread(clean_small, tmp_path, capsys):
    out = tmp_path / "gap"
    code, _, err = run_cli(["run", clean_small, "--out", out, "--no-eval", *FAST, "--set", "mapping.insert.every=2"],
                           capsys)
    assert code == 0, err
    t = json.loads((out / "timings.json").read_text())
    assert t["keyframes"] == 8 and t["gap_frames"] == 16 and t["gap_inserted"] > 0  # frames 2 and 4 of each 5
    assert len(t["per_keyframe"]) == 8
    tags = np.load(out / "map_tags.npz")
    gap = tags["keyframe"] == -1
    assert gap.any() and (tags["mask_id"][gap] == -1).all()
    q = json.loads((out / "quality.json").read_text())
    frames = [f["frame"] for f in q["non_keyframes"]["frames"]]
    assert frames and all(f % 5 in (1, 3) for f in frames), frames  # neither a keyframe nor a gap frame
    for view in ("keyframes", "non_keyframes"):  # the bound over every frame read can only be wider
        for f in q[view]["frames"]:
            assert f["read_seen"] >= f["kf_seen"] and f["psnr_read_seen_exact"] >= f["psnr_seen_exact"], f
        assert q[view]["read_seen"] >= q[view]["kf_seen"]
    w = json.loads((out / "windows.json").read_text())
    assert w and all(r["gaussians"] > 0 for r in w)


def test_read_seen_takes_the_gap_views_gap_history_kept(clean_small):
    """With gap_history the frames between keyframes are kept as views, so quality's read_seen takes them from
    the mapper instead of re-reading them: the same figures as re-reading, without loading those frames."""
    from onlinepg_ti.config import load_config
    from onlinepg_ti.io.detect import open_sequence
    from onlinepg_ti.mapping.mapper import GaussianMapper
    from onlinepg_ti.pipeline import gap_frames, map_quality

    cfg = load_config([], [s for s in FAST if s != "--set"] + ["mapping.insert.every=2", "mapping.gap_history=true"])
    seq = open_sequence(clean_small)
    m = GaussianMapper(cfg.mapping)
    for k in range(0, 20, 5):  # the run's schedule: a keyframe, then the frames after it that insert
        f = seq.load(k)
        m.add_keyframe(f.index, f.stem, f.rgb, f.depth, f.pose, f.intrinsics)
        m.optimize()
        for i in gap_frames(k, 5, 2, len(seq)):
            f = seq.load(i)
            m.add_gap_frame(f.rgb, f.depth, f.pose, f.intrinsics, f.index, f.stem)
    assert m.gap_read and [v.index for v in m.gap_views] == m.gap_read
    loaded = []
    real = seq.load
    seq.load = lambda i: loaded.append(i) or real(i)
    kept = map_quality(seq, m, cfg)
    assert not set(loaded) & set(m.gap_read)  # only the quality views were loaded
    m.gap_views = []  # as without gap_history: re-read
    loaded.clear()
    reread = map_quality(seq, m, cfg)
    assert set(m.gap_read) <= set(loaded)
    assert kept == reread and "read_seen" in kept["non_keyframes"]


@pytest.fixture(scope="module")
def scannet_metrics(realistic_small, tmp_path_factory):
    """The realistic small scene's metrics in its own (ScanNet) layout, under ``LAYOUT_RUN``."""
    import contextlib
    import io

    from onlinepg_ti.cli import main

    out = tmp_path_factory.mktemp("scannet") / "run"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["run", str(realistic_small), "--out", str(out), *LAYOUT_RUN]) == 0
    return json.loads((out / "metrics.json").read_text())["mean"], json.loads((out / "timings.json").read_text())


LAYOUT_RUN = ["--set", "mapping.render_scale=0.25", "--set", "mapping.quality_views=0"]


@pytest.mark.parametrize("fmt", ["replica", "redwood", "tum"])
def test_the_same_scene_in_every_layout_maps_to_the_same_metrics(realistic_small, scannet_metrics, tmp_path,
                                                                 capsys, fmt):
    """The whole system on the realistic small scene rewritten in each other layout of docs/data.md (its
    images, depths in that layout's scale, poses, its priors under that layout's stems, its GT): the same
    frames and keyframes, and the ScanNet layout's metrics. Replica's depth scale (1/6553.5 m) rounds the
    depths differently from millimetres, so within 0.5 points; a prior missed for a stem would lose most."""
    from fixtures import relayout, tum_intrinsics
    from onlinepg_ti.io.detect import detect_format

    scene = relayout(realistic_small, tmp_path / fmt, fmt)
    extra = ["--intrinsics", *tum_intrinsics(realistic_small)] if fmt == "tum" else []
    code, text, err = run_cli(["run", scene, "--out", tmp_path / "run", *LAYOUT_RUN, *extra], capsys)
    assert code == 0, err
    assert detect_format(scene) == fmt
    want, t_want = scannet_metrics
    got = json.loads((tmp_path / "run" / "metrics.json").read_text())["mean"]
    t = json.loads((tmp_path / "run" / "timings.json").read_text())
    assert (t["frames"], t["keyframes"]) == (t_want["frames"], t_want["keyframes"])
    assert f"{t['keyframes']} keyframes ({t['keyframes']} with priors)" in text  # every stem found its priors
    for k in ("mIoU", "mAcc", "PRQ_T", "PRQ_S"):
        assert abs(got[k] - want[k]) <= 0.5, (k, got, want)
    assert want["mIoU"] > 30  # a real panoptic map to compare, not two empty ones


def test_render_needs_a_mapped_run(clean_small, tmp_path, capsys):
    out = tmp_path / "run"
    code, _, err = run_cli(["run", clean_small, "--out", out, "--no-eval", "--set", "mapping.enabled=false",
                            "--set", "mapping.keyframe_every=10"], capsys)
    assert code == 0, err
    code, _, err = run_cli(["render", out, "--frame", "0"], capsys)
    assert code == 2 and "map.ply" in err


def _cmd(scene, out, *extra):
    # 4 keyframes: a kill after the first checkpoint leaves 1-3 of them to resume
    return [sys.executable, "-m", "onlinepg_ti", "run", str(scene), "--out", str(out), "--no-eval",
            "--checkpoint-every", "1", "--max-frames", "20", *FAST, *extra]


@pytest.mark.parametrize("extra", [(), ("--set", "mapping.insert.every=2"),
                                   ("--set", "mapping.insert.every=2", "--set", "mapping.gap_history=true")],
                         ids=["keyframes", "gap-frames", "gap-history"])
def test_resume_after_kill_ends_with_the_same_map(clean_small, tmp_path, extra):
    from onlinepg_ti.io.gaussian_ply import read_gaussian_ply

    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    ref = tmp_path / "ref"
    subprocess.run(_cmd(clean_small, ref, *extra), check=True, capture_output=True, env=env)
    assert not (ref / "checkpoint.npz").exists()  # removed once the outputs are complete

    out = tmp_path / "killed"
    proc = subprocess.Popen(_cmd(clean_small, out, *extra), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=env)
    deadline = time.time() + 300
    while not (out / "checkpoint.npz").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    with np.load(out / "checkpoint.npz") as z:
        done = int(z["loop/ints"][0])
    assert 1 <= done < 4 and not (out / "map.ply").exists()

    r = subprocess.run(_cmd(clean_small, out, *extra, "--resume"), capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert f"resuming after keyframe {done} of 4" in r.stderr
    a, b = read_gaussian_ply(ref / "map.ply"), read_gaussian_ply(out / "map.ply")
    for k in ("means", "log_scales", "quats", "opacity_logits", "colors"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    ga, gb = np.load(ref / "grid.npz"), np.load(out / "grid.npz")
    for k in ("coords", "F", "C", "T"):
        assert np.array_equal(ga[k], gb[k]), k
    ta = json.loads((ref / "timings.json").read_text())
    tb = json.loads((out / "timings.json").read_text())
    assert ta["keyframes"] == tb["keyframes"] == 4 and len(tb["per_keyframe"]) == 4
    assert ta.get("gap_frames") == tb.get("gap_frames") and ta.get("gap_inserted") == tb.get("gap_inserted")


def test_resume_refuses_another_config(clean_small, tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(_cmd(clean_small, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    while not (out / "checkpoint.npz").exists() and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    if proc.returncode != -signal.SIGKILL:
        pytest.fail("the run ended before it could be killed")
    r = subprocess.run(_cmd(clean_small, out, "--resume", "--set", "mapping.iterations=3"), capture_output=True,
                       text=True, env=env)
    assert r.returncode == 2 and "checkpoint.npz" in r.stderr and "another configuration" in r.stderr


@pytest.mark.skipif("vulkan" not in ARCHS, reason="Taichi arch vulkan is not available on this machine")
def test_run_on_vulkan(clean_small, tmp_path, capsys):
    out = tmp_path / "run"
    # two keyframes and one quality view each: lavapipe renders a view in about a second, so a longer stream
    # adds minutes and no kernel the first two keyframes do not already run
    code, _, err = run_cli(["run", clean_small, "--out", out, "--no-eval", "--arch", "vulkan", *FAST,
                            "--max-frames", 10, "--set", "mapping.quality_views=1"], capsys)
    assert code == 0, err
    q = json.loads((out / "quality.json").read_text())
    assert q["keyframes"]["views"] == 1 and q["keyframes"]["psnr"] > 18, q
    assert json.loads((out / "timings.json").read_text())["keyframes"] == 2


def test_run_on_real_frames(tmp_path, capsys):
    root = shared_scene("redwood-livingroom1-micro")
    out = tmp_path / "run"
    code, text, err = run_cli(["run", root, "--out", out, "--max-frames", 60, *FAST], capsys)
    assert code == 0, err
    q = json.loads((out / "quality.json").read_text())
    assert q["keyframes"]["psnr"] > 15 and q["keyframes"]["depth_l1_cm"] < 15, q


def test_run_with_other_raster_schedules_maps_the_same(clean_small, tmp_path, capsys):
    """`--set raster.*` reaches the mapper: the tiles backward and pixels forward map what the CPU's own
    schedules map, up to float summation order (which may flip a threshold decision, so not bit for bit), and
    the run's config.yaml records the choice."""
    import yaml

    few = [*FAST, "--set", "input.max_frames=30", "--set", "mapping.quality_views=2"]
    runs = []
    for name, extra in (("own", []), ("other", ["--set", "raster.backward=tiles", "--set", "raster.forward=pixels"]),
                        ("blind", ["--set", "raster.near=100"])):  # culls every Gaussian: nothing rendered
        out = tmp_path / name
        code, _, err = run_cli(["run", clean_small, "--out", out, "--no-eval", *few, *extra], capsys)
        assert code == 0, err
        runs.append((json.loads((out / "timings.json").read_text()), json.loads((out / "quality.json").read_text())))
    saved = yaml.safe_load((tmp_path / "other" / "config.yaml").read_text())
    assert saved["raster"]["backward"] == "tiles" and saved["raster"]["forward"] == "pixels"
    (ta, qa), (tb, qb), (_, qc) = runs
    assert qc["keyframes"]["coverage"] == 0 and qa["keyframes"]["coverage"] > 0.9
    assert abs(ta["gaussians"] - tb["gaussians"]) <= 0.005 * ta["gaussians"]
    for view in ("keyframes", "non_keyframes"):
        assert qa[view]["psnr"] == pytest.approx(qb[view]["psnr"], abs=0.05), view
        assert qa[view]["depth_l1_cm"] == pytest.approx(qb[view]["depth_l1_cm"], abs=0.05), view
