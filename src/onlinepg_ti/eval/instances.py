"""Per-instance diagnostics: how each GT object is covered by the predicted instances, and which predicted
instances span several objects (``onlinepg-ti eval --instances``, ``metrics.json`` ``instances``).

Elements are GT points (the evaluation) or GT voxels (per window, ``windows.json``); each carries a GT
instance and a predicted instance (-1 none). Definitions, for a GT thing instance g with |g| elements:

  - *labelled*: share of g's elements, among those with a predicted voxel within the radius, that carry a
    predicted instance (what the panoptic layer gave an instance at all);
  - *fragments*: the predicted instances holding at least ``FRAGMENT_SHARE`` (10 %) of g; g is *split* when
    it has two or more;
  - *main*: the predicted instance holding most of g;
  - *best IoU*: the largest IoU of g with a predicted segment of g's class (class, instance), as PRQ scores
    them; *matched*: PRQ matched g (IoU > 0.25, one to one);
  - a predicted instance is a *merge* when it holds at least ``FRAGMENT_SHARE`` of two or more GT thing
    instances; those GT instances are *merged*.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence

import numpy as np

FRAGMENT_SHARE = 0.1


def _pair_counts(g: np.ndarray, p: np.ndarray):
    """Distinct (g, p) pairs and their element counts, both ids >= 0."""
    ok = (g >= 0) & (p >= 0)
    if not ok.any():
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    pairs, cnt = np.unique(np.stack([g[ok], p[ok]], 1), axis=0, return_counts=True)
    return pairs[:, 0], pairs[:, 1], cnt


def instance_diagnostics(gt_inst: np.ndarray, pred_inst: np.ndarray, hit: Optional[np.ndarray] = None,
                         gt_class: Optional[Dict[int, int]] = None, pred_sem: Optional[np.ndarray] = None,
                         gt_sem: Optional[np.ndarray] = None, matched: Optional[Dict[int, float]] = None,
                         names: Optional[Sequence[str]] = None) -> dict:
    """Rows per GT instance and totals (see the module). ``gt_inst`` holds the GT *thing* instances only (-1
    elsewhere). ``hit``: elements with a predicted voxel (default all). With ``gt_sem``/``pred_sem`` and
    ``gt_class`` (GT id -> class), best IoU is against segments of g's class and each row names the class of
    its main prediction; without them the IoU is instance against instance. ``matched``: GT id -> IoU of its
    PRQ match."""
    gt_inst = np.asarray(gt_inst, np.int64)
    pred_inst = np.asarray(pred_inst, np.int64)
    hit = np.ones(len(gt_inst), bool) if hit is None else np.asarray(hit, bool)
    ids, sizes = np.unique(gt_inst[gt_inst >= 0], return_counts=True)
    size_of = dict(zip(ids.tolist(), sizes.tolist()))
    gp_g, gp_p, gp_n = _pair_counts(gt_inst, pred_inst)
    # predicted instances and the GT instances they hold a FRAGMENT_SHARE of
    big = gp_n >= FRAGMENT_SHARE * np.array([size_of[int(x)] for x in gp_g], np.float64)
    holds: Dict[int, List[int]] = {}
    for g, p in zip(gp_g[big].tolist(), gp_p[big].tolist()):
        holds.setdefault(p, []).append(g)
    merges = {p: gs for p, gs in holds.items() if len(gs) >= 2}
    merged_gt = {g for gs in merges.values() for g in gs}
    # same-class segments, for best IoU
    seg_size = {}
    if pred_sem is not None:
        ps = np.asarray(pred_sem, np.int64)
        ok = pred_inst >= 0
        u, c = np.unique(np.stack([ps[ok], pred_inst[ok]], 1), axis=0, return_counts=True)
        seg_size = {(int(a), int(b)): int(n) for (a, b), n in zip(u, c)}
    order = np.argsort(gt_inst, kind="stable")
    starts = np.searchsorted(gt_inst[order], ids)
    ends = np.searchsorted(gt_inst[order], ids, side="right")
    rows = []
    for g, a, b in zip(ids.tolist(), starts, ends):
        el = order[a:b]
        sel = gp_g == g
        frag = sorted(zip(gp_n[sel].tolist(), gp_p[sel].tolist()), reverse=True)
        n = size_of[g]
        cls = gt_class.get(g) if gt_class else None
        best = 0.0
        if seg_size and cls is not None:
            e = el[(np.asarray(pred_sem)[el] == cls) & (pred_inst[el] >= 0)]
            if len(e):
                pp, cc = np.unique(pred_inst[e], return_counts=True)
                best = max(ci / (n + seg_size[(cls, int(pi))] - ci) for pi, ci in zip(pp.tolist(), cc.tolist()))
        elif frag:
            p_size = {}
            for ci, pi in frag:
                p_size[pi] = p_size.get(pi) or int(np.sum(pred_inst == pi))
            best = max(ci / (n + p_size[pi] - ci) for ci, pi in frag)
        main = frag[0][1] if frag else -1
        seen = el[hit[el]]
        row = {"id": g, "points": n,
               "labelled": round(float(np.mean(pred_inst[seen] >= 0)) if len(seen) else 0.0, 4),
               "fragments": sum(1 for ci, _ in frag if ci >= FRAGMENT_SHARE * n),
               "covered_by": [[pi, round(ci / n, 4)] for ci, pi in frag[:4]],
               "main": main, "best_iou": round(best, 4), "merged": g in merged_gt}
        if cls is not None and names is not None:
            row["class"] = names[cls]
        if main >= 0 and pred_sem is not None and names is not None:
            ms = np.asarray(pred_sem)[el[pred_inst[el] == main]]
            ms = ms[ms >= 0]
            row["main_class"] = names[int(np.bincount(ms).argmax())] if len(ms) else None
        if matched is not None:
            row["matched"] = g in matched
        rows.append(row)
    thing = (gt_inst >= 0) & hit
    totals = {"gt_instances": len(rows),
              "labelled_share": round(float(np.mean(pred_inst[thing] >= 0)) if thing.any() else 0.0, 4),
              "split": sum(r["fragments"] >= 2 for r in rows),
              "merged": len(merged_gt), "merges": len(merges),
              "unlabelled": sum(r["fragments"] == 0 for r in rows),
              "mean_best_iou": round(float(np.mean([r["best_iou"] for r in rows])) if rows else 0.0, 4)}
    if matched is not None:
        totals["matched"] = sum(r["matched"] for r in rows)
        totals["missed"] = len(rows) - totals["matched"]
    if names is not None and pred_sem is not None and gt_class:
        totals["wrong_class"] = sum(1 for r in rows if r.get("main_class") not in (None, r.get("class")))
    return {"totals": totals, "rows": rows,
            "merges": [{"pred": p, "gt": gs} for p, gs in sorted(merges.items())]}


def format_instances(diag: dict, limit: int = 0) -> str:
    """The per-GT-instance table of ``instance_diagnostics`` (``eval --instances``), worst best-IoU first."""
    rows = sorted(diag["rows"], key=lambda r: (r["best_iou"], r["id"]))
    if limit:
        rows = rows[:limit]
    out = [f"{'gt id':>7} {'class':<15}{'points':>7}{'labelled':>9}{'frags':>6}{'best IoU':>9}{'match':>6}"
           f"  main (class)          covered by (pred id: share)"]
    for r in rows:
        main = f"{r['main']} ({r.get('main_class') or '-'})" if r["main"] >= 0 else "-"
        cov = " ".join(f"{p}:{s:.2f}" for p, s in r["covered_by"])
        out.append(f"{r['id']:>7} {str(r.get('class', '-'))[:14]:<15}{r['points']:>7}{r['labelled']:>9.2f}"
                   f"{r['fragments']:>6}{r['best_iou']:>9.2f}{('yes' if r.get('matched') else 'no'):>6}"
                   f"  {main[:21]:<21} {cov}{'  [merged]' if r['merged'] else ''}")
    t = diag["totals"]
    out.append("totals: " + ", ".join(f"{k} {v}" for k, v in t.items()))
    for m in diag["merges"]:
        out.append(f"merge: predicted instance {m['pred']} holds GT instances {m['gt']}")
    return "\n".join(out)
