"""Typed configuration: dataclasses, YAML files and ``--set key=value`` overrides, resolved dump.

Resolution order: the packaged ``default.yaml`` (the paper's settings), then each ``--config`` YAML in turn,
then each ``--set`` override. Unknown keys are an error, so a typo never silently falls back to a default.
A section is a dataclass and may hold sections (``mapping.insert``: ``--set mapping.insert.stride=2``); a string
setting's choices are its ``Literal`` type, which validation and the CLI both read (``choices``).
"""
from __future__ import annotations

import dataclasses
import functools
import logging
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Dict, Iterable, Literal, Optional, Tuple, Union, get_args, get_origin, get_type_hints

import yaml

from .errors import ConfigError

log = logging.getLogger("onlinepg_ti")


# The values a string setting takes: validation, the CLI's choices and the docs read them from the field's type.
Layout = Literal["auto", "scannet", "replica", "redwood", "tum"]
Arch = Literal["cpu", "cuda", "vulkan", "auto"]
DepthRead = Literal["normalized", "expected", "median"]
ForwardSchedule = Literal["auto", "rows", "pixels"]
BackwardSchedule = Literal["auto", "rows", "tiles", "pixels"]
BinCull = Literal["ellipse", "box"]
MatchingMode = Literal["nn", "forward", "backward", "bidirectional"]


@dataclass
class InputConfig:
    format: Layout = "auto"
    stride: int = 1
    max_frames: int = 0  # 0 = all
    priors: Optional[str] = None  # folder of priors; None = <scene>/priors
    intrinsics: Optional[list] = None  # [fx, fy, cx, cy] for TUM
    bad_priors: Literal["error", "skip"] = "error"
    layout_defaults: bool = True  # apply the packaged config of the detected layout (``layout_config``)


@dataclass
class RuntimeConfig:
    arch: Arch = "cpu"
    seed: int = 0


@dataclass
class InsertSettings:
    """``mapping.insert``: where a keyframe adds Gaussians and what shape they take (mapping/insertion.py)."""

    stride: int = 4  # new Gaussians at every n-th depth pixel (full resolution) the map misses
    # > 0: between two keyframes, every n-th frame (its offset from the keyframe before it a multiple of n) also
    # inserts Gaussians where the map misses its depth, and is not optimised on (our addition, not the paper's
    # schedule: for cameras that move far between keyframes; pipeline.gap_frames). 0: keyframes only (paper)
    every: int = 0
    silhouette: float = 0.5
    depth_error: float = 50.0  # x median depth error (SplaTAM)
    # true: a new Gaussian's footprint is no wider than its pixel's distance to the nearest depth edge or hole
    edge_aware: bool = False
    # true: pixels without depth that the map does not cover get Gaussians too, at the farthest valid depth
    # around their hole (insertion.hole_fill_depth); they never enter the depth loss
    fill_holes: bool = True
    # new Gaussians: "surface", flat on the plane fitted to the depth around their pixel (our choice), or
    # "isotropic" (SplaTAM; the wording); mapping/insertion.py, docs/mapping.md
    shape: Literal["surface", "isotropic"] = "surface"
    # > 0: a surface Gaussian's stretch along the view's tilt keeps this many sigmas of it clear of the nearest
    # depth edge or hole in its keyframe (insertion.tilt_stretch; our choice); 0: unbounded (up to 3x)
    stretch_clearance: float = 2.0
    # where along its pixel's ray a new Gaussian sits: "pixel", that pixel's depth (SplaTAM), or "plane", where
    # the ray meets the plane fitted to the depth around it (insertion.plane_depth; our choice: the sensor's
    # noise averaged over the box instead of one pixel's baked into the Gaussian)
    depth: Literal["pixel", "plane"] = "pixel"


