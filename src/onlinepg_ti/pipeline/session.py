"""``onlinepg-ti run``: stream -> keyframes -> 3DGS mapping -> fusion -> outputs (the README's outputs).

Per keyframe (every ``mapping.keyframe_every``-th frame of the strided stream, as in the paper): stage #1
reads it, inserts Gaussians (``mapping.mapper``) and lifts its masks to 3D segments, stage #2 optimises the
map; each time the sliding window moves, stage #3 clusters it into a local map (``panoptic.local_map``) and
stage #4 matches and fuses that into the global map (``panoptic.global_map``). ``fusion.method = reference``
replaces #3-#4 by the numpy baseline (every keyframe fused per voxel, no masks); it is also what a run
without priors uses, for the geometry.
Only keyframes are read (and, with ``mapping.insert_every`` > 0, the frames of ``gap_frames``, which insert
Gaussians in stage #1 too), so FPS counts all frames of the stream over the wall time (VLM time excluded).

``checkpoint_every = N`` writes the whole state to ``checkpoint.npz`` (atomically) every N keyframes;
``resume=True`` continues from it and ends with the same map as an uninterrupted run (the history draws are
seeded per keyframe and the CPU kernels are deterministic). The checkpoint is removed when the run ends.
"""
from __future__ import annotations

import json
import logging
import resource
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np
import yaml

from .config import Config, dump_config
from .memory import array_mb
from .errors import DataError
from .io.detect import open_sequence
from .io.groundtruth import find_ground_truth
from .io.gaussian_ply import write_gaussian_ply
from .io.outputs import write_grid, write_json, write_npz, write_panoptic_ply
from .io.priors import PriorsReader, read_text_embeddings
from .panoptic.baseline import ReferenceFusion

log = logging.getLogger("onlinepg_ti")
STAGES = ("preprocess", "optimize", "cluster", "fuse")
CHECKPOINT = "checkpoint.npz"
KF_TIME_COLUMNS = 10  # _Loop.kf_times row width


@dataclass
class RunResult:
    out: Path
    frames: int
    keyframes: int
    keyframes_with_priors: int
    voxels: int
    instances: int
    timings: dict
    metrics: Optional[dict] = None
    partial: bool = False
    warnings: list = field(default_factory=list)
    quality: Optional[dict] = None
    degraded: list = field(default_factory=list)  # timings.json's ``degraded``


def gap_frames(keyframe: int, keyframe_every: int, insert_every: int, n_frames: int) -> List[int]:
    """The frames after keyframe ``keyframe`` and before the next one that insert Gaussians with
    ``mapping.insert_every`` = ``insert_every`` (> 0): those whose offset from it is a multiple of
    ``insert_every``. Empty when it is 0 (the paper: keyframes only)."""
    if insert_every <= 0:
        return []
    end = min(keyframe + keyframe_every, n_frames)
    return list(range(keyframe + insert_every, end, insert_every))


