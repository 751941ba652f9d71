"""Per-voxel relevance of a text query and the instances ranked by it.

  - cosine: cos(F(v), q) of the voxel's fused language feature with the query embedding;
  - relevance: the softmax of the cosines of q and of every other vocabulary word (the negatives), at
    temperature ``tau`` (CLIP's logit scale 100 = tau 0.01), read at q: "how much more q than anything
    else the map knows a word for". A voxel without a feature has cosine 0 and relevance 0.
  - an instance's score: the mean relevance over its voxels (ties: the mean cosine).
"""
from __future__ import annotations

from typing import List, Optional

import numpy as np

CHUNK = 1 << 16


def _relevance_chunks(F: np.ndarray, C: np.ndarray, E: np.ndarray, tau: float):
    """Per chunk of voxels with a feature: (their rows, cosines (m, V) with the unit rows of ``E``, softmax of
    those cosines at ``tau`` (m, V))."""
    Et = np.asarray(E, np.float32).T
    for a in range(0, len(F), CHUNK):
        f = F[a:a + CHUNK].astype(np.float32)
        n = np.linalg.norm(f, axis=1)
        ok = (n > 0) & (C[a:a + CHUNK] > 0)
        s = (f[ok] @ Et) / n[ok, None]
        p = np.exp((s - s.max(1, keepdims=True)) / tau)
        yield np.nonzero(ok)[0] + a, s, p / p.sum(1, keepdims=True)


def voxel_relevance(F: np.ndarray, C: np.ndarray, q: np.ndarray, negatives: np.ndarray, tau: float = 0.01):
    """(cosine, relevance) per voxel for the unit query ``q`` against ``negatives`` (rows, unit)."""
    cos = np.zeros(len(F), np.float32)
    rel = np.zeros(len(F), np.float32)
    for idx, s, p in _relevance_chunks(F, C, np.vstack([q[None, :], negatives]), tau):
        cos[idx], rel[idx] = s[:, 0], p[:, 0]
    return cos, rel


def vocabulary_relevance(F: np.ndarray, C: np.ndarray, E: np.ndarray, tau: float = 0.01):
    """(cosine, relevance) per voxel and vocabulary word (n, V) at once: column c is ``voxel_relevance`` of
    word c against all the others (one product instead of one per word)."""
    cos = np.zeros((len(F), len(E)), np.float32)
    rel = np.zeros((len(F), len(E)), np.float32)
    for idx, s, p in _relevance_chunks(F, C, E, tau):
        cos[idx], rel[idx] = s, p
    return cos, rel


def highlighted(ranked: List[dict], top: int) -> List[int]:
    """The instances a query highlights: of its ``top`` best, those with mean relevance >= 0.5, at least the
    first."""
    return [r["id"] for k, r in enumerate(ranked[:top]) if k == 0 or r["relevance"] >= 0.5]


def rank_instances(T: np.ndarray, cos: np.ndarray, rel: np.ndarray, table: Optional[List[dict]] = None) -> List[dict]:
    """Instances by mean relevance, best first; ``table`` (instances.json rows) adds class and box."""
    info = {r["id"]: r for r in (table or [])}
    has = T >= 0
    if not has.any():
        return []
    ids, inv = np.unique(T[has], return_inverse=True)
    n = np.bincount(inv)
    mrel = np.bincount(inv, weights=rel[has]) / n
    mcos = np.bincount(inv, weights=cos[has]) / n
    frac = np.bincount(inv, weights=(rel[has] > 0.5).astype(np.float64)) / n
    order = np.lexsort((-mcos, -mrel))
    rows = []
    for k in order:
        t = int(ids[k])
        r = info.get(t, {})
        rows.append({"id": t, "class_name": r.get("class_name"), "relevance": round(float(mrel[k]), 4),
                     "cosine": round(float(mcos[k]), 4), "relevant_fraction": round(float(frac[k]), 4),
                     "voxels": int(n[k]), "box": r.get("box")})
    return rows
