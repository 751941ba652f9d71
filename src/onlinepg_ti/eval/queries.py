"""Open-vocabulary queries scored on the GT: every GT thing class asked by its name, answered as
``onlinepg-ti query RUN "<class>" --top k`` answers it (the highlighted instances), then read on the GT points:

  - precision of a class: the share of the GT points under its highlighted instances that are of that class;
  - recall of a class: the share of its GT objects whose points the highlighted instances hold at least half of;
  - the means over the thing classes present in the GT (and in the run's vocabulary), in percent;
  - ``ceiling``: the same scores with the GT as the instance layer (``gt_regions``): what a perfect instance
    layer would reach with the run's fused features, so the rest of the gap is the features'.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from ..query.relevance import (feature_relevance, highlighted, instance_relevance, rank_instances,
                               weighted_row_sums)

QUERY_TOP = 5  # the answers a user reads (`query --top 5`)
OBJECT_SHARE = 0.5  # a GT object is found when the highlighted instances hold this share of its points


def _thing_points(gt) -> np.ndarray:
    return (gt.semantic >= 0) & (gt.instance >= 0) & ~gt.stuff[np.maximum(gt.semantic, 0)]


def score_ranking(gt, classes, cols, rank, region: np.ndarray, top: int) -> dict:
    """Per class: highlight ``rank(col)``'s answers, read them on the GT points through ``region`` (the
    instance each point carries, -1 none)."""
    thing = _thing_points(gt)
    per = {}
    for c, col in zip(classes, cols):
        chosen = highlighted(rank(col), top)
        under = np.isin(region, chosen) & (region >= 0)
        precision = float(np.mean(gt.semantic[under] == c)) if under.any() else 0.0
        objs = np.unique(gt.instance[thing & (gt.semantic == c)])
        found = [np.mean(under[thing & (gt.instance == g)]) >= OBJECT_SHARE for g in objs]
        per[gt.names[c]] = {"precision": round(100 * precision, 2), "recall": round(100 * float(np.mean(found)), 2),
                            "objects": len(objs), "highlighted": [int(i) for i in chosen]}
    return per


def _means(per: dict) -> dict:
    mean = lambda k: round(float(np.mean([v[k] for v in per.values()])), 2) if per else None
    return {"precision": mean("precision"), "recall": mean("recall")}


def gt_regions(gt, point_voxel: np.ndarray):
    """The GT as an instance layer: per GT point its region, each thing object one and each stuff class one;
    -1 for void and for the points without a voxel (``point_voxel`` -1)."""
    thing = _thing_points(gt)
    stuff = (gt.semantic >= 0) & ~thing & gt.stuff[np.maximum(gt.semantic, 0)]
    base = int(gt.instance.max()) + 1 if len(gt.instance) else 0
    region = np.where(thing, gt.instance, np.where(stuff, base + gt.semantic, -1)).astype(np.int64)
    region[point_voxel < 0] = -1
    return region


def _region_relevance(F: np.ndarray, C: np.ndarray, region: np.ndarray, point_voxel: np.ndarray,
                      E: np.ndarray, tau: float):
    """``instance_relevance`` of the GT regions: (ids, cosine (k, V), relevance (k, V)), a region's feature the
    confidence-weighted mean of the features of the voxels its points fall in, one term per point."""
    ok = region >= 0
    ids, inv = np.unique(region[ok], return_inverse=True)
    z = weighted_row_sums(F, C, point_voxel[ok], inv.ravel(), len(ids))  # one term per point
    return (ids, *feature_relevance(z, E, tau))


def class_query_scores(F: np.ndarray, C: np.ndarray, T: np.ndarray, vocab_names: Sequence[str],
                       vocab_E: np.ndarray, gt, pred_inst: np.ndarray, top: int = QUERY_TOP,
                       tau: float = 0.01, point_voxel: Optional[np.ndarray] = None) -> dict:
    """Query precision and recall (module docstring) of a run's grid (F, C, T per voxel) against ``gt``;
    ``pred_inst``: the predicted instance of each GT point (the evaluation's projection); with
    ``point_voxel`` (the voxel of each GT point, -1 none) also the ``ceiling``."""
    from ..labels import canonical_name

    index = {canonical_name(n): i for i, n in enumerate(vocab_names)}
    thing = _thing_points(gt)
    classes = [int(c) for c in np.unique(gt.semantic[thing]) if canonical_name(gt.names[c]) in index]
    cols = [index[canonical_name(gt.names[c])] for c in classes]
    per, out = {}, {}
    if classes and len(F) and np.any(T >= 0):
        ids, cos, rel = instance_relevance(F, C, T, vocab_E, tau)
        per = score_ranking(gt, classes, cols, lambda col: rank_instances(T, ids, cos[:, col], rel[:, col]),
                            pred_inst, top)
    if point_voxel is not None and classes and len(F):
        region = gt_regions(gt, point_voxel)
        if np.any(region >= 0):
            ids_g, cos_g, rel_g = _region_relevance(F, C, region, point_voxel, vocab_E, tau)
            rank = lambda col: [{"id": int(ids_g[k]), "relevance": float(rel_g[k, col])}
                                for k in np.lexsort((-cos_g[:, col], -rel_g[:, col]))]
            out["ceiling"] = _means(score_ranking(gt, classes, cols, rank, region, top))
    return {**_means(per), "top": top, "classes": per, **out}
