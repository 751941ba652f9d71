"""Per-voxel relevance of a text query and the instances ranked by it.

  - cosine: cos(F(v), q) of the voxel's fused language feature with the query embedding;
  - relevance: the softmax of the cosines of q and of every other vocabulary word (the negatives), at
    temperature ``tau`` (CLIP's logit scale 100 = tau 0.01), read at q: "how much more q than anything
    else the map knows a word for". A voxel without a feature has cosine 0 and relevance 0.
  - an instance's score: the relevance of its fused feature (the confidence-weighted mean of its voxels'
    features, unit; ties: its cosine), so the instance is scored on everything its voxels saw, as its class
    (argmax of the same feature) is; ``relevant_fraction`` says which share of its voxels are relevant alone.
"""
from __future__ import annotations

from typing import List, Optional

import numpy as np

CHUNK = 1 << 16


def _softmax(s: np.ndarray, tau: float) -> np.ndarray:
    p = np.exp((s - s.max(1, keepdims=True)) / tau)
    return p / p.sum(1, keepdims=True)


def _relevance_chunks(F: np.ndarray, C: np.ndarray, E: np.ndarray, tau: float):
    """Per chunk of voxels with a feature: (their rows, cosines (m, V) with the unit rows of ``E``, softmax of
    those cosines at ``tau`` (m, V))."""
    Et = np.asarray(E, np.float32).T
    for a in range(0, len(F), CHUNK):
        f = F[a:a + CHUNK].astype(np.float32)
        n = np.linalg.norm(f, axis=1)
        ok = (n > 0) & (C[a:a + CHUNK] > 0)
        s = (f[ok] @ Et) / n[ok, None]
        yield np.nonzero(ok)[0] + a, s, _softmax(s, tau)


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


def feature_relevance(Z: np.ndarray, E: np.ndarray, tau: float = 0.01):
    """(cosine (k, V), relevance (k, V)) of the rows of ``Z`` (feature sums or means, made unit) against the
    rows of ``E`` (made unit): the relevance a softmax over those rows at ``tau`` (column c: word c against all
    the others); a zero row has cosine 0 and relevance 0."""
    from ..panoptic.matching import unit_rows

    z = unit_rows(np.asarray(Z, np.float64))
    s = z @ unit_rows(np.asarray(E, np.float64)).T
    rel = np.zeros_like(s)
    ok = np.linalg.norm(z, axis=1) > 0
    if ok.any():
        rel[ok] = _softmax(s[ok], tau)
    return s, rel


def instance_relevance(F: np.ndarray, C: np.ndarray, T: np.ndarray, E: np.ndarray, tau: float = 0.01):
    """(ids, cosine (k, V), relevance (k, V)) of the instances of ``T``: ``feature_relevance`` of each one's
    fused feature, the confidence-weighted mean of its voxels' features."""
    rows = np.nonzero(T >= 0)[0]
    ids, inv = np.unique(T[rows], return_inverse=True)
    return (ids, *feature_relevance(weighted_row_sums(F, C, rows, inv.ravel(), len(ids)), E, tau))


def weighted_row_sums(F: np.ndarray, w: np.ndarray, rows: np.ndarray, group: np.ndarray, k: int) -> np.ndarray:
    """(k, D) float64: sum of w[r] * F[r] over the entries r of ``rows`` (repeats count again) in each group
    0..k-1 (``group``, one per entry), a chunk at a time as one sparse product (numpy and scipy only, so a
    saved run is queried and scored without a Taichi arch)."""
    from scipy.sparse import csr_matrix

    out = np.zeros((k, F.shape[1]))
    for a in range(0, len(rows), CHUNK):
        r, g = rows[a:a + CHUNK], group[a:a + CHUNK]
        m = csr_matrix((np.asarray(w[r], np.float64), (g, np.arange(len(g)))), shape=(k, len(g)))
        out += m @ F[r].astype(np.float64)
    return out


def highlighted(ranked: List[dict], top: int) -> List[int]:
    """The instances a query highlights: of its ``top`` best, those with relevance >= 0.5, at least the first."""
    return [r["id"] for k, r in enumerate(ranked[:top]) if k == 0 or r["relevance"] >= 0.5]


def rank_instances(T: np.ndarray, ids: np.ndarray, cos: np.ndarray, rel: np.ndarray,
                   voxel_rel: Optional[np.ndarray] = None, table: Optional[List[dict]] = None) -> List[dict]:
    """The instances ``ids`` (sorted, as ``instance_relevance`` gives them) with their ``cos`` and ``rel``
    for one query, best first (relevance, then cosine); ``voxel_rel`` (per voxel of ``T``) adds the share of
    each instance's voxels that are relevant alone, ``table`` (instances.json rows) the class and box."""
    info = {r["id"]: r for r in (table or [])}
    has = T >= 0
    if not len(ids):
        return []
    inv = np.searchsorted(ids, T[has])
    n = np.bincount(inv, minlength=len(ids))
    frac = None
    if voxel_rel is not None:
        frac = np.bincount(inv, weights=(voxel_rel[has] > 0.5).astype(np.float64), minlength=len(ids)) / n
    rows = []
    for k in np.lexsort((-cos, -rel)):
        t = int(ids[k])
        r = info.get(t, {})
        rows.append({"id": t, "class_name": r.get("class_name"), "relevance": round(float(rel[k]), 4),
                     "cosine": round(float(cos[k]), 4),
                     "relevant_fraction": None if frac is None else round(float(frac[k]), 4),
                     "voxels": int(n[k]), "box": r.get("box")})
    return rows