def held_out_frame(keyframe: int, keyframe_every: int, insert_every: int, n_frames: int) -> Optional[int]:
    """The quality view between keyframe ``keyframe`` and the next: the frame half-way, or, if that one
    inserted Gaussians (``gap_frames``), the frame nearest half-way (the later one first) that the mapper
    never read. None if half-way is past the stream's end or every frame between was read."""
    half = max(keyframe_every // 2, 1)
    mid = keyframe + half
    if mid >= n_frames or half >= keyframe_every:
        return None
    read = set(gap_frames(keyframe, keyframe_every, insert_every, n_frames))
    for d in range(keyframe_every):
        for j in (mid + d, mid - d):
            if keyframe < j < min(keyframe + keyframe_every, n_frames) and j not in read:
                return j
    return None


def peak_rss_mb() -> float:
    """This process's peak resident memory in MiB. Linux: VmHWM of /proc/self/status, because getrusage's
    ru_maxrss of a process started by fork + exec also counts the parent's resident memory at the fork
    (a run launched by a 5 GB parent reported 5 GB)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0




def _config_text(cfg: Config) -> str:
    """The settings a checkpoint must be resumed with: all but ``input.bad_priors``, which decides only what
    the keyframe a run stopped at does on resume (``--set input.bad_priors=skip`` continues past it)."""
    d = cfg.to_dict()
    d["input"] = {k: v for k, v in d["input"].items() if k != "bad_priors"}
    return yaml.safe_dump(d, sort_keys=True)


@dataclass
class _Loop:
    """What the keyframe loop has accumulated besides the mapper and the fusion (checkpointed with them)."""

    next_step: int = 0
    n_kf: int = 0
    n_kf_priors: int = 0
    wall_before: float = 0.0  # wall time of earlier (interrupted) processes of this run
    stages: Dict[str, float] = field(default_factory=lambda: {s: 0.0 for s in STAGES})
    warnings: List[str] = field(default_factory=list)
    # per keyframe: index, insert s, optimise s, Gaussians, Gaussians touching its views, Gaussians optimised,
    # tile-Gaussian pairs per render, renders, Gaussians behind a view's observed depth (mean over its views),
    # seconds of the optimisation in its map-wide steps (MapperStats.map_wide_s)
    kf_times: List[List[float]] = field(default_factory=list)
    # frames mapped with less than they should have (no priors, half of them, skipped): frame, file, reason
    degraded: List[dict] = field(default_factory=list)

    def degrade(self, frame: int, path, reason: str) -> None:
        """Name a degraded frame: a warning now, a row of ``timings.json``'s ``degraded`` at the end."""
        log.warning("frame %d degraded: %s: %s", frame, path, reason)
        self.degraded.append({"frame": int(frame), "file": str(path), "reason": reason})


def save_checkpoint(path: Path, cfg: Config, loop: _Loop, wall: float, fusion, mapper, local=None,
                    views: Optional[dict] = None) -> None:
    """The whole state of a run after ``loop.next_step`` keyframes, written atomically. ``fusion`` is the
    ``ReferenceFusion`` or the ``GlobalMap``: both have ``state_dict``/``load_state``; ``views`` the keyframe
    views kept for ``fusion.consensus``."""
    d = {f"fusion/{k}": v for k, v in fusion.state_dict().items()}
    if views:
        vs = list(views.values())
        d["views/keyframes"] = np.array(list(views), np.int64)
        d["views/pose"] = np.stack([v.pose for v in vs])
        d["views/intrinsics"] = np.array([[v.intrinsics.fx, v.intrinsics.fy, v.intrinsics.cx, v.intrinsics.cy,
                                           v.intrinsics.width, v.intrinsics.height, v.vis_stride] for v in vs])
        d["views/depth"] = np.stack([v.depth_small for v in vs])
        d["views/mask"] = np.stack([v.mask_small for v in vs])
    if local is not None:
        d["local/state"] = np.array(json.dumps(local.state()))
    if mapper is not None:
        d.update({f"mapper/{k}": v for k, v in mapper.state_dict().items()})
    d["loop/ints"] = np.array([loop.next_step, loop.n_kf, loop.n_kf_priors], np.int64)
    d["loop/stages"] = np.array([loop.stages[s] for s in STAGES], np.float64)
    d["loop/wall"] = np.array(wall, np.float64)
    d["loop/warnings"] = np.array(loop.warnings, dtype=str)
    d["loop/degraded"] = np.array(json.dumps(loop.degraded))
    d["loop/kf_times"] = np.array(loop.kf_times, np.float64).reshape(-1, KF_TIME_COLUMNS)
    d["config"] = np.array(_config_text(cfg))
    write_npz(path, **d)


def load_checkpoint(path: Path, cfg: Config, seq, fusion, mapper, local=None,
                    priors: Optional[PriorsReader] = None, views: Optional[dict] = None) -> _Loop:
    """Restore a checkpoint into ``fusion``, ``mapper`` and ``views``; the keyframe images are re-read from
    ``seq``."""
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as exc:
        raise DataError(path, f"checkpoint could not be read ({exc}); delete it to start again") from None
    if str(d["config"]) != _config_text(cfg):
        raise DataError(path, "checkpoint was written with another configuration; resume with the same "
                              "--config/--set options, or delete it to start again")
    fusion.load_state({k[7:]: v for k, v in d.items() if k.startswith("fusion/")})
    if views is not None and "views/keyframes" in d:
        from .io.frame import Intrinsics
        from .panoptic.output import KeyframeView

        for k, P, (fx, fy, cx, cy, w, h, st), dep, msk in zip(d["views/keyframes"], d["views/pose"],
                                                              d["views/intrinsics"], d["views/depth"],
                                                              d["views/mask"]):
            views[int(k)] = KeyframeView(P, Intrinsics(fx, fy, cx, cy, int(w), int(h)), int(st), dep, msk)
    if mapper is not None:
        md = {k[7:]: v for k, v in d.items() if k.startswith("mapper/")}
        def reread(indices, make) -> list:
            return [make(f.index, f.stem, f.rgb, f.depth, f.pose, f.intrinsics) for f in map(seq.load, map(int, indices))]

        mapper.load_state(md, reread(md["kf/index"], mapper.view),
                          reread(md.get("gap/index", []), mapper.gap_view))  # gap views: mapping.gap_history
    if local is not None and "local/state" in d:
        st = json.loads(str(d["local/state"]))
        observations = []
        for i, kf in zip(st["frames"], st["keyframes"]):
            f = seq.load(int(i))
            H, W = f.depth.shape
            observations.append(local.observe(int(kf), f, priors.read(f.stem, H, W) if priors.exists else None))
        local.restore(st, observations)
    ints = d["loop/ints"]
    loop = _Loop(int(ints[0]), int(ints[1]), int(ints[2]), float(d["loop/wall"]))
    loop.stages = {s: float(v) for s, v in zip(STAGES, d["loop/stages"])}
    loop.warnings = [str(w) for w in d["loop/warnings"]]
    loop.degraded = json.loads(str(d["loop/degraded"])) if "loop/degraded" in d else []
    kt = d["loop/kf_times"]  # older checkpoints have fewer columns; the missing ones read as unknown (-1)
    loop.kf_times = np.pad(kt, ((0, 0), (0, KF_TIME_COLUMNS - kt.shape[1])), constant_values=-1).tolist()
    return loop


def _load_or_skip(seq, i: int, kind: str, loop: _Loop):
    """Frame ``i``, or None (named in ``loop.degraded``) if it cannot be read or has no valid depth."""
    try:
        frame = seq.load(i)
    except DataError as exc:
        loop.warnings.append(str(exc))
        loop.degrade(i, exc.path or seq.refs[i].depth, f"{kind} skipped: {exc.problem}")
        return None
    if not np.any(frame.depth > 0):
        loop.warnings.append(f"{seq.refs[i].depth}: no valid depth")
        loop.degrade(i, seq.refs[i].depth, f"{kind} skipped: no valid depth")
        return None
    return frame


def _check_priors(loop: _Loop, frame, pri, priors: PriorsReader) -> None:
    """Name a keyframe that gets less than both priors from a folder that has priors (``loop.degraded``)."""
    stem = frame.stem
    if pri is None:
        loop.degrade(frame.index, priors.root / "masks" / f"{stem}.png",
                     "no priors (no mask, no features): mapped for geometry only")
    elif pri.masks is None:
        loop.degrade(frame.index, priors.root / "masks" / f"{stem}.png",
                     "features without a mask: no segments from this keyframe")
    elif pri.dim is None:
        loop.degrade(frame.index, priors.root / "features" / f"{stem}.npy",
                     "mask without features: its segments get no language features")


def _insert_gap_frames(seq, mapper, keyframe: int, cfg: Config, loop: _Loop) -> float:
    """Stage #1 for the ``gap_frames`` after ``keyframe`` (``mapping.insert_every``): each inserts what the map
    misses. A frame that fails to load or has no valid depth is skipped with a warning. Returns the seconds."""
    t0 = time.perf_counter()
    m = cfg.mapping
    for j in gap_frames(keyframe, m.keyframe_every, m.insert_every, len(seq)):
        f = _load_or_skip(seq, j, "frame", loop)
        if f is not None:
            mapper.add_gap_frame(f.rgb, f.depth, f.pose, f.intrinsics, f.index, f.stem)
    return time.perf_counter() - t0


def _quality(seq, mapper, cfg: Config) -> dict:
    """PSNR and depth L1 at full resolution on evenly spaced keyframes and frames between keyframes.

    With ``mapping.insert_every`` the frames between keyframes that the mapper read insert Gaussians too, so
    the keyframes-only bound (``kf_seen``, ``psnr_seen_exact``) is joined by the same bound over every frame
    it read (``read_seen``, ``psnr_read_seen_exact``: keyframes and those frames at the optimisation
    resolution, as the keyframes are kept; the frames are re-read here unless ``gap_history`` kept them)."""
    from .mapping.quality import keyframe_seen, seen_bound, summarize_views, view_quality
    from .raster.rasterizer import Camera

    def pick(idx: List[int]) -> List[int]:
        k = cfg.mapping.quality_views
        if k <= 0 or not idx:
            return []
        return [idx[j] for j in sorted(set(np.linspace(0, len(idx) - 1, min(k, len(idx))).round().astype(int)))]

    mapped = [k.index for k in mapper.keyframes]
    m = cfg.mapping
    between = [j for j in (held_out_frame(i, m.keyframe_every, m.insert_every, len(seq)) for i in mapped)
               if j is not None]
    result = {}
    views = (("keyframes", pick(mapped)), ("non_keyframes", pick(between)))
    kfs = [(k.depth, k.camera) for k in mapper.keyframes]
    read = list(kfs)  # (depth, camera) of every frame the mapper read: the keyframes, then the gap frames
    kept = {v.index: v for v in mapper.gap_views}  # gap_history keeps them as views: no need to re-read those
    for j in mapper.gap_read if any(idx for _, idx in views) else []:
        if j in kept:
            read.append((kept[j].depth, kept[j].camera))
            continue
        try:
            f = seq.load(j)
        except DataError as exc:
            log.warning("quality: frame %d left out of read_seen: %s", j, exc)
            continue
        v = mapper.view(f.index, f.stem, f.rgb, f.depth, f.pose, f.intrinsics, keep_full=False)
        read.append((v.depth, v.camera))
    for name, idx in views:
        rows = []
        for i in idx:
            try:
                f = seq.load(i)
            except DataError as exc:
                log.warning("quality: skipping %s", exc)
                continue
            cam = Camera.from_intrinsics(f.pose, f.intrinsics)
            out = mapper.render(cam)
            q = view_quality(out, f.rgb, f.depth, keyframe_seen(f.depth, cam, kfs), cfg.mapping.depth_eval,
                             cfg.mapping.depth_alpha_floor)
            if mapper.gap_read:
                q["read_seen"], q["psnr_read_seen_exact"] = seen_bound(out, f.rgb, f.depth,
                                                                       keyframe_seen(f.depth, cam, read))
            rows.append({"frame": int(i), "stem": f.stem, **{k: round(v, 4) for k, v in q.items()}})
        result[name] = {**summarize_views(rows), "frames": rows}
    return result


def _view_frames(viewer, seq, upto: int) -> None:
    """Log the frames the run skips (those between keyframes) up to ``upto``, for the viewer's timeline."""
    for j in range(viewer.last_frame + 1, upto):
        try:
            viewer.frame(seq.load(j))
        except DataError:  # an unreadable frame between keyframes: the run never reads it either
            viewer.last_frame = j


def _view_window(viewer, fusion, text, win) -> None:
    """The global map after a window's fusion: voxels by fused instance, boxes labelled by class."""
    from .panoptic.voxels import classify_voxels, unpack_keys
    from .viewer import instance_boxes

    r = fusion.sorted_rows[:fusion.n]
    centers = (unpack_keys(fusion.sorted_keys[:fusion.n]).astype(np.float64) + 0.5) * fusion.voxel_size
    T = fusion.T[r]
    cls = classify_voxels(fusion._features_at(r), fusion.C[r], text) if text is not None and fusion.D else None
    boxes = instance_boxes(centers, T, cls, text.names if text is not None else None)
    cams = np.array([o.pose[:3, 3] for o in win])
    viewer.panoptic(win[-1].frame_index, centers, T, boxes, cams, [o.frame_index for o in win])


def run(dataset: str, out: str, cfg: Config, gt: Optional[str] = None, evaluate: bool = True,
        progress: Optional[Callable[[int, int, dict], None]] = None, command: Optional[list] = None,
        checkpoint_every: int = 0, resume: bool = False, overwrite: bool = False, viewer=None) -> RunResult:
    """Map ``dataset`` into ``out``. Bad priors either stop the run (after saving what was mapped) or are
    skipped (``input.bad_priors = skip``); unreadable frames are always skipped with a warning. The run holds
    ``out``'s lock; a folder with a finished run of another dataset or config needs ``overwrite``. ``viewer``:
    a ``viewer.RerunViewer`` the run logs into as it goes (it reads the run's state, changes nothing)."""
    import yaml

    from .io.run_folder import check_replace, run_lock

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    with run_lock(out_dir):
        if not resume:
            check_replace(out_dir, dataset, yaml.safe_load(yaml.safe_dump(cfg.to_dict())), overwrite)
        try:
            return _run(dataset, out_dir, cfg, gt, evaluate, progress, command, checkpoint_every, resume, viewer)
        finally:
            if viewer is not None:
                viewer.close()


def _run(dataset: str, out_dir: Path, cfg: Config, gt: Optional[str], evaluate: bool,
         progress: Optional[Callable[[int, int, dict], None]], command: Optional[list], checkpoint_every: int,
         resume: bool, viewer=None) -> RunResult:
    from .mapping.mapper import GaussianMapper
    from .raster.rasterizer import RasterConfig

    t_start = time.perf_counter()
    (out_dir / "PARTIAL.json").unlink(missing_ok=True)
    ck_path = out_dir / CHECKPOINT
    dump_config(cfg, out_dir / "config.yaml", extra={"run": {"dataset": str(Path(dataset).resolve()),
                                                            "command": command or []}})
    seq = open_sequence(dataset, cfg.input.format, cfg.input.stride, cfg.input.max_frames, cfg.input.intrinsics)
    priors_dir = Path(cfg.input.priors) if cfg.input.priors else Path(dataset) / "priors"
    priors = PriorsReader(priors_dir)
    text = None
    tpath = priors_dir / "text_embeddings.npz"
    if tpath.exists():
        text = read_text_embeddings(tpath)
        shutil.copyfile(tpath, out_dir / "text_embeddings.npz")
    elif priors.exists:
        log.warning("%s not found: voxels get features but no class", tpath)

    method = cfg.fusion.method
    if method == "onlinepg" and not priors.exists:
        log.info("no priors in %s: the grid is fused from the depth alone (fusion.method = reference)", priors_dir)
        method = "reference"
    if method == "onlinepg":
        from .panoptic.global_map import GlobalMap

        fusion = GlobalMap(cfg.grid.voxel_size, cfg.matching.mode, cfg.fusion.feature_grid, cfg.fusion.feature_voxels,
                           cfg.matching.feature_samples)
    else:
        fusion = ReferenceFusion(cfg.grid.voxel_size, cfg.grid.max_depth, cfg.grid.pixel_stride)
    mapper = (GaussianMapper(cfg.mapping, cfg.runtime.seed, raster=RasterConfig.from_settings(cfg.raster),
                             max_depth=cfg.grid.max_depth) if cfg.mapping.enabled else None)
    gt_dir = gt or (dataset if find_ground_truth(dataset) else None)
    local = None
    views: dict = {}  # keyframe -> KeyframeView, for fusion.consensus
    if priors.exists:
        from .panoptic.local_map import LocalMapStage
        from .panoptic.output import KeyframeView

        gt_vox = gt_things = None
        if gt_dir and evaluate:
            from .eval.local import gt_voxel_instances
            from .io.groundtruth import read_ground_truth

            try:
                g = read_ground_truth(gt_dir)
                gt_vox = gt_voxel_instances(g.points, g.instance, cfg.grid.voxel_size)
                thing = (g.semantic >= 0) & ~g.stuff[np.maximum(g.semantic, 0)]
                gt_things = gt_voxel_instances(g.points, np.where(thing, g.instance, -1), cfg.grid.voxel_size)
            except DataError as exc:  # reported again (and decided on) by the evaluation at the end
                log.warning("window scores skipped: %s", exc)
        tags = (lambda: (mapper.store.tag("keyframe"), mapper.store.tag("mask_id"))) if mapper is not None else None
        on_local_map = None
        keep_views = cfg.fusion.reads_views
        if method == "onlinepg":
            def on_local_map(win, inst, grid):  # stage #4, once per window
                row = fusion.fuse(grid)
                if viewer is not None:
                    _view_window(viewer, fusion, text, win)
                if keep_views:  # the keyframe masks the output layer's consensus merge and split read
                    for o in win:
                        views.setdefault(o.keyframe, KeyframeView(o.pose, o.intrinsics, o.vis_stride, o.depth_small,
                                                                  o.mask_small))
                loop.stages["fuse"] += row["fuse_s"]
                if gt_things is not None:  # the global instances so far against the GT objects (not timed)
                    from .eval.local import global_map_diagnostics
                    r = fusion.sorted_rows[:fusion.n]
                    row["global_instances"] = global_map_diagnostics(fusion.sorted_keys[:fusion.n], fusion.T[r],
                                                                     *gt_things)
                return row
        score_window = None
        if gt_vox is not None:
            from .eval.local import window_scores

            def score_window(inst):
                return window_scores(inst, *gt_vox)
        local = LocalMapStage(cfg, score_window, on_local_map=on_local_map, gaussian_tags=tags)
    kf_idx = list(range(0, len(seq), cfg.mapping.keyframe_every))
    loop = _Loop()
    if resume and ck_path.exists():
        loop = load_checkpoint(ck_path, cfg, seq, fusion, mapper, local, priors, views)
        log.info("resuming after keyframe %d of %d from %s", loop.next_step, len(kf_idx), ck_path)
    elif resume:
        log.warning("--resume: no %s in %s, starting from the beginning", CHECKPOINT, out_dir)
    stages, warnings = loop.stages, loop.warnings
    error: Optional[DataError] = None
    step = loop.next_step
    for step in range(loop.next_step, len(kf_idx)):
        i = kf_idx[step]
        if viewer is not None:
            _view_frames(viewer, seq, i)
        t0 = time.perf_counter()
        frame = _load_or_skip(seq, i, "keyframe", loop)
        if frame is not None:
            H, W = frame.depth.shape
            named = False  # the keyframe's degradation is named already
            try:
                pri = priors.read(frame.stem, H, W) if priors.exists else None
            except DataError as exc:
                if cfg.input.bad_priors == "skip":
                    warnings.append(str(exc))
                    loop.degrade(frame.index, exc.path, f"bad prior skipped ({exc.problem}): mapped for geometry only")
                    pri, named = None, True
                else:  # checkpointed where it stopped: --resume retries this keyframe once the prior is fixed
                    save_checkpoint(ck_path, cfg, loop, loop.wall_before + time.perf_counter() - t_start,
                                    fusion, mapper, local, views)
                    error = DataError(exc.path, f"{exc.problem}. The run stopped at keyframe {step + 1} of "
                                                f"{len(kf_idx)} and saved its state: fix the file and rerun with "
                                                "--resume to continue from there (or add --set "
                                                "input.bad_priors=skip to map that keyframe for geometry only)")
                    break
            if priors.exists and not named:
                _check_priors(loop, frame, pri, priors)
            t_ins = time.perf_counter()
            if mapper is not None:
                mapper.add_keyframe(frame.index, frame.stem, frame.rgb, frame.depth, frame.pose, frame.intrinsics,
                                    pri.masks if pri is not None else None)
            t1 = time.perf_counter()
            stages["preprocess"] += t1 - t0
            if mapper is not None:
                mapper.optimize()
            t2 = time.perf_counter()
            stages["optimize"] += t2 - t1
            if method == "reference":
                fusion.integrate(frame, pri)
            t3 = time.perf_counter()
            stages["fuse"] += t3 - t2
            if local is not None:
                obs = local.observe(loop.n_kf, frame, pri)  # 3D segment initialisation: stage #1
                stages["preprocess"] += time.perf_counter() - t3
                stages["cluster"] += local.push(obs)
            if mapper is not None:
                loop.kf_times.append([float(i), t1 - t_ins, t2 - t1, float(len(mapper)), float(mapper.stats.touching),
                                      float(mapper.stats.optimised),
                                      mapper.stats.pairs_per_render, float(mapper.stats.renders),
                                      float(mapper.stats.behind), mapper.stats.map_wide_s])
            loop.n_kf += 1
            loop.n_kf_priors += pri is not None and pri.dim is not None
            if viewer is not None:
                viewer.frame(frame, pri.masks if pri is not None else None)
                if mapper is not None:
                    prm = mapper.store.params()
                    viewer.gaussians(frame.index, prm.means, prm.colors,
                                     mapper.store.tag("keyframe") == len(mapper.keyframes) - 1)
        if mapper is not None and cfg.mapping.insert_every > 0:
            stages["preprocess"] += _insert_gap_frames(seq, mapper, i, cfg, loop)
        loop.next_step = step + 1
        elapsed = loop.wall_before + time.perf_counter() - t_start
        if checkpoint_every and loop.next_step % checkpoint_every == 0 and loop.next_step < len(kf_idx):
            save_checkpoint(ck_path, cfg, loop, elapsed, fusion, mapper, local, views)
        if viewer is not None:
            viewer.stats(i, stages, min(kf_idx[step] + cfg.mapping.keyframe_every, len(seq)) / max(elapsed, 1e-9))
        if progress:
            frames = min(kf_idx[step] + cfg.mapping.keyframe_every, len(seq))
            info = {"FPS": f"{frames / max(elapsed, 1e-9):.2f}", "voxels": fusion.n}
            if mapper is not None:
                info["Gaussians"] = len(mapper)
            progress(step + 1, len(kf_idx), info)
    n_kf, n_kf_priors = loop.n_kf, loop.n_kf_priors
    if local is not None and error is None:
        stages["cluster"] += local.flush()  # the last window (its fusion is counted in #4 by the callback)
        write_json(out_dir / "windows.json", local.windows)

    if priors.exists and n_kf and not n_kf_priors and error is None:
        have = sorted(priors.available_stems())[:3]
        want = [seq.refs[i].stem for i in kf_idx[:3]]
        msg = (f"{priors_dir} has priors, but none for the keyframes: keyframe stems look like {want}, "
               f"prior files like {have}; everything was mapped for geometry only")
        log.warning(msg)
        warnings.append(msg)
    t2 = time.perf_counter()
    fc = cfg.fusion
    map_mb = fusion.memory_mb() if hasattr(fusion, "memory_mb") else array_mb(fusion)  # before grid() frees it
    grid = (fusion.grid(text, fc.min_instance_voxels, fc.split_instances, fc.instances, fc.fragment_ratio,
                        fc.consensus, list(views.values()), min_new_voxels=fc.min_new_instance_voxels, release=True,
                        split_consensus=fc.split_consensus)
            if method == "onlinepg"
            else fusion.grid(text, cfg.fusion.min_instance_voxels))
    names = text.names if text else None
    from .panoptic.output import instance_table

    instances, inst_ids, inst_feat = instance_table(grid.centers, grid.voxel_size, grid.F, grid.C, grid.T, names,
                                                    text.embeddings if text else None)
    write_npz(out_dir / "instance_features.npz", ids=inst_ids.astype(np.int32), features=inst_feat,
              class_id=np.array([r["class_id"] for r in instances], np.int32))
    write_grid(out_dir / "grid.npz", grid)
    write_panoptic_ply(out_dir / "panoptic.ply", grid.centers, grid.semantic, grid.T)
    write_json(out_dir / "instances.json", {"vocabulary": names, "instances": instances})
    stages["fuse"] += time.perf_counter() - t2
    if viewer is not None:  # the frames after the last keyframe, and the panoptic map as written
        _view_frames(viewer, seq, len(seq))
        viewer.panoptic(len(seq) - 1, grid.centers, grid.T, instances)
    if mapper is not None:
        from .render import gaussian_labels

        params = mapper.store.params()
        write_gaussian_ply(out_dir / "map.ply", params)
        g_inst, g_cls = gaussian_labels(params.means, {"coords": grid.coords, "voxel_size": grid.voxel_size,
                                                       "T": grid.T}, grid.semantic)
        write_npz(out_dir / "map_tags.npz", keyframe=mapper.store.tag("keyframe"), mask_id=mapper.store.tag("mask_id"),
                  keyframe_frames=np.array([k.index for k in mapper.keyframes], np.int64), instance=g_inst,
                  semantic=g_cls)
    wall = loop.wall_before + time.perf_counter() - t_start
    frames_done = len(seq) if error is None else kf_idx[step]  # a failed run reached keyframe `step`
    timings = {
        "frames": int(frames_done), "keyframes": n_kf, "wall_s": round(wall, 3),
        "fps": round(frames_done / wall, 3) if wall > 0 else None, "peak_rss_mb": round(peak_rss_mb(), 1),
        "stages_s": {k: round(v, 3) for k, v in stages.items()},
        "stages_run": [st for st, on in (("preprocess", True), ("optimize", mapper is not None),
                                         ("cluster", local is not None), ("fuse", True)) if on],
        "fusion": method, "partial": error is not None, "degraded": loop.degraded,
        **({"viewer_s": round(viewer.seconds, 3)} if viewer is not None else {}),
    }
    if local is not None and local.windows:
        timings["windows"] = len(local.windows)
        timings["cluster_s_per_window"] = round(float(np.mean([w["cluster_s"] for w in local.windows])), 4)
        timings["local_grid_s_per_window"] = round(float(np.mean([w["local_grid_s"] for w in local.windows])), 4)
        if method == "onlinepg":
            timings["fuse_s_per_window"] = round(float(np.mean([w["fuse_s"] for w in local.windows])), 4)
    # what holds the memory (MB of numpy arrays; the rest of peak_rss_mb is Taichi, Python and transients):
    # the map's parts at the end, and the largest window's observations and local grids
    memory = {"global_map": map_mb}
    if mapper is not None:
        memory.update(gaussians=array_mb(mapper.store), keyframe_views=array_mb(mapper.keyframes))
    if local is not None and local.windows:
        for k in ("observations", "local_grid"):
            memory[f"window_{k}"] = max(w.get("memory_mb", {}).get(k, 0.0) for w in local.windows)
    timings["memory_mb"] = memory
    if mapper is not None:
        timings["gaussians"] = len(mapper)
        timings["render_scale"] = mapper.cfg.render_scale  # mapping.render_scale as it ran (auto resolved)
        timings["rejected_steps"] = mapper.stats.rejected_steps
        if cfg.mapping.insert_every > 0:
            timings["gap_frames"] = mapper.stats.gap_frames
            timings["gap_inserted"] = mapper.stats.gap_inserted
        if mapper.cfg.free_space_prune != "none":
            timings["free_space_pruned"] = mapper.stats.free_space_pruned
        # touching: Gaussians touching one of the keyframe's views; optimised: those its iterations after the
        # first worked on (mapping.occlusion_cull); pairs_per_render: the mean tile-Gaussian pairs of its renders
        # (the compositing load); renders: how many; behind: Gaussians a view left out as hidden behind its
        # observed depth (mapping.depth_cull; mean over the keyframe's views); map_wide_s: the seconds of its
        # optimisation in the steps that walk the whole map (selection, write-back, pruning; -1 if unknown)
        timings["per_keyframe"] = [{"frame": int(r[0]), "insert_s": round(r[1], 4), "optimize_s": round(r[2], 4),
                                    "gaussians": int(r[3]), "touching": int(r[4]), "optimised": int(r[5]),
                                    "pairs_per_render": round(r[6]), "renders": int(r[7]), "behind": int(r[8]),
                                    "map_wide_s": round(r[9], 4)}
                                   for r in loop.kf_times]
    write_json(out_dir / "timings.json", timings)
    result = RunResult(out_dir, int(frames_done), n_kf, n_kf_priors, len(grid.coords),
                       len(instances), timings, partial=error is not None, warnings=warnings,
                       degraded=loop.degraded)
    if error is not None:
        write_json(out_dir / "PARTIAL.json", {"error": str(error), "keyframes_fused": n_kf})
        raise error
    ck_path.unlink(missing_ok=True)  # the outputs are complete; the checkpoint is large and now stale
    if mapper is not None and cfg.mapping.quality_views:
        tq = time.perf_counter()
        result.quality = _quality(seq, mapper, cfg)
        result.quality["seconds"] = round(time.perf_counter() - tq, 2)
        write_json(out_dir / "quality.json", result.quality)
    if evaluate and gt_dir and text is not None:
        from .eval.evaluate import evaluate_run, mean_over_scenes

        name = Path(gt_dir).resolve().name
        try:
            m = evaluate_run(out_dir, gt_dir, cfg.eval.radius, cfg.eval.exclude_classes)
        except DataError as exc:
            # The map is written and valid; a GT that does not fit the vocabulary is for `eval` to report.
            log.warning("mapping done, evaluation skipped: %s", exc)
            result.warnings.append(f"evaluation skipped: {exc}")
            return result
        result.metrics = {"scenes": {name: m}, "mean": mean_over_scenes({name: m})}
        write_json(out_dir / "metrics.json", result.metrics)
    return result
