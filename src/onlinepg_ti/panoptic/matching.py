"""Bidirectional bipartite matching of local to global instances (paper eq. 10-11, supplement).

The first half of the local-to-global fusion (``global_map.py`` applies the result): the scores and the
matching, on grids given as sorted voxel keys with instance labels ``T`` and features ``F``.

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
  - ``mode`` (paper Table 2): ``bidirectional`` (eq. 11), ``forward`` (Hungarian on M_l->g alone),
    ``backward`` (on M_g->l alone), ``nn`` (each local instance takes its best global instance by M_l->g,
    several may take the same one: the nearest-neighbour baseline). The 1 / N_ins cut applies to the
    scores the mode uses.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, List, Optional, Tuple

import numpy as np


@dataclass
class MatchResult:
    local_ids: np.ndarray  # local instance ids that take part
    global_ids: np.ndarray  # candidate global instance ids
    forward: np.ndarray  # (n_l, n_g) M_l->g
    backward: np.ndarray  # (n_g, n_l) M_g->l
    pairs: List[Tuple[int, int]]  # (local id, global id) accepted


MODES = ("nn", "forward", "backward", "bidirectional")
BLOCK = 16  # kernels/grid_fuse.py BLOCK (kernel modules load only after the backend): rows are padded to it


def padded_dim(D: int) -> int:
    return -(-D // BLOCK) * BLOCK


def padded_rows(F: np.ndarray) -> np.ndarray:
    """(N, D) features -> flat float16 rows padded to ``padded_dim(D)`` channels, as the kernels read them."""
    D = F.shape[1]
    Fp = F if padded_dim(D) == D else np.pad(F, ((0, 0), (0, padded_dim(D) - D)))
    return np.ascontiguousarray(Fp, np.float16).reshape(-1)


def block_rows(F_flat: np.ndarray, D: int) -> np.ndarray:
    """A flat float16 grid of rows of ``D`` channels (a multiple of ``BLOCK``) as the kernels' (rows, D / BLOCK,
    BLOCK) view of vector elements (no copy)."""
    return F_flat.reshape(-1, D // BLOCK, BLOCK)


def sampled_groups(rows: np.ndarray, labels: np.ndarray, ids: np.ndarray, max_voxels: int = 0):
    """The ``rows`` whose ``labels`` is each of the sorted ``ids``, grouped by id in row order: (starts
    (n_ids + 1,), grouped rows int32); ``max_voxels > 0`` keeps at most that many evenly spaced rows per id."""
    # labels are small instance ids: a lookup table replaces a binary search per voxel
    lut = np.full(max(int(ids[-1]), int(labels.max(initial=-1))) + 2, -1, np.int64)
    lut[ids] = np.arange(len(ids))
    pos = lut[np.where(labels >= 0, labels, -1)]  # -1 -> the table's last slot, which holds -1
    ok = pos >= 0
    slot = pos[ok]
    # a stable sort of small integers: numpy radix-sorts 16-bit keys (several times faster than int64)
    order = np.argsort(slot.astype(np.int16) if len(ids) < 2 ** 15 else slot, kind="stable")
    grouped = rows[ok][order].astype(np.int32)
    starts = np.concatenate([[0], np.cumsum(np.bincount(slot, minlength=len(ids)))])
    if max_voxels > 0:
        size = np.diff(starts)
        take = np.minimum(size, max_voxels)
        group = np.repeat(np.arange(len(ids)), take)
        j = np.arange(take.sum()) - np.repeat(np.cumsum(take) - take, take)  # 0.. take-1 within each group
        grouped = grouped[starts[group] + (j * size[group]) // np.maximum(take[group], 1)]
        starts = np.concatenate([[0], np.cumsum(take)])
    return starts.astype(np.int32), grouped


def instance_sums(F_flat: np.ndarray, D: int, C: np.ndarray, rows: np.ndarray, labels: np.ndarray,
                  ids: np.ndarray, max_voxels: int = 0) -> np.ndarray:
    """sum of C[r] * F[r] over the ``rows`` whose ``labels`` is each of the sorted ``ids``: (n_ids, D) float64.

    ``F_flat`` is a float16 grid of rows of ``D`` channels (D a multiple of 16), read in place by
    ``kernels/instance_features.py``; ``rows`` index it and ``C``. ``max_voxels > 0`` sums at most that many
    evenly spaced voxels of each instance (in row order, ``sampled_groups``): z only enters a cosine against
    other instances' means, and on the benchmark 512 of them and all of them give the same metrics
    (docs/RESULTS.md, the ``z_all_voxels`` row), at a fraction of the cost.
    """
    from onlinepg_ti.kernels.instance_features import instance_sums_kernel

    if not D or not len(ids):
        return np.zeros((len(ids), D), np.float64)
    starts, grouped = sampled_groups(rows, labels, ids, max_voxels)
    out = np.zeros((len(ids), D // BLOCK, BLOCK), np.float32)
    instance_sums_kernel(starts, grouped, block_rows(F_flat, D), np.ascontiguousarray(C, np.float32), out)
    return out.reshape(len(ids), D).astype(np.float64)


def instance_feature_sums(F: np.ndarray, C: np.ndarray, T: np.ndarray, ids: np.ndarray,
                          max_voxels: int = 0) -> np.ndarray:
    """sum of C * F over the voxels of each instance id in sorted ``ids`` (float64, rows of 0 if none)."""
    D = F.shape[1] if F.ndim == 2 else 0
    if not D:
        return np.zeros((len(ids), 0), np.float64)
    return instance_sums(padded_rows(F), padded_dim(D), C, np.arange(len(T)), T, ids, max_voxels)[:, :D]


def unit_rows(Z: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length (rows of 0 stay 0)."""
    n = np.linalg.norm(Z, axis=1, keepdims=True)
    return np.where(n > 0, Z / np.maximum(n, 1e-30), 0.0)