@dataclass
class CullSettings:
    """``mapping.cull``: which Gaussians a keyframe's iterations render and step (mapping/mapper.py, depth_cull.py)."""

    # true: a keyframe's iterations optimise only the Gaussians that touch one of its views (selective Adam;
    # the others, and their Adam moments, wait untouched); false: every Gaussian takes every Adam step
    visible_only: bool = True
    # true (with batch = all): after the first iteration, only the Gaussians some pixel of the views reached
    # (not those behind the surfaces they show) take the remaining steps (mapping/mapper.py)
    occlusion: bool = True
    # true: each view renders none of the Gaussians lying wholly behind its observed depth (mapping/depth_cull.py)
    depth: bool = True
    depth_margin: float = 0.10  # metres behind the observed surface ...
    depth_margin_rel: float = 0.05  # ... or this share of its depth, whichever is larger
    depth_window: int = 9  # pixels at the optimisation resolution: the box whose farthest depth is tested
    depth_max_window: int = 33  # wider footprints get wider boxes (doubling half-widths) up to this one


@dataclass
class PruneSettings:
    """``mapping.prune``: what leaves the map after a keyframe's iterations."""

    opacity: float = 0.005  # more transparent Gaussians are removed
    scale: float = 0.5  # metres: larger Gaussians are removed
    # also remove the Gaussians a full-resolution keyframe depth sees through (wholly in front of the nearest
    # depth of the 3 x 3 pixels around the centre by more than the depth cull's margin; mapping/free_space.py):
    # "own", the keyframe that inserted them, if it is one of the 6 views; "batch", any of the 6 views (hurts on
    # real data: keyframes' poses disagree at edges); "none"
    free_space: Literal["own", "batch", "none"] = "own"


@dataclass
class DepthSettings:
    """``mapping.depth``: the depth the loss compares and the depth the map outputs."""

    # the depth eq. 2 compares (raster.rasterizer.rendered_depth): "normalized", the sum w_i z_i /
    # max(silhouette, alpha_floor) (2DGS), "expected", the sum itself (SplaTAM, MonoGS; short by
    # T_final x depth where a pixel is not saturated), or "median", the depth where T crosses 0.5. The paper
    # does not say; docs/mapping.md
    render: DepthRead = "normalized"
    alpha_floor: float = 0.5
    # the depth the map outputs: quality.json's depth_l1_cm and `onlinepg-ti render`'s depth PNG (the same
    # choices, or "surface": the weighted mean depth of the Gaussians within max(surface_band,
    # surface_band_rel x depth) of the median depth, reference.raster.surface_depth_band)
    eval: Union[DepthRead, Literal["surface"]] = "surface"
    surface_band: float = 0.10
    surface_band_rel: float = 0.05


@dataclass
class LearningRates:
    """``mapping.lr``: Adam's learning rates (the paper's, from SplaTAM)."""

    position: float = 0.00015
    opacity: float = 0.05
    scale: float = 0.001
    color: float = 0.001
    rotation: float = 0.01


@dataclass
class MappingConfig:
    """3DGS mapping schedule (paper §4.1 and supplement); consumed by the mapping stage."""

    enabled: bool = True  # false: no Gaussians (the grids are fused from depth alone)
    keyframe_every: int = 20
    alpha: float = 0.9
    iterations: int = 20
    history_keyframes: int = 5
    # "all": an iteration sums the loss of the new keyframe and its history keyframes (one Adam step);
    # "one": an iteration optimises one of them, cycling new, h1, ..., h5, new, ...
    batch: Literal["all", "one"] = "all"
    # optimise at this fraction of the input resolution; "auto": AUTO_RENDER_SCALE of the arch running
    render_scale: Union[Literal["auto"], float] = "auto"
    # render_scale < 1: a reduced depth pixel whose inputs straddle a depth edge is left out of the loss
    # (mapping.mapper.resize_rgbd) instead of reading the average of the two surfaces
    drop_mixed_depth: bool = False
    # true (with insert.every > 0): those frames are kept as views too, and each keyframe's history views are
    # drawn from the earlier keyframes and these frames together, so what only they see is optimised (our
    # addition; false: the paper's draw from keyframes, and no iteration renders those frames)
    gap_history: bool = False
    quality_views: int = 10  # keyframes and non-keyframes rendered at full resolution for quality.json
    insert: InsertSettings = field(default_factory=InsertSettings)
    cull: CullSettings = field(default_factory=CullSettings)
    prune: PruneSettings = field(default_factory=PruneSettings)
    depth: DepthSettings = field(default_factory=DepthSettings)
    lr: LearningRates = field(default_factory=LearningRates)


