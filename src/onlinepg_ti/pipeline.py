"""``onlinepg-ti run``: stream -> keyframes -> fusion -> outputs (DATA.md §4), with per-stage timings.

For now the fusion is the numpy reference (``fusion.method = reference``); the 3DGS mapper, the window
clustering and the bidirectional matching replace its insides later, behind the same interface.
A keyframe is every ``mapping.keyframe_every``-th frame of the (strided) stream, as in the paper; only
keyframes are read, so FPS counts all frames of the stream over the wall time (VLM time excluded).
"""
from __future__ import annotations

import logging
import resource
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, Optional

import numpy as np

from .config import Config, dump_config
from .errors import DataError
from .io.detect import open_sequence
from .io.groundtruth import find_ground_truth
from .io.outputs import instance_table, write_grid, write_json, write_panoptic_ply
from .io.priors import PriorsReader, read_text_embeddings
from .reference.fusion import ReferenceFusion

log = logging.getLogger("onlinepg_ti")
STAGES = ("preprocess", "optimize", "cluster", "fuse")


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


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(dataset: str, out: str, cfg: Config, gt: Optional[str] = None, evaluate: bool = True,
        progress: Optional[Callable[[int, int, dict], None]] = None, command: Optional[list] = None) -> RunResult:
    """Map ``dataset`` into ``out``. Bad priors either stop the run (after saving what was mapped) or are
    skipped (``input.bad_priors = skip``); unreadable frames are always skipped with a warning."""
    t_start = time.perf_counter()
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "PARTIAL.json").unlink(missing_ok=True)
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

    fusion = ReferenceFusion(cfg.grid.voxel_size, cfg.grid.max_depth, cfg.grid.pixel_stride)
    stages: Dict[str, float] = {s: 0.0 for s in STAGES}
    kf_idx = list(range(0, len(seq), cfg.mapping.keyframe_every))
    n_kf = n_kf_priors = 0
    warnings: list = []
    error: Optional[DataError] = None
    step = 0
    for step, i in enumerate(kf_idx):
        t0 = time.perf_counter()
        try:
            frame = seq.load(i)
        except DataError as exc:
            log.warning("skipping keyframe %s: %s", seq.refs[i].stem, exc)
            warnings.append(str(exc))
            continue
        if not np.any(frame.depth > 0):
            log.warning("skipping keyframe %s: no valid depth", frame.stem)
            warnings.append(f"{seq.refs[i].depth}: no valid depth")
            continue
        H, W = frame.depth.shape
        try:
            pri = priors.read(frame.stem, H, W) if priors.exists else None
        except DataError as exc:
            if cfg.input.bad_priors == "skip":
                log.warning("keyframe %s mapped for geometry only: %s", frame.stem, exc)
                warnings.append(str(exc))
                pri = None
            else:
                error = exc
                break
        t1 = time.perf_counter()
        stages["preprocess"] += t1 - t0
        fusion.integrate(frame, pri)
        stages["fuse"] += time.perf_counter() - t1
        n_kf += 1
        n_kf_priors += pri is not None and pri.dim is not None
        if progress:
            progress(step + 1, len(kf_idx), {"voxels": fusion.n})

    if priors.exists and n_kf and not n_kf_priors and error is None:
        have = sorted(priors.available_stems())[:3]
        want = [seq.refs[i].stem for i in kf_idx[:3]]
        msg = (f"{priors_dir} has priors, but none for the keyframes: keyframe stems look like {want}, "
               f"prior files like {have}; everything was mapped for geometry only")
        log.warning(msg)
        warnings.append(msg)
    t2 = time.perf_counter()
    grid = fusion.grid(text, cfg.fusion.min_instance_voxels)
    names = text.names if text else None
    instances = instance_table(grid.centers, grid.voxel_size, grid.F, grid.T, grid.semantic, names,
                               text.embeddings if text else None)
    write_grid(out_dir / "grid.npz", grid)
    write_panoptic_ply(out_dir / "panoptic.ply", grid.centers, grid.semantic, grid.T)
    write_json(out_dir / "instances.json", {"vocabulary": names, "instances": instances})
    stages["fuse"] += time.perf_counter() - t2
    wall = time.perf_counter() - t_start
    frames_done = len(seq) if error is None else kf_idx[step]  # a failed run reached keyframe `step`
    timings = {
        "frames": int(frames_done), "keyframes": n_kf, "wall_s": round(wall, 3),
        "fps": round(frames_done / wall, 3) if wall > 0 else None, "peak_rss_mb": round(peak_rss_mb(), 1),
        "stages_s": {k: round(v, 3) for k, v in stages.items()},
        "stages_run": ["preprocess", "fuse"], "fusion": cfg.fusion.method, "partial": error is not None,
    }
    write_json(out_dir / "timings.json", timings)
    result = RunResult(out_dir, int(frames_done), n_kf, n_kf_priors, len(grid.coords),
                       len(instances), timings, partial=error is not None, warnings=warnings)
    if error is not None:
        write_json(out_dir / "PARTIAL.json", {"error": str(error), "keyframes_fused": n_kf})
        raise error
    gt_dir = gt or (dataset if find_ground_truth(dataset) else None)
    if evaluate and gt_dir and text is not None:
        from .eval.evaluate import evaluate_run

        name = Path(gt_dir).resolve().name
        try:
            m = evaluate_run(out_dir, gt_dir, cfg.eval.radius, cfg.eval.exclude_classes)
        except DataError as exc:
            # The map is written and valid; a GT that does not fit the vocabulary is for `eval` to report.
            log.warning("mapping done, evaluation skipped: %s", exc)
            result.warnings.append(f"evaluation skipped: {exc}")
            return result
        result.metrics = {"scenes": {name: m}, "mean": {k: m[k] for k in ("mIoU", "mAcc", "PRQ_T", "PRQ_S")}}
        write_json(out_dir / "metrics.json", result.metrics)
    return result
