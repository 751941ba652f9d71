"""What a run writes when its keyframes are done: the grids and instances (the output layer is the global
map stage's flush), the Gaussian map and its tags, timings.json, quality.json and metrics.json; and what it
shows a viewer on the way."""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import DataError
from ..io.gaussian_ply import write_gaussian_ply
from ..io.outputs import write_grid, write_json, write_npz, write_panoptic_ply
from ..memory import array_mb
from .records import RunResult, peak_rss_mb

log = logging.getLogger("onlinepg_ti")


def view_frames(viewer, seq, upto: int) -> None:
    """Log the frames the run skips (those between keyframes) up to ``upto``, for the viewer's timeline."""
    for j in range(viewer.last_frame + 1, upto):
        try:
            viewer.frame(seq.load(j))
        except DataError:  # an unreadable frame between keyframes: the run never reads it either
            viewer.last_frame = j


def view_window(viewer, fusion, text, win) -> None:
    """The global map after a window's fusion: voxels by fused instance, boxes labelled by class."""
    from ..panoptic.voxels import classify_voxels, unpack_keys
    from ..viewer import instance_boxes

    r = fusion.sorted_rows[:fusion.n]
    centers = (unpack_keys(fusion.sorted_keys[:fusion.n]).astype(np.float64) + 0.5) * fusion.voxel_size
    T = fusion.T[r]
    cls = classify_voxels(fusion._features_at(r), fusion.C[r], text) if text is not None and fusion.D else None
    boxes = instance_boxes(centers, fusion.voxel_size, T, cls, text.names if text is not None else None)
    cams = np.array([o.pose[:3, 3] for o in win])
    viewer.panoptic(win[-1].frame_index, centers, T, boxes, cams, [o.frame_index for o in win])


def write_outputs(s, error: Optional[DataError], step: int):
    """The run's files from session ``s`` (also after ``error``: what was mapped up to keyframe ``step``);
    returns the ``RunResult``. The output layer and the writing of its grids count as stage #4."""
    from ..panoptic.output import instance_table

    out_dir, text, lg, mp = s.out_dir, s.readers.text, s.log, s.mapper
    with lg.timer("fuse"):
        map_mb = s.global_map.memory_mb()  # before the flush frees the map's features
        grid = s.global_map.flush(text)
        names = text.names if text else None
        instances, inst_ids, inst_feat = instance_table(grid.centers, grid.voxel_size, grid.F, grid.C, grid.T,
                                                        names, text.embeddings if text else None)
        write_npz(out_dir / "instance_features.npz", ids=inst_ids.astype(np.int32), features=inst_feat,
                  class_id=np.array([r["class_id"] for r in instances], np.int32))
        write_grid(out_dir / "grid.npz", grid)
        write_panoptic_ply(out_dir / "panoptic.ply", grid.centers, grid.semantic, grid.T)
        write_json(out_dir / "instances.json", {"vocabulary": names, "instances": instances})
    seq = s.readers.seq
    if s.viewer is not None:  # the frames after the last keyframe, and the panoptic map as written
        view_frames(s.viewer, seq, len(seq))
        s.viewer.panoptic(len(seq) - 1, grid.centers, grid.T, instances)
    if mp is not None:
        from ..render import gaussian_labels

        m = mp.mapper
        params = m.store.params()
        write_gaussian_ply(out_dir / "map.ply", params)
        g_inst, g_cls = gaussian_labels(params.means, {"coords": grid.coords, "voxel_size": grid.voxel_size,
                                                       "T": grid.T}, grid.semantic)
        write_npz(out_dir / "map_tags.npz", keyframe=m.store.tag("keyframe"), mask_id=m.store.tag("mask_id"),
                  keyframe_frames=np.array([k.index for k in m.keyframes], np.int64), instance=g_inst,
                  semantic=g_cls)
    frames_done = len(seq) if error is None else s.keyframes[step]  # a failed run reached keyframe `step`
    timings = run_timings(s, s.elapsed(), frames_done, error is not None, map_mb)
    write_json(out_dir / "timings.json", timings)
    result = RunResult(out_dir, int(frames_done), lg.n_kf, lg.n_kf_priors, len(grid.coords), len(instances), timings,
                       partial=error is not None, warnings=lg.warnings, degraded=lg.degraded)
    if error is not None:
        write_json(out_dir / "PARTIAL.json", {"error": str(error), "keyframes_fused": lg.n_kf})
    return result