@dataclass
class RasterSettings:
    """The Gaussian rasterizer's schedules (``raster.rasterizer.RasterConfig``, docs/rasterizer.md). "auto" takes
    each arch's own: rows / rows / ordered on cpu, pixels / pixels / heap elsewhere. Same images and gradients
    up to float rounding whichever is chosen (which, at a pixel within an ulp of a compositing threshold,
    can take or skip one slot there; docs/rasterizer.md); only the speed differs. ``splat_depth`` is the one
    setting here that changes the images."""

    near: float = 0.01  # metres: Gaussians nearer the camera plane are culled
    forward: ForwardSchedule = "auto"
    backward: BackwardSchedule = "auto"  # RasterConfig.schedule
    sort: Literal["auto", "ordered", "heap"] = "auto"  # how each bin's list is put in depth order
    # centre | affine: the depth a Gaussian gives each pixel it covers, its centre's z (graphdeco, SplaTAM) or
    # z + g . (pixel - mean2d), its E[z | pixel] under the EWA linearisation (RasterConfig.splat_depth). Not a
    # schedule: it changes the rendered depth, the loss's and the outputs'.
    splat_depth: Literal["centre", "affine"] = "centre"
    # ellipse | box: list a Gaussian only in the bins its alpha >= 1/255 ellipse reaches, or in every bin the
    # box around it meets (RasterConfig.bin_cull). The same images; ellipse walks shorter lists.
    bin_cull: BinCull = "ellipse"


@dataclass
class WindowConfig:
    """Sliding window over keyframes (paper §3.2: size 12, step 7)."""

    size: int = 12
    step: int = 7


@dataclass
class SegmentSettings:
    """``clustering.segments``: which 2D masks are lifted to 3D segments."""

    min_pixels: int = 100  # smaller masks make no segment
    min_voxels: int = 5


@dataclass
class VisibilitySettings:
    """``clustering.visibility``: when a keyframe sees a segment, and which of its masks contains it."""

    ratio: float = 0.3  # a segment is visible in a keyframe when this share of its voxels is
    contained_ratio: float = 0.8  # ... and contained by a mask holding this share of its visible voxels
    occlusion_abs: float = 0.06  # metres; a voxel is occluded when behind the observed depth by more than
    occlusion_rel: float = 0.02  # occlusion_abs + occlusion_rel * depth
    stride: int = 4  # visibility tests on every 4th depth pixel


@dataclass
class ClusteringConfig:
    """Segment clustering graph (paper eq. 4-7)."""

    enabled: bool = True
    cues: list = field(default_factory=lambda: ["O", "X", "V"])
    lambda1: float = 1.5
    lambda2: float = 0.8
    undersegment_ratio: float = 0.5  # drop a segment split by more than this share of the views that see it
    min_views: int = 1  # V only for segment pairs both visible in >= this many keyframes (MaskClustering)
    overlap_visible_only: bool = False  # eq. 4 terms only where the Cont. segment is visible from its keyframe
    segments: SegmentSettings = field(default_factory=SegmentSettings)
    visibility: VisibilitySettings = field(default_factory=VisibilitySettings)


@dataclass
class GridConfig:
    voxel_size: float = 0.03
    max_depth: float = 6.0
    pixel_stride: int = 1


@dataclass
class MatchingConfig:
    """Local-to-global instance matching (paper eq. 10-11, Table 2)."""

    mode: MatchingMode = "bidirectional"
    feature_samples: int = 512  # voxels per instance read for its feature z (evenly spaced; 0 = all)


