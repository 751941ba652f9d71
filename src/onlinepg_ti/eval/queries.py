"""Open-vocabulary queries scored on the GT: every GT thing class asked by its name, answered as
``onlinepg-ti query RUN "<class>" --top k`` answers it (the highlighted instances), then read on the GT points:

  - precision of a class: the share of the GT points under its highlighted instances that are of that class;
  - recall of a class: the share of its GT objects whose points the highlighted instances hold at least half of;
  - the means over the thing classes present in the GT (and in the run's vocabulary), in percent.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ..query.relevance import highlighted, rank_instances, vocabulary_relevance

QUERY_TOP = 5  # the answers a user reads (`query --top 5`)
OBJECT_SHARE = 0.5  # a GT object is found when the highlighted instances hold this share of its points


def class_query_scores(F: np.ndarray, C: np.ndarray, T: np.ndarray, vocab_names: Sequence[str],
                       vocab_E: np.ndarray, gt, pred_inst: np.ndarray, top: int = QUERY_TOP,
                       tau: float = 0.01) -> dict:
    """Query precision and recall (module docstring) of a run's grid (F, C, T per voxel) against ``gt``;
    ``pred_inst``: the predicted instance of each GT point (the evaluation's projection)."""
    from ..labels import canonical_name

    index = {canonical_name(n): i for i, n in enumerate(vocab_names)}
    thing = (gt.semantic >= 0) & (gt.instance >= 0) & ~gt.stuff[np.maximum(gt.semantic, 0)]
    classes = [int(c) for c in np.unique(gt.semantic[thing]) if canonical_name(gt.names[c]) in index]
    per = {}
    if classes and len(F) and np.any(T >= 0):
        cols = [index[canonical_name(gt.names[c])] for c in classes]
        cos, rel = vocabulary_relevance(F, C, vocab_E, tau)
        for c, col in zip(classes, cols):
            chosen = highlighted(rank_instances(T, cos[:, col], rel[:, col]), top)
            under = np.isin(pred_inst, chosen) & (pred_inst >= 0)
            precision = float(np.mean(gt.semantic[under] == c)) if under.any() else 0.0
            objs = np.unique(gt.instance[thing & (gt.semantic == c)])
            found = [np.mean(under[thing & (gt.instance == g)]) >= OBJECT_SHARE for g in objs]
            per[gt.names[c]] = {"precision": round(100 * precision, 2), "recall": round(100 * float(np.mean(found)), 2),
                                "objects": len(objs), "highlighted": [int(i) for i in chosen]}
    mean = lambda k: round(float(np.mean([v[k] for v in per.values()])), 2) if per else None
    return {"precision": mean("precision"), "recall": mean("recall"), "top": top, "classes": per}
