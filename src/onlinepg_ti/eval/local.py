"""How well a window's local instances match the ground-truth instances, in voxels: purity and coverage.

A GT voxel takes the majority GT instance of the GT points inside it. For a predicted unit (a raw segment,
or a clustered instance = the union of its segments' voxels) *purity* is the share of its GT-labelled voxels
that belong to its majority GT instance; the reported purity is the voxel-weighted mean over units. For a GT
instance with at least ``min_gt_voxels`` voxels inside the window's predicted voxels, *coverage* is the
largest share of those voxels one unit holds; the reported coverage is the mean over such GT instances.
Raw segments are pure but cover little; merging should raise coverage without giving up much purity.
"""
from __future__ import annotations

from typing import Dict, Sequence

import numpy as np

from ..panoptic.voxels import pack_keys, sorted_unique


def gt_voxel_instances(points: np.ndarray, instance: np.ndarray, voxel_size: float):
    """(sorted voxel keys, majority GT instance per voxel) of the labelled GT points (instance >= 0)."""
    ok = instance >= 0
    keys = pack_keys(np.floor(points[ok] / voxel_size).astype(np.int64))
    inst = instance[ok].astype(np.int64)
    pair = np.unique(np.stack([keys, inst], 1), axis=0, return_counts=True)
    (pk, pi), cnt = pair[0].T, pair[1]
    order = np.lexsort((-cnt, pk))
    pk, pi = pk[order], pi[order]
    first = np.concatenate([[True], pk[1:] != pk[:-1]])
    return pk[first], pi[first]


def local_map_scores(units: Sequence[np.ndarray], gt_keys: np.ndarray, gt_inst: np.ndarray,
                     min_gt_voxels: int = 20) -> Dict[str, float]:
    """Purity and coverage of ``units`` (voxel key arrays) against the GT voxels (see module)."""
    keys_l, labels, owner = [], [], []
    for i, u in enumerate(units):
        pos = np.minimum(np.searchsorted(gt_keys, u), max(len(gt_keys) - 1, 0))
        hit = gt_keys[pos] == u if len(gt_keys) else np.zeros(len(u), bool)
        keys_l.append(u[hit])
        labels.append(gt_inst[pos[hit]])
        owner.append(np.full(int(hit.sum()), i, np.int64))
    if not units or not sum(len(l) for l in labels):
        return {"units": len(units), "purity": float("nan"), "coverage": float("nan"), "gt_instances": 0}
    k, lab, own = (np.concatenate(a) for a in (keys_l, labels, owner))
    gids, g = np.unique(lab, return_inverse=True)
    counts = np.zeros((len(units), len(gids)), np.int64)  # labelled voxels of unit i in GT instance g
    np.add.at(counts, (own, g.ravel()), 1)
    w = counts.sum(1)
    purity = float(counts.max(1)[w > 0].sum() / w.sum())
    uk, first = np.unique(k, return_index=True)  # distinct window voxels and their GT instance
    inside = np.bincount(g.ravel()[first], minlength=len(gids))
    big = inside >= min_gt_voxels
    coverage = counts.max(0)[big] / inside[big]
    return {"units": len(units), "purity": purity,
            "coverage": float(coverage.mean()) if big.any() else float("nan"), "gt_instances": int(big.sum())}


def window_scores(inst, gt_keys: np.ndarray, gt_inst: np.ndarray) -> Dict[str, dict]:
    """A window's row of windows.json: ``local_map_scores`` of its raw segments and of its clustered instances
    (``LocalInstances``: each instance the union of its segments' voxels)."""
    units = [sorted_unique(np.concatenate([s.keys for s, l in zip(inst.segments, inst.labels) if l == i]))
             for i in range(inst.n_instances)]
    return {"raw_segments": local_map_scores([s.keys for s in inst.segments], gt_keys, gt_inst),
            "instances_score": local_map_scores(units, gt_keys, gt_inst)}


def global_map_diagnostics(map_keys: np.ndarray, map_T: np.ndarray, gt_keys: np.ndarray,
                           gt_inst: np.ndarray) -> Dict[str, float]:
    """``eval/instances.py``'s totals on the GT thing voxels against the global map's instances T so far
    (``map_keys`` sorted; a GT voxel the map lacks is not *hit*): per window in ``windows.json``."""
    from .instances import instance_diagnostics

    n = len(map_keys)
    pos = np.minimum(np.searchsorted(map_keys, gt_keys), max(n - 1, 0))
    hit = (map_keys[pos] == gt_keys) if n else np.zeros(len(gt_keys), bool)
    pred = np.where(hit, map_T[pos] if n else -1, -1)
    d = instance_diagnostics(gt_inst, pred, hit)
    seen = np.unique(gt_inst[hit & (gt_inst >= 0)])
    t = d["totals"]
    return {"gt_instances_seen": int(len(seen)), "labelled_share": t["labelled_share"], "split": t["split"],
            "merges": t["merges"], "unlabelled": t["unlabelled"], "mean_best_iou": t["mean_best_iou"]}
