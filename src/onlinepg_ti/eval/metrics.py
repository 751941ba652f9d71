"""3D semantic and panoptic metrics on GT points (docs/data.md): mIoU, mAcc, PRQ(T), PRQ(S).

All inputs are per GT point: ``gt_sem`` (label index, -1 ignore), ``gt_inst`` (-1 none), ``pred_sem``
(label index, -1 void) and ``pred_inst`` (-1 none). Ignored GT points are dropped before anything else.
A void prediction counts against its GT class (a false negative of it), as every wrong class does.
"""
from __future__ import annotations

from typing import Dict, Sequence

import numpy as np

PRQ_IOU = 0.25  # Dahnert et al. 2021: a match needs IoU > 0.25


def semantic_scores(gt_sem: np.ndarray, pred_sem: np.ndarray, n_classes: int) -> Dict[int, dict]:
    """Per class present in the GT: IoU = TP / (TP + FP + FN) and Acc = TP / |GT|, over GT points."""
    keep = gt_sem >= 0
    g, p = gt_sem[keep], pred_sem[keep]
    out = {}
    for c in np.unique(g).tolist():
        gt_c = g == c
        pr_c = p == c
        tp = int(np.sum(gt_c & pr_c))
        fp = int(np.sum(~gt_c & pr_c))
        fn = int(np.sum(gt_c & ~pr_c))
        out[c] = dict(iou=tp / max(tp + fp + fn, 1), acc=tp / max(int(gt_c.sum()), 1), points=int(gt_c.sum()))
    return out


def _segments(mask_points: np.ndarray, ids: np.ndarray, with_ids: bool = False):
    """Point index sets of each id (ids >= 0) among ``mask_points``, in id order (and the ids)."""
    idx = np.nonzero(mask_points)[0]
    sub = ids[idx]
    idx, sub = idx[sub >= 0], sub[sub >= 0]
    if not len(idx):
        return ([], []) if with_ids else []
    order = np.argsort(sub, kind="stable")
    idx, sub = idx[order], sub[order]
    cuts = np.nonzero(np.diff(sub))[0] + 1
    segs = np.split(idx, cuts)
    return (segs, [int(sub[0])] + sub[cuts].tolist()) if with_ids else segs


def match_segments(gt_segs: Sequence[np.ndarray], pred_segs: Sequence[np.ndarray], n_points: int,
                   threshold: float = PRQ_IOU):
    """One-to-one matches with IoU > threshold, greedily by descending IoU. Returns [(g, p, iou)]."""
    if not gt_segs or not pred_segs:
        return []
    gid = np.full(n_points, -1, np.int64)
    for k, s in enumerate(gt_segs):
        gid[s] = k
    cands = []
    g_sizes = np.array([len(s) for s in gt_segs])
    for j, s in enumerate(pred_segs):
        hits = gid[s]
        hits = hits[hits >= 0]
        if not len(hits):
            continue
        ks, inter = np.unique(hits, return_counts=True)
        iou = inter / (g_sizes[ks] + len(s) - inter)
        for k, v in zip(ks.tolist(), iou.tolist()):
            if v > threshold:
                cands.append((v, k, j))
    cands.sort(reverse=True)
    used_g, used_p, out = set(), set(), []
    for v, k, j in cands:
        if k in used_g or j in used_p:
            continue
        used_g.add(k)
        used_p.add(j)
        out.append((k, j, v))
    return out


def panoptic_scores(gt_sem: np.ndarray, gt_inst: np.ndarray, pred_sem: np.ndarray, pred_inst: np.ndarray,
                    stuff: Sequence[bool]) -> Dict[int, dict]:
    """Per class present in the GT: PRQ_c = sum(IoU of matches) / (TP + FP/2 + FN/2).

    Thing class c: GT segments are its instances; predicted segments are the points predicted c, grouped by
    predicted instance (points predicted c with no instance form no segment). Stuff class c: one GT segment
    (all its points) and one predicted segment (all points predicted c), so PRQ_c is that IoU if > 0.25.
    ``matches`` lists a thing class's matched (GT instance id, predicted instance id, IoU); the GT points of
    the class without an instance id are one segment of id -1.
    """
    keep = gt_sem >= 0
    gs, gi, ps, pi = gt_sem[keep], gt_inst[keep], pred_sem[keep], pred_inst[keep]
    n = len(gs)
    out = {}
    for c in np.unique(gs).tolist():
        if stuff[c]:
            gt_segs = [np.nonzero(gs == c)[0]]
            p = np.nonzero(ps == c)[0]
            pred_segs = [p] if len(p) else []
        else:
            gt_segs, gt_ids = _segments(gs == c, np.where(gi >= 0, gi, -1), with_ids=True)
            # GT thing points without an instance id still belong to the class: one segment of their own.
            loose = np.nonzero((gs == c) & (gi < 0))[0]
            if len(loose):
                gt_segs.append(loose)
                gt_ids.append(-1)
            pred_segs, pred_ids = _segments(ps == c, pi, with_ids=True)
        matches = match_segments(gt_segs, pred_segs, n)
        tp = len(matches)
        fp = len(pred_segs) - tp
        fn = len(gt_segs) - tp
        iou_sum = sum(m[2] for m in matches)
        denom = tp + 0.5 * fp + 0.5 * fn
        out[c] = dict(prq=iou_sum / denom if denom > 0 else 0.0, tp=tp, fp=fp, fn=fn,
                      sq=iou_sum / tp if tp else 0.0, stuff=bool(stuff[c]))
        if not stuff[c]:
            out[c]["matches"] = [(gt_ids[k], pred_ids[j], v) for k, j, v in matches]
    return out


def summarize(sem: Dict[int, dict], pano: Dict[int, dict], names: Sequence[str],
              exclude: Sequence[str] = ()) -> dict:
    """Means in percent over the classes present in the GT (minus ``exclude``), plus a per-class table."""
    from ..labels import canonical_name

    ex = {canonical_name(e) for e in exclude}
    classes = [c for c in sem if canonical_name(names[c]) not in ex]
    things = [c for c in classes if not pano[c]["stuff"]]
    stuffs = [c for c in classes if pano[c]["stuff"]]

    def mean(vals):
        return round(100.0 * float(np.mean(vals)), 2) if vals else None

    per_class = {names[c]: dict(IoU=round(100 * sem[c]["iou"], 2), Acc=round(100 * sem[c]["acc"], 2),
                                PRQ=round(100 * pano[c]["prq"], 2), TP=pano[c]["tp"], FP=pano[c]["fp"],
                                FN=pano[c]["fn"], stuff=pano[c]["stuff"], points=sem[c]["points"])
                 for c in sem}
    return {
        "mIoU": mean([sem[c]["iou"] for c in classes]),
        "mAcc": mean([sem[c]["acc"] for c in classes]),
        "PRQ_T": mean([pano[c]["prq"] for c in things]),
        "PRQ_S": mean([pano[c]["prq"] for c in stuffs]),
        "per_class": per_class,
    }