def instance_features(F: np.ndarray, C: np.ndarray, T: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Confidence-weighted mean feature of each instance id over its voxels, L2-normalised (rows of 0 if none)."""
    return unit_rows(instance_feature_sums(F, C, T, ids))


def _counts(rows_a: np.ndarray, rows_b: np.ndarray, na: int, nb: int) -> np.ndarray:
    flat = np.bincount(rows_a.astype(np.int64) * nb + rows_b, minlength=na * nb)
    return flat.reshape(na, nb).astype(np.float64)


def _hungarian(score: np.ndarray) -> set:
    from scipy.optimize import linear_sum_assignment

    r, c = linear_sum_assignment(score, maximize=True)
    return set(zip(r.tolist(), c.tolist()))


def match_instances(local, glob, mode: str = "bidirectional",
                    zl: Optional[Callable[[np.ndarray], np.ndarray]] = None,
                    zg: Optional[Callable[[np.ndarray], np.ndarray]] = None,
                    in_glob: Optional[np.ndarray] = None) -> MatchResult:
    """Eq. 10-11 between a local grid and the global grid (both with sorted ``keys``, ``T``, ``F``, ``C``).

    ``glob`` may be the global map's part inside the window's region (``GlobalMap.region``): only global
    voxels the window also holds enter the geometric terms. ``zl``/``zg`` (rows for the sorted local ids /
    candidate global ids) are callables ids -> normalised features that replace reading them from the grids.
    ``in_glob`` (which local voxels ``glob`` holds) may be given when ``glob.keys == local.keys[in_glob]``,
    as for a region: it saves a second search of the keys.
    """
    if mode not in MODES:
        raise ValueError(f"matching mode {mode!r}: choose one of {MODES}")

    l_ids = np.unique(local.T[local.T >= 0])
    # global voxels inside the local region, and local voxels already in the global map
    if in_glob is None:
        pos = np.minimum(np.searchsorted(glob.keys, local.keys), max(len(glob.keys) - 1, 0))
        in_glob = (glob.keys[pos] == local.keys) if len(glob.keys) else np.zeros(len(local.keys), bool)
        g_rows = pos[in_glob]  # global rows seen by the window
    else:
        if int(np.count_nonzero(in_glob)) != len(glob.keys):
            raise ValueError("in_glob must mark exactly the local voxels glob holds")
        g_rows = np.arange(len(glob.keys))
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
    zl = instance_features(local.F, local.C, local.T, l_ids) if zl is None else zl(l_ids)
    zg = instance_features(glob.F, glob.C, glob.T, g_ids) if zg is None else zg(g_ids)
    cos = zl @ zg.T
    with np.errstate(divide="ignore", invalid="ignore"):
        fwd_geo = np.where(g_seen[None, :] > 0, inter / g_seen[None, :], 0.0)
        bwd_geo = np.where(l_in_glob[:, None] > 0, inter / l_in_glob[:, None], 0.0)
    forward = cos + fwd_geo
    backward = (cos + bwd_geo).T
    thr = 1.0 / max(n_l, n_g)
    if mode == "nn":
        best = np.argmax(forward, axis=1)
        cand = {(a, int(best[a])) for a in range(n_l)}
    elif mode == "forward":
        cand = _hungarian(forward)
    elif mode == "backward":
        cand = {(a, b) for b, a in _hungarian(backward)}
    else:
        cand = _hungarian(forward) & {(a, b) for b, a in _hungarian(backward)}
    use_f = mode != "backward"
    use_b = mode in ("backward", "bidirectional")
    pairs = sorted((int(l_ids[a]), int(g_ids[b])) for a, b in cand
                   if (not use_f or forward[a, b] >= thr) and (not use_b or backward[b, a] >= thr))
    return MatchResult(l_ids, g_ids, forward, backward, pairs)
