"""Evaluate run folders against ground truth: projection to GT points, then the metrics, then tables."""
from __future__ import annotations

import os
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np

from ..errors import DataError
from ..io.groundtruth import GroundTruth, read_ground_truth
from ..io.outputs import read_grid
from ..io.priors import TextEmbeddings, read_text_embeddings
from .metrics import panoptic_scores, semantic_scores, summarize


def label_embeddings(gt: GroundTruth, text: TextEmbeddings, source: str) -> np.ndarray:
    """Rows of the text embeddings for the GT label set, in label order (matched by name)."""
    rows, missing = [], []
    for name in gt.names:
        i = text.index(name)
        (missing if i is None else rows).append(name if i is None else i)
    if missing:
        raise DataError(source, f"no text embedding for GT label(s) {missing}; the vocabulary has {text.names}")
    return text.embeddings[rows]


def project_to_points(centers: np.ndarray, values: List[np.ndarray], points: np.ndarray, radius: float,
                      with_hit: bool = False):
    """Each point takes the values of the nearest voxel centre within ``radius``, else -1 (void); with
    ``with_hit`` also which points have a voxel within the radius."""
    from scipy.spatial import cKDTree

    out = [np.full(len(points), -1, np.int64) for _ in values]
    hit = np.zeros(len(points), bool)
    if len(centers):
        dist, idx = cKDTree(centers).query(points, k=1, distance_upper_bound=radius)
        hit = np.isfinite(dist)
        for o, v in zip(out, values):
            o[hit] = v[idx[hit]]
    return (out, hit) if with_hit else out


def gt_instance_diagnostics(gt: GroundTruth, pred_sem: np.ndarray, pred_inst: np.ndarray, hit: np.ndarray,
                            pano: dict, with_rows: bool = False) -> dict:
    """``eval/instances.py`` on the GT points: every GT thing instance against the predicted instances."""
    from .instances import instance_diagnostics

    thing = (gt.semantic >= 0) & (gt.instance >= 0) & ~gt.stuff[np.maximum(gt.semantic, 0)]
    gi = np.where(thing, gt.instance, -1).astype(np.int64)
    pairs, cnt = np.unique(np.stack([gi[thing], gt.semantic[thing]], 1), axis=0, return_counts=True)
    gt_class = {}
    for (g, c), n in sorted(zip(map(tuple, pairs.tolist()), cnt.tolist()), key=lambda x: x[1]):
        gt_class[g] = c  # the class with most points last
    matched = {g: v for c in pano.values() for g, _, v in c.get("matches", ()) if g >= 0}
    d = instance_diagnostics(gi, pred_inst, hit, gt_class, pred_sem, gt.semantic, matched, gt.names)
    return d if with_rows else {"totals": d["totals"]}


def evaluate_run(run_dir: os.PathLike | str, scene_dir: os.PathLike | str, radius: float = 0.05,
                 exclude: Sequence[str] = (), text_path: Optional[str] = None, instance_rows: bool = False) -> dict:
    """Metrics (percent) of one run against one scene's GT, per docs/data.md, with the per-instance diagnostics'
    totals in ``instances`` (and their rows with ``instance_rows``)."""
    run_dir = Path(run_dir)
    grid = read_grid(run_dir / "grid.npz")
    gt = read_ground_truth(scene_dir)
    tpath = Path(text_path) if text_path else run_dir / "text_embeddings.npz"
    F = grid["F"].astype(np.float32)
    pred_sem_vox = np.full(len(F), -1, np.int64)
    if F.shape[1] and len(F):
        text = read_text_embeddings(tpath)
        E = label_embeddings(gt, text, str(tpath))
        if E.shape[1] != F.shape[1]:
            raise DataError(tpath, f"embedding dimension {E.shape[1]} != grid feature dimension {F.shape[1]}")
        has = (grid["C"] > 0) & (np.abs(F).sum(1) > 0)
        pred_sem_vox[has] = np.argmax(F[has] @ E.T, axis=1)
    centers = (grid["coords"].astype(np.float64) + 0.5) * grid["voxel_size"]
    (pred_sem, pred_inst, point_voxel), hit = project_to_points(
        centers, [pred_sem_vox, grid["T"].astype(np.int64), np.arange(len(F))], gt.points.astype(np.float64),
        radius, with_hit=True)
    sem = semantic_scores(gt.semantic, pred_sem, len(gt.labels))
    pano = panoptic_scores(gt.semantic, gt.instance, pred_sem, pred_inst, gt.stuff)
    res = summarize(sem, pano, gt.names, exclude)
    valid = gt.semantic >= 0
    res["coverage"] = round(100.0 * float(np.mean(pred_sem[valid] >= 0)) if valid.any() else 0.0, 2)
    res["gt_points"] = int(valid.sum())
    res["instances"] = gt_instance_diagnostics(gt, pred_sem, pred_inst, hit, pano, instance_rows)
    if F.shape[1] and len(F):
        from .queries import class_query_scores

        res["queries"] = class_query_scores(F, grid["C"], grid["T"].astype(np.int64), text.names, text.embeddings,
                                            gt, pred_inst, point_voxel=point_voxel)
    return res


def mean_over_scenes(scenes: dict) -> dict:
    keys = ("mIoU", "mAcc", "PRQ_T", "PRQ_S")
    out = {}
    for k in keys:
        vals = [s[k] for s in scenes.values() if s.get(k) is not None]
        out[k] = round(float(np.mean(vals)), 2) if vals else None
    for k in ("precision", "recall"):  # class queries (eval/queries.py), and with the GT as the instances
        for name, get in ((f"query_{k}", lambda q: q.get(k)),
                          (f"query_ceiling_{k}", lambda q: (q.get("ceiling") or {}).get(k))):
            vals = [get(s["queries"]) for s in scenes.values() if get(s.get("queries") or {}) is not None]
            if vals:
                out[name] = round(float(np.mean(vals)), 2)
    return out


def format_table(metrics: dict) -> str:
    """A plain-text table: one row per scene and the mean."""
    keys = ("mIoU", "mAcc", "PRQ_T", "PRQ_S")
    head = f"{'scene':<28}" + "".join(f"{k:>9}" for k in keys)
    lines = [head, "-" * len(head)]

    def fmt(v):
        return f"{v:>9.2f}" if v is not None else f"{'-':>9}"

    for name, m in metrics["scenes"].items():
        lines.append(f"{name[:28]:<28}" + "".join(fmt(m.get(k)) for k in keys))
    if len(metrics["scenes"]) > 1:
        lines.append(f"{'mean':<28}" + "".join(fmt(metrics['mean'].get(k)) for k in keys))
    return "\n".join(lines)


def format_per_class(scene_metrics: dict) -> str:
    rows = [f"{'class':<16}{'IoU':>8}{'Acc':>8}{'PRQ':>8}{'TP':>5}{'FP':>5}{'FN':>5}  kind"]
    for name, c in scene_metrics["per_class"].items():
        rows.append(f"{name[:16]:<16}{c['IoU']:>8.2f}{c['Acc']:>8.2f}{c['PRQ']:>8.2f}{c['TP']:>5}{c['FP']:>5}"
                    f"{c['FN']:>5}  {'stuff' if c['stuff'] else 'thing'}")
    return "\n".join(rows)