@dataclass
class FusionConfig:
    """How the grids are built: ``onlinepg`` (windows matched and fused, paper §3.3) or ``reference``."""

    method: Literal["onlinepg", "reference"] = "onlinepg"
    min_instance_voxels: int = 20
    feature_grid: bool = True  # false: one feature per instance (paper Table 3 #2)
    # eq. 12 over all observed voxels, or only the instances' (see global_map.py)
    feature_voxels: Literal["all", "instances"] = "all"
    # new: each keyframe's features enter the map once; window: eq. 12's F_l
    feature_keyframes: Literal["new", "window"] = "new"
    split_instances: Literal["class", "none"] = "class"  # the paper's outputs (see GlobalMap.grid)
    instances: Literal["completed", "paper"] = "completed"  # the output instance layer (panoptic/output.py)
    consensus: float = 0.3  # completed: touching same-class instances the keyframe masks hold together above this join
    split_consensus: float = 0.25  # completed: an instance whose keyframe masks hold its parts together below this splits
    min_new_instance_voxels: int = 150  # completed: a same-class component no instance reaches needs this many voxels
    # completed: touching instances of two classes the keyframe masks hold together above this join (step 5; 0 = off)
    cross_consensus: float = 0.6
    single_class: bool = True  # completed: every voxel of an instance takes the instance's class (step 8)
    fragment_ratio: float = 0.0  # experimental (completed): an instance under this share of its touching same-class
    # neighbour joins it; measured below the consensus merge (docs/results/instances_dev.json)

    @property
    def reads_views(self) -> bool:
        """The output layer reads the keyframe views (its consensus merge or split is on): a run keeps them."""
        return self.instances == "completed" and max(self.consensus, self.split_consensus, self.cross_consensus) > 0


@dataclass
class EvalConfig:
    radius: float = 0.05
    exclude_classes: list = field(default_factory=list)


