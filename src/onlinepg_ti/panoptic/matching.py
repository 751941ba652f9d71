"""Bidirectional bipartite matching of local to global instances (paper eq. 10-11, supplement).

Groundwork for the local-to-global fusion: the scores and the matching, on grids given as sorted voxel keys
with instance labels ``T`` and features ``F`` (``grids.LocalGrid`` for both maps).

    M_l->g[a, b] = cos(z_a, z_b) + |I_a n I_b| / Cont.(I_a, I_b)          (eq. 10)
    M_g->l[b, a] = cos(z_b, z_a) + |I_b n I_a| / Cont.(I_b, I_a)
    A = Hung.(M_l->g) n Hung.(M_g->l)^T                                   (eq. 11)

Readings (where the paper is terse):
  - z of an instance = the confidence-weighted mean of F over its voxels ("queried from the feature grid").
  - Cont.(I_l, I_g) = the voxels of I_g inside the local map's region (the voxels the window observed): the
    forward term is the share of the global instance's *observed* part that I_l covers, so historical parts
    outside the window do not count against a match. Cont.(I_g, I_l) = the voxels of I_l already in the
    global map: new regions the window explored do not count against the backward term. A term with
    Cont. = 0 counts 0.
  - Only global instances with at least one voxel in the local region are candidates.
  - Matches scoring below 1 / N_ins are dropped (supplement), with N_ins the number of candidate pairs'
    larger side, max(n_l, n_g): our reading of "the number of candidate matches".
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Tuple

import numpy as np


@dataclass
class MatchResult:
    local_ids: np.ndarray  # local instance ids that take part
    global_ids: np.ndarray  # candidate global instance ids
    forward: np.ndarray  # (n_l, n_g) M_l->g
    backward: np.ndarray  # (n_g, n_l) M_g->l
    pairs: List[Tuple[int, int]]  # (local id, global id) accepted


def instance_features(F: np.ndarray, C: np.ndarray, T: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Confidence-weighted mean feature of each instance id over its voxels, L2-normalised (rows of 0 if none)."""
    pos = np.searchsorted(ids, T)
    ok = (T >= 0) & (pos < len(ids))
    ok[ok] &= ids[pos[ok]] == T[ok]
    Z = np.zeros((len(ids), F.shape[1] if F.ndim == 2 else 0), np.float64)
    if Z.shape[1]:
        np.add.at(Z, pos[ok], F[ok].astype(np.float64) * C[ok, None])
        n = np.linalg.norm(Z, axis=1, keepdims=True)
        Z = np.where(n > 0, Z / np.maximum(n, 1e-30), 0.0)
    return Z


def _counts(rows_a: np.ndarray, rows_b: np.ndarray, na: int, nb: int) -> np.ndarray:
    out = np.zeros((na, nb), np.float64)
    np.add.at(out, (rows_a, rows_b), 1.0)
    return out


def match_instances(local, glob) -> MatchResult:
    """Eq. 10-11 between a local grid and the global grid (both with sorted ``keys``, ``T``, ``F``, ``C``)."""
    from scipy.optimize import linear_sum_assignment

    l_ids = np.unique(local.T[local.T >= 0])
    # global voxels inside the local region, and local voxels already in the global map
    pos = np.minimum(np.searchsorted(glob.keys, local.keys), max(len(glob.keys) - 1, 0))
    in_glob = (glob.keys[pos] == local.keys) if len(glob.keys) else np.zeros(len(local.keys), bool)
    g_rows = pos[in_glob]  # global rows seen by the window
    g_T_seen = glob.T[g_rows]
    g_ids = np.unique(g_T_seen[g_T_seen >= 0])
    n_l, n_g = len(l_ids), len(g_ids)
    if n_l == 0 or n_g == 0:
        return MatchResult(l_ids, g_ids, np.zeros((n_l, n_g)), np.zeros((n_g, n_l)), [])
    li = np.searchsorted(l_ids, local.T)  # local id row per local voxel
    l_ok = local.T >= 0
    # intersections: local voxels that are also global, both labelled
    both = in_glob & l_ok
    gT = np.full(len(local.keys), -1, np.int64)
    gT[in_glob] = glob.T[g_rows]
    both &= gT >= 0
    gi = np.searchsorted(g_ids, gT)
    inter = _counts(li[both], gi[both], n_l, n_g)
    g_seen = np.bincount(np.searchsorted(g_ids, g_T_seen[g_T_seen >= 0]), minlength=n_g).astype(np.float64)
    l_in_glob = np.bincount(li[l_ok & in_glob], minlength=n_l).astype(np.float64)
    zl = instance_features(local.F, local.C, local.T, l_ids)
    zg = instance_features(glob.F, glob.C, glob.T, g_ids)
    cos = zl @ zg.T
    with np.errstate(divide="ignore", invalid="ignore"):
        fwd_geo = np.where(g_seen[None, :] > 0, inter / g_seen[None, :], 0.0)
        bwd_geo = np.where(l_in_glob[:, None] > 0, inter / l_in_glob[:, None], 0.0)
    forward = cos + fwd_geo
    backward = (cos + bwd_geo).T
    fr, fc = linear_sum_assignment(forward, maximize=True)
    br, bc = linear_sum_assignment(backward, maximize=True)
    fwd_pairs = set(zip(fr.tolist(), fc.tolist()))
    bwd_pairs = {(a, b) for b, a in zip(br.tolist(), bc.tolist())}
    thr = 1.0 / max(n_l, n_g)
    pairs = sorted((int(l_ids[a]), int(g_ids[b])) for a, b in fwd_pairs & bwd_pairs
                   if forward[a, b] >= thr and backward[b, a] >= thr)
    return MatchResult(l_ids, g_ids, forward, backward, pairs)