def run_timings(s, wall: float, frames_done: int, partial: bool, map_mb: float) -> dict:
    """timings.json: FPS, stage seconds, peak memory and what holds it, per window and per keyframe."""
    lg, mp, local = s.log, s.mapper, s.local
    timings = {
        "frames": int(frames_done), "keyframes": lg.n_kf, "wall_s": round(wall, 3),
        "fps": round(frames_done / wall, 3) if wall > 0 else None, "peak_rss_mb": round(peak_rss_mb(), 1),
        "stages_s": {k: round(v, 3) for k, v in lg.stages.items()},
        "stages_run": [st for st, on in (("preprocess", True), ("optimize", mp is not None),
                                         ("cluster", local is not None), ("fuse", True)) if on],
        "fusion": s.method, "partial": partial, "degraded": lg.degraded,
        **({"viewer_s": round(s.viewer.seconds, 3)} if s.viewer is not None else {}),
    }
    if local is not None and local.windows:
        timings["windows"] = len(local.windows)
        timings["cluster_s_per_window"] = round(float(np.mean([w["cluster_s"] for w in local.windows])), 4)
        timings["local_grid_s_per_window"] = round(float(np.mean([w["local_grid_s"] for w in local.windows])), 4)
        if s.method == "onlinepg":
            timings["fuse_s_per_window"] = round(float(np.mean([w["fuse_s"] for w in local.windows])), 4)
    # what holds the memory (MB of numpy arrays; the rest of peak_rss_mb is Taichi, Python and transients):
    # the map's parts at the end, and the largest window's observations and local grids
    memory = {"global_map": map_mb}
    if mp is not None:
        memory.update(gaussians=array_mb(mp.mapper.store), keyframe_views=array_mb(mp.mapper.keyframes))
    if local is not None and local.windows:
        for k in ("observations", "local_grid"):
            memory[f"window_{k}"] = max(w.get("memory_mb", {}).get(k, 0.0) for w in local.windows)
    timings["memory_mb"] = memory
    if mp is not None:
        m = mp.mapper
        timings["gaussians"] = len(m)
        timings["render_scale"] = m.cfg.render_scale  # mapping.render_scale as it ran (auto resolved)
        timings["rejected_steps"] = m.stats.rejected_steps
        if s.cfg.mapping.insert.every > 0:
            timings["gap_frames"] = m.stats.gap_frames
            timings["gap_inserted"] = m.stats.gap_inserted
        if m.cfg.prune.free_space != "none":
            timings["free_space_pruned"] = m.stats.free_space_pruned
        timings["per_keyframe"] = [k.summary() for k in lg.keyframes]  # records.KeyframeRecord
    return timings


def evaluate_outputs(s, result, evaluate: bool):
    """quality.json (the map at full resolution) and, with a GT and text embeddings, metrics.json."""
    from .quality import map_quality

    cfg, out_dir = s.cfg, s.out_dir
    if s.mapper is not None and cfg.mapping.quality_views:
        tq = time.perf_counter()
        result.quality = map_quality(s.readers.seq, s.mapper.mapper, cfg)
        result.quality["seconds"] = round(time.perf_counter() - tq, 2)
        write_json(out_dir / "quality.json", result.quality)
    if evaluate and s.gt_dir and s.readers.text is not None:
        from ..eval.evaluate import evaluate_run, mean_over_scenes

        name = Path(s.gt_dir).resolve().name
        try:
            m = evaluate_run(out_dir, s.gt_dir, cfg.eval.radius, cfg.eval.exclude_classes)
        except DataError as exc:
            # The map is written and valid; a GT that does not fit the vocabulary is for `eval` to report.
            log.warning("mapping done, evaluation skipped: %s", exc)
            result.warnings.append(f"evaluation skipped: {exc}")
            return result
        result.metrics = {"scenes": {name: m}, "mean": mean_over_scenes({name: m})}
        write_json(out_dir / "metrics.json", result.metrics)
    return result