@dataclass
class Config:
    input: InputConfig = field(default_factory=InputConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    raster: RasterSettings = field(default_factory=RasterSettings)
    window: WindowConfig = field(default_factory=WindowConfig)
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def sections(cls: type = Config, prefix: str = "") -> Dict[str, type]:
    """Every config section by its dotted path ("mapping", "mapping.insert", ...) -> its dataclass."""
    out = {}
    for f in dataclasses.fields(cls):
        sub = _hints(cls)[f.name]
        if dataclasses.is_dataclass(sub):
            path = f"{prefix}{f.name}"
            out[path] = sub
            out.update(sections(sub, path + "."))
    return out


@functools.lru_cache(maxsize=None)
def _hints(cls: type) -> Dict[str, Any]:
    """The resolved field types of a section's dataclass (its annotations are strings under ``annotations``)."""
    return get_type_hints(cls)


def _literals(hint: Any) -> Tuple[Any, ...]:
    """The values of the ``Literal`` parts of a type (``Union`` members included), in their order."""
    if get_origin(hint) is Literal:
        return get_args(hint)
    if get_origin(hint) is Union:
        return tuple(v for a in get_args(hint) for v in _literals(a))
    return ()


def choices(path: str) -> Optional[Tuple[Any, ...]]:
    """The values the setting at ``path`` (e.g. "runtime.arch") may take, from its ``Literal`` type; None where
    its type alone bounds it (a number, a path). The CLI's ``choices=`` read it; validation reads the same type."""
    section, _, key = path.rpartition(".")
    cls = sections().get(section)
    if cls is None or key not in _hints(cls):
        raise KeyError(path)
    hint = _hints(cls)[key]
    values = _literals(hint)
    return values if values and not _takes_number(hint) else None


def _takes_number(hint: Any) -> bool:
    return get_origin(hint) is Union and any(a in (int, float) for a in get_args(hint))


def flatten(d: dict, prefix: str = "") -> Dict[str, Any]:
    """A nested settings dict as {"section.key": value, "mapping.insert.stride": value, ...}."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


# Settings (or values of one) that are neither a default nor a paper ablation: kept, switchable, and named
# as experimental when a run uses them, each with what was measured of it. (path, value); value None:
# any value but the default.
EXPERIMENTAL = {
    ("raster.bin_cull", "box"): "every bin of a splat's box: the same images as ellipse, longer bin lists "
                                "(docs/rasterizer.md, bin cull)",
    ("raster.backward", "tiles"): "the scalar form of the rows schedule, kept as its cross-check: the same "
                                  "gradients up to summation order (docs/rasterizer.md)",
    ("mapping.cull.depth_max_window", None): "the depth cull's widest box; only the default, 33, is measured "
                                             "(docs/mapping.md, depth cull)",
    ("mapping.prune.free_space", "batch"): "prunes what any of a keyframe's 6 views sees through, keeping every "
                                           "view's full-resolution depth; own is the measured default "
                                           "(docs/mapping.md, free-space pruning)",
    ("mapping.insert.edge_aware", True): "left the room's keyframes about where they were (docs/mapping.md, "
                                         "insertion)",
    ("mapping.insert.depth", "plane"): "the plane-fitted insertion depth, measured and not made the default "
                                       "(docs/mapping.md)",
    ("mapping.drop_mixed_depth", True): "reduced depth pixels across an edge left out of the loss: it did not "
                                        "pay (docs/mapping.md)",
    ("mapping.batch", "one"): "one view per iteration instead of the mean loss of all 6: another reading of "
                              "the paper's schedule, 6x fewer renders (docs/mapping.md)",
    ("clustering.overlap_visible_only", True): "eq. 4 terms only where the Cont. segment is visible: helped some "
                                               "scenes and hurt others (docs/panoptic.md)",
    ("fusion.fragment_ratio", None): "small same-class neighbours joined without the masks: measured below the "
                                     "consensus merge (docs/panoptic.md)",
}


def experimental_in_use(cfg: "Config") -> list:
    """One line per ``EXPERIMENTAL`` setting ``cfg`` uses: ``path=value: what was measured``."""
    d, base = flatten(cfg.to_dict()), flatten(Config().to_dict())
    lines = []
    for (path, value), what in EXPERIMENTAL.items():
        v = d[path]
        if (v != base[path]) if value is None else (v == value):
            lines.append(f"{path}={yaml.safe_dump(v, default_flow_style=True).strip().removesuffix('...').strip()}: {what}")
    return lines


# The flat names the mapping section had before it was nested; a config file (a run's config.yaml included)
# or a --set that uses one still reads, into its new place.
RENAMED = {
    **{f"mapping.insert_{k}": f"mapping.insert.{k}" for k in (
        "stride", "every", "silhouette", "depth_error", "edge_aware", "fill_holes", "shape", "stretch_clearance",
        "depth")},
    "mapping.visible_only": "mapping.cull.visible_only",
    "mapping.occlusion_cull": "mapping.cull.occlusion",
    "mapping.depth_cull": "mapping.cull.depth",
    **{f"mapping.depth_cull_{k}": f"mapping.cull.depth_{k}" for k in ("margin", "margin_rel", "window", "max_window")},
    "mapping.prune_opacity": "mapping.prune.opacity",
    "mapping.prune_scale": "mapping.prune.scale",
    "mapping.free_space_prune": "mapping.prune.free_space",
    **{f"mapping.depth_{k}": f"mapping.depth.{k}" for k in (
        "render", "alpha_floor", "eval", "surface_band", "surface_band_rel")},
    **{f"mapping.lr_{k}": f"mapping.lr.{k}" for k in ("position", "opacity", "scale", "color", "rotation")},
    "clustering.min_pixels": "clustering.segments.min_pixels",
    "clustering.min_voxels": "clustering.segments.min_voxels",
    "clustering.visible_ratio": "clustering.visibility.ratio",
    "clustering.vis_stride": "clustering.visibility.stride",
    **{f"clustering.{k}": f"clustering.visibility.{k}" for k in ("contained_ratio", "occlusion_abs", "occlusion_rel")},
}


# mapping.render_scale = auto, per arch: the CPU and lavapipe (Vulkan here is Mesa's CPU driver) optimise at
# half the input resolution, which keeps a 2-core run near 3 FPS (docs/RESULTS.md, speed section); a GPU
# optimises at full resolution, as the paper does.
AUTO_RENDER_SCALE = {"cpu": 0.5, "vulkan": 0.5, "cuda": 1.0}


def resolve_render_scale(value: Union[str, float], arch: Optional[str]) -> float:
    """``mapping.render_scale`` as a number: ``value`` itself, or for "auto" the arch's AUTO_RENDER_SCALE
    (cpu's when no arch is running yet)."""
    if value != "auto":
        return float(value)
    return AUTO_RENDER_SCALE.get(arch or "cpu", AUTO_RENDER_SCALE["cpu"])


def packaged_config(name: str) -> Path:
    """Path of a YAML file shipped in ``onlinepg_ti.configs`` (e.g. ``default.yaml``)."""
    return Path(str(resources.files("onlinepg_ti.configs") / name))


def _coerce(path: str, value: Any, template: Any, hint: Any, source: str) -> Any:
    if template is None or value is None:
        return value
    if _takes_number(hint):  # a number, or one of its Literal words (render_scale: auto, resolved with the arch)
        if value in _literals(hint):
            return value
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        words = " or ".join(map(str, _literals(hint)))
        raise ConfigError(f"{source}: {path} must be {words} or a number, got {value!r}")
    if isinstance(template, bool):
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{source}: {path} must be true or false, got {value!r}")
    if isinstance(template, int) and not isinstance(template, bool):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{source}: {path} must be an integer, got {value!r}")
    if isinstance(template, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{source}: {path} must be a number, got {value!r}")
    if isinstance(template, list):
        if isinstance(value, (list, tuple)):
            return list(value)
        raise ConfigError(f"{source}: {path} must be a list, got {value!r}")
    if isinstance(template, str):
        allowed = _literals(hint)
        value = value if allowed and isinstance(value, bool) else str(value)  # YAML reads "no"/"off" as false
        if allowed and value not in allowed:
            raise ConfigError(f"{source}: {path} must be one of {', '.join(map(str, allowed))}, got {value!r}")
        return value
    return value


def _renamed(data: dict, source: str) -> dict:
    """``data`` with the ``RENAMED`` keys moved to their new places (a copy where any moved; ``data`` is kept)."""
    for old, new in RENAMED.items():
        sec, key = old.split(".", 1)
        if not isinstance(data.get(sec), dict) or key not in data[sec]:
            continue
        data = {**data, sec: dict(data[sec])}
        value = data[sec].pop(key)
        *parents, last = new.split(".")
        d = data
        for part in parents:
            sub = d.get(part, {})
            if not isinstance(sub, dict):
                raise ConfigError(f"{source}: section {'.'.join(parents)} must be a mapping")
            d[part] = dict(sub)
            d = d[part]
        if last in d:
            raise ConfigError(f"{source}: {old} and {new} are the same setting (the first its old name); give it once")
        d[last] = value
        log.debug("%s: %s is now %s", source, old, new)
    return data


def _apply(cfg: Config, data: dict, source: str) -> None:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of sections, got {type(data).__name__}")
    _apply_section(cfg, _renamed(data, source), "", source)


def _apply_section(obj: Any, values: dict, prefix: str, source: str) -> None:
    """Set ``values`` (a mapping read from ``source``) on the dataclass ``obj`` at dotted ``prefix``."""
    hints = _hints(type(obj))
    names = [f.name for f in dataclasses.fields(obj)]
    for key, value in values.items():
        path = f"{prefix}{key}"
        if key not in names:
            valid = ", ".join(sorted(names))
            if isinstance(obj, Config):
                raise ConfigError(f"{source}: unknown section {key!r} (valid: {valid})")
            raise ConfigError(f"{source}: unknown key {path} (valid: {valid})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if value is None:
                continue
            if not isinstance(value, dict):
                first = dataclasses.fields(current)[0].name
                raise ConfigError(f"{source}: section {path!r} must be a mapping (its settings are set one by one, "
                                  f"e.g. {path}.{first}=...), got {value!r}")
            _apply_section(current, value, path + ".", source)
            continue
        template = getattr(type(obj)(), key)
        setattr(obj, key, _coerce(path, value, template, hints[key], source))


def updated(section: Any, values: Dict[str, Any], source: str = "settings") -> Any:
    """A copy of the config dataclass ``section`` with ``values`` set, checked as a config file's are; a
    nested setting by its dotted name: ``updated(MappingConfig(), {"iterations": 5, "insert.stride": 2})``."""
    import copy

    out = copy.deepcopy(section)
    for key, value in values.items():
        _apply_section(out, _nested(key.split("."), value), "", source)
    return out


def _nested(parts: list, value: Any) -> dict:
    """``["a", "b", "c"], v`` -> ``{"a": {"b": {"c": v}}}``."""
    for part in reversed(parts):
        value = {part: value}
    return value


def parse_override(text: str) -> dict:
    """``"grid.voxel_size=0.05"`` -> ``{"grid": {"voxel_size": 0.05}}``, ``"mapping.insert.stride=2"`` ->
    ``{"mapping": {"insert": {"stride": 2}}}`` (the value parsed as YAML)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value, e.g. grid.voxel_size=0.05")
    key, raw = text.split("=", 1)
    parts = key.strip().split(".")
    if len(parts) < 2 or not all(parts):
        raise ConfigError(f"--set {text!r}: key must be section.name (or section.subsection.name), e.g. "
                          f"mapping.keyframe_every")
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {text!r}: value is not valid YAML ({exc})") from None
    return _nested(parts, value)


def _read_yaml(path: Path) -> dict:
    try:
        with open(path, "r", encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    return data or {}


def layout_config(dataset: Optional[str], fmt: str = "auto", gt: Optional[str] = None) -> Optional[str]:
    """The packaged config a dataset's layout calls for, or None: ``replica.yaml`` for the Replica layout (its
    depth range); ``scannet.yaml`` where the ground truth is ScanNet's own (its 19-class protocol: the
    exclusion belongs to ScanNet's labels, not to the folder layout, so points.ply GT keeps every class)."""
    from .errors import DataError
    from .io.detect import detect_format
    from .io.groundtruth import find_ground_truth

    if not dataset:
        return None
    try:
        layout = detect_format(dataset) if fmt == "auto" else fmt
    except DataError:
        return None  # the command itself reports the bad folder
    if layout == "replica":
        return "replica.yaml"
    if layout == "scannet" and (find_ground_truth(gt or dataset) or "").startswith("scannet native"):
        return "scannet.yaml"
    return None


def load_config(paths: Iterable[str] = (), overrides: Iterable[str] = ()) -> Config:
    """Resolve the packaged defaults, the YAML files in ``paths`` and the ``key=value`` overrides."""
    cfg = Config()
    default = packaged_config("default.yaml")
    _apply(cfg, _read_yaml(default), str(default))
    for p in paths:
        path = Path(p)
        if not path.exists() and not path.is_absolute() and path.parent == Path("."):
            # `--config scannet.yaml` also finds the packaged file of that name.
            packaged = packaged_config(path.name)
            if packaged.exists():
                path = packaged
        _apply(cfg, _read_yaml(path), str(path))
    for text in overrides:
        _apply(cfg, parse_override(text), f"--set {text}")
    validate(cfg)
    return cfg


def validate(cfg: Config) -> None:
    """Range checks that a type check cannot express."""
    checks = [
        (cfg.input.stride >= 1, "input.stride must be >= 1"),
        (cfg.input.max_frames >= 0, "input.max_frames must be >= 0"),
        (cfg.mapping.keyframe_every >= 1, "mapping.keyframe_every must be >= 1"),
        (0.0 <= cfg.mapping.alpha <= 1.0, "mapping.alpha must be in [0, 1]"),
        (cfg.mapping.iterations >= 0 and cfg.mapping.history_keyframes >= 0,
         "mapping.iterations and mapping.history_keyframes must be >= 0"),
        (cfg.mapping.render_scale == "auto" or 0.05 <= cfg.mapping.render_scale <= 1.0,
         "mapping.render_scale must be auto or in [0.05, 1]"),
        (cfg.mapping.insert.stride >= 1, "mapping.insert.stride must be >= 1"),
        (cfg.mapping.insert.every >= 0, "mapping.insert.every must be >= 0 (0: insert at keyframes only)"),
        (not cfg.mapping.gap_history or cfg.mapping.insert.every > 0,
         "mapping.gap_history needs mapping.insert.every > 0 (the frames it keeps are the ones that insert)"),
        (0.0 < cfg.mapping.insert.silhouette <= 1.0, "mapping.insert.silhouette must be in (0, 1]"),
        (cfg.mapping.insert.stretch_clearance >= 0, "mapping.insert.stretch_clearance must be >= 0"),
        (cfg.mapping.prune.scale > 0, "mapping.prune.scale must be > 0"),
        (0.0 < cfg.mapping.depth.alpha_floor <= 1.0, "mapping.depth.alpha_floor must be in (0, 1]"),
        (cfg.mapping.depth.surface_band >= 0 and cfg.mapping.depth.surface_band_rel >= 0,
         "mapping.depth.surface_band and surface_band_rel must be >= 0"),
        (cfg.mapping.cull.depth_margin >= 0 and cfg.mapping.cull.depth_margin_rel >= 0,
         "mapping.cull.depth_margin and depth_margin_rel must be >= 0"),
        (cfg.mapping.cull.depth_window >= 1 and cfg.mapping.cull.depth_window % 2 == 1,
         "mapping.cull.depth_window must be an odd number >= 1"),
        (cfg.mapping.cull.depth_max_window >= cfg.mapping.cull.depth_window,
         "mapping.cull.depth_max_window must be >= mapping.cull.depth_window"),
        (cfg.mapping.quality_views >= 0, "mapping.quality_views must be >= 0"),
        (cfg.window.size >= 1 and cfg.window.step >= 1, "window.size and window.step must be >= 1"),
        (cfg.raster.near > 0, "raster.near must be > 0"),
        (cfg.grid.voxel_size > 0, "grid.voxel_size must be > 0"),
        (cfg.grid.pixel_stride >= 1, "grid.pixel_stride must be >= 1"),
        (cfg.eval.radius > 0, "eval.radius must be > 0"),
        (set(cfg.clustering.cues) <= {"O", "X", "V"}, "clustering.cues must be a subset of [O, X, V]"),
        (cfg.clustering.visibility.stride >= 1, "clustering.visibility.stride must be >= 1"),
        (0 < cfg.clustering.visibility.ratio <= 1 and 0 < cfg.clustering.visibility.contained_ratio <= 1,
         "clustering.visibility.ratio and contained_ratio must be in (0, 1]"),
        (0 <= cfg.fusion.fragment_ratio <= 1, "fusion.fragment_ratio must be in [0, 1]"),
        (0 <= cfg.fusion.consensus <= 1, "fusion.consensus must be in [0, 1] (0 = off)"),
        (0 <= cfg.fusion.split_consensus <= 1, "fusion.split_consensus must be in [0, 1] (0 = off)"),
        (0 <= cfg.fusion.cross_consensus <= 1, "fusion.cross_consensus must be in [0, 1] (0 = off)"),
        (cfg.fusion.min_new_instance_voxels >= 0, "fusion.min_new_instance_voxels must be >= 0"),
    ]
    if cfg.input.intrinsics is not None:
        checks.append((len(cfg.input.intrinsics) == 4, "input.intrinsics must be [fx, fy, cx, cy]"))
    for ok, msg in checks:
        if not ok:
            raise ConfigError(msg)


def upgraded(data: dict) -> dict:
    """A saved config's sections (a run's ``config.yaml`` without its ``run`` section) as this version writes
    them: the ``RENAMED`` keys in their new places, every setting present. ``data`` as it is where it does
    not read (then it simply compares as other settings)."""
    cfg = Config()
    try:
        _apply(cfg, data, "saved config")
    except ConfigError:
        return data
    return yaml.safe_load(yaml.safe_dump(cfg.to_dict()))


def load_run_config(path: os.PathLike | str):
    """The config a run wrote (``RUN/config.yaml``) and its extra ``run`` section (dataset, command)."""
    path = Path(path)
    data = _read_yaml(path)
    extra = data.pop("run", None) or {}
    cfg = Config()
    _apply(cfg, data, str(path))
    validate(cfg)
    return cfg, extra


def dump_config(cfg: Config, path: os.PathLike | str, extra: Optional[dict] = None) -> None:
    """Write the resolved config (plus ``extra`` sections, e.g. the command line) atomically."""
    from .io.atomic import atomic_write_text

    data = cfg.to_dict()
    if extra:
        data.update(extra)
    atomic_write_text(path, yaml.safe_dump(data, sort_keys=False))
