"""Local spatial attribute grids of a window (paper eq. 8-9), stored as sorted voxel keys + dense rows.

Sorted int64 keys with dense row arrays work on every backend (Taichi's sparse SNodes do not exist on
Vulkan): lookups are ``searchsorted`` on the host, the D-wide sums run in ``kernels/grid_fuse.py``: each keyframe's per-voxel share once when it is observed,
then one weighted row add per keyframe and window.

  - Voxels: every voxel a window pixel with depth fell in (with a feature), and every voxel of a segment.
  - F_l, C_l (eq. 9): F_l = sum c f / C_l, C_l = sum c over the window's pixels in the voxel, features read
    at their own resolution per pixel. Summed per keyframe first (C_k, F_k), so F_l = sum C_k F_k / sum C_k;
    the per-keyframe means are kept in float16, F_l is stored in float16.
  - F_fuse, C_fuse (``fusion.feature_keyframes = new``): the same sums over only the window's keyframes that
    no earlier window held, which is what the global map fuses, so each keyframe's features enter it once
    (``window``, eq. 12 as written, fuses F_l and counts the ``size - step`` shared keyframes twice).
  - T_l, K_l (eq. 8): the voxels of instance I_i get T_l = ID_i and K_l = N_i. Where segments of several
    instances share a voxel, the instance whose segments put the most pixels there wins (ties: lower id).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from .clustering import LocalInstances
from .matching import instance_sums, sampled_groups, unit_rows
from .segments import KeyframeObservation
from .voxels import sorted_unique


@dataclass
class LocalGrid:
    voxel_size: float
    keys: np.ndarray  # int64 (M,) sorted
    F: Optional[np.ndarray]  # float16 (M, D); None: only the instances' features Z are kept (build_local_grid)
    C: np.ndarray  # float32 (M,)
    T: np.ndarray  # int32 (M,) local instance id, -1 none
    K: np.ndarray  # float32 (M,) N_i of that instance, 0 none
    F_fuse: Optional[np.ndarray] = None  # float16 (M, D): F_l over the keyframes new to this window; None: F
    C_fuse: Optional[np.ndarray] = None  # float32 (M,): their C_l
    Z: Optional[np.ndarray] = None  # float64 (n, D) unit z of the instances Z_ids (sorted), read from F_l
    Z_ids: Optional[np.ndarray] = None
    dim: Optional[int] = None  # D where F is None

    def __post_init__(self):
        if self.F is not None:
            self.dim = self.F.shape[1] if self.F.ndim == 2 else 0
        elif self.dim is None:
            raise ValueError("LocalGrid without F needs its feature dimension")

    def __len__(self) -> int:
        return len(self.keys)


# Window rows summed per block: the float32 sums of a block of rows x D stay small (16 MB at D = 512), where
# one buffer for all the window's rows took 600 MB of a run's peak memory at D = 512.
BLOCK_ROWS = 8192


def _block_sums(parts, M: int, Dp: int, step: int, C: np.ndarray, out: np.ndarray, snap: int = 0,
                C_snap: Optional[np.ndarray] = None, out_snap: Optional[np.ndarray] = None) -> None:
    """out = sum c * mean / C over ``parts`` per row 0..M, in float32 blocks of ``step`` rows, stored in float16;
    with ``snap`` > 0 also out_snap = the same over the first ``snap`` parts / C_snap.

    A part is (rows, conf, mean, sel): the sorted rows it adds to, and its voxels there (``sel`` indexes them
    when they are a subset of the keyframe's, else None). Each element is summed in part order whatever the
    block, so the result does not depend on ``step``.
    """
    from onlinepg_ti.kernels.grid_fuse import combine_kernel, normalize_kernel

    F = np.zeros(min(step, M) * Dp, np.float32)
    for lo in range(0, M, step):
        hi = min(lo + step, M)
        Fb = F[:(hi - lo) * Dp]
        Fb.fill(0.0)
        for j, (rows, conf, mean, sel) in enumerate(parts):
            if j == snap and snap:
                normalize_kernel(Fb, C_snap[lo:hi], Dp, out_snap[lo * Dp:hi * Dp])
            a, b = np.searchsorted(rows, (lo, hi))
            if a < b:
                m, c = (mean[a:b], conf[a:b]) if sel is None else (mean[sel[a:b]], conf[sel[a:b]])
                combine_kernel(rows[a:b] - np.int32(lo), m.reshape(-1), c, Dp, Fb)
        if snap and snap == len(parts):
            normalize_kernel(Fb, C_snap[lo:hi], Dp, out_snap[lo * Dp:hi * Dp])
        normalize_kernel(Fb, C[lo:hi], Dp, out[lo * Dp:hi * Dp])


def fuse_window_features(obs: Sequence[KeyframeObservation], keys: np.ndarray, new: int = 0,
                         block_rows: int = BLOCK_ROWS, feature_rows: Optional[np.ndarray] = None):
    """F_l, C_l per grid row over the window's keyframes (eq. 9; ``kernels/grid_fuse.py``).

    Returns F_l as a flat float16 array of rows x Dp (Dp = D padded to the kernels' block), C_l and Dp; with
    ``new`` > 0 also the same means and C over the last ``new`` keyframes alone (else None, None). The float32
    sums run over ``block_rows`` rows at a time, each element summed in the same keyframe order whatever the
    block, so the result does not depend on it. ``feature_rows`` (sorted unique rows): F_l only at those rows,
    in their order (the same bits as there in the whole F_l); C_l and the new keyframes' means stay per row.
    """
    dims = {o.vox_mean.shape[1] for o in obs if o.vox_mean is not None}
    if len(dims) > 1:
        raise ValueError(f"feature dimensions differ inside the window: {sorted(dims)}")
    Dp = dims.pop() if dims else 0
    M = len(keys)
    new = min(max(int(new), 0), len(obs))
    order = list(obs[len(obs) - new:]) + list(obs[:len(obs) - new])  # the new keyframes first
    parts = [(o, np.searchsorted(keys, o.vox_keys).astype(np.int32)) for o in order
             if o.vox_mean is not None and len(o.vox_keys)]  # rows ascend: the keys of both are sorted
    n_new = sum(1 for o in order[:new] if o.vox_mean is not None and len(o.vox_keys))
    C = np.zeros(M, np.float32)
    C_new = None
    for j, (o, rows) in enumerate(parts):
        if j == n_new and new:  # the sums so far are the new keyframes'
            C_new = C.copy()
        C[rows] += o.vox_conf  # rows are unique within a keyframe
    if new and C_new is None:  # every keyframe with features is new
        C_new = C.copy()
    R = M if feature_rows is None else len(feature_rows)
    Fn = np.zeros(R * Dp, np.float16)
    Fn_new = np.zeros(M * Dp, np.float16) if new else None
    if not Dp or not M:
        return Fn, C, Dp, Fn_new, C_new
    step = max(int(block_rows), 1)
    whole = [(rows, o.vox_conf, o.vox_mean, None) for o, rows in parts]
    if feature_rows is None:  # one pass: the new keyframes' means on the way to F_l
        _block_sums(whole, M, Dp, step, C, Fn, n_new if new else 0, C_new, Fn_new)
        return Fn, C, Dp, Fn_new, C_new
    if new:
        _block_sums(whole[:n_new], M, Dp, step, C_new, Fn_new)
    if R:
        sub = []
        for rows, conf, mean, _ in whole:  # each keyframe's voxels at the feature rows, as compact rows
            at = np.minimum(np.searchsorted(feature_rows, rows), R - 1)
            hit = np.flatnonzero(feature_rows[at] == rows)
            sub.append((at[hit].astype(np.int32), conf, mean, hit))
        _block_sums(sub, R, Dp, step, np.ascontiguousarray(C[feature_rows]), Fn)
    return Fn, C, Dp, Fn_new, C_new


def label_voxels(keys: np.ndarray, inst: LocalInstances):
    """Eq. 8: T_l and K_l per grid row from the kept segments' voxels (majority of pixels per voxel)."""
    T = np.full(len(keys), -1, np.int32)
    K = np.zeros(len(keys), np.float32)
    parts_rows, parts_lab, parts_cnt = [], [], []
    for s, lab in zip(inst.segments, inst.labels):
        if lab < 0:
            continue
        parts_rows.append(np.searchsorted(keys, s.keys))
        parts_lab.append(np.full(len(s.keys), lab, np.int64))
        parts_cnt.append(s.counts.astype(np.int64))
    if not parts_rows:
        return T, K
    rows, lab, cnt = (np.concatenate(p) for p in (parts_rows, parts_lab, parts_cnt))
    n_inst = inst.n_instances
    pair = rows.astype(np.int64) * n_inst + lab
    uniq, inv = np.unique(pair, return_inverse=True)
    tot = np.bincount(inv.ravel(), weights=cnt)
    r, l = uniq // n_inst, uniq % n_inst
    order = np.lexsort((l, -tot, r))  # per row: most pixels first, then the lower id
    r, l = r[order], l[order]
    first = np.concatenate([[True], r[1:] != r[:-1]])
    T[r[first]] = l[first]
    K[r[first]] = inst.observations[l[first]]
    return T, K


def build_local_grid(obs: Sequence[KeyframeObservation], inst: LocalInstances, voxel_size: float,
                     new: int = 0, feature_samples: Optional[int] = None) -> LocalGrid:
    """The window's local grids F_l, C_l, T_l, K_l (eq. 8-9); with ``new`` > 0 also F_fuse, C_fuse over the
    last ``new`` keyframes.

    ``feature_samples`` (with ``new`` > 0, where F_l enters the global map only through the instances'
    features z): F_l is read at the voxels z samples (``matching.sampled_groups``, at most that many per
    instance; 0 = all of them) and the grid keeps z (``Z``, ``Z_ids``) instead of F_l, the same bits as z
    read from the whole F_l.
    """
    parts = [o.vox_keys for o in obs] + [s.keys for s in inst.segments]
    keys = sorted_unique(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
    T, K = label_voxels(keys, inst)
    z_only = feature_samples is not None and new > 0
    ids = np.unique(T[T >= 0])
    sample = None
    if z_only and len(ids):
        _, grouped = sampled_groups(np.arange(len(keys)), T, ids, int(feature_samples))
        sample = np.sort(grouped)
    Fn, C, Dp, Fn_new, C_new = fuse_window_features(obs, keys, new, feature_rows=sample if z_only else None)
    D = next((o.dim for o in obs if o.dim), Dp)

    def rows(flat, n=len(keys)):
        out = flat.reshape(n, Dp)
        return np.ascontiguousarray(out[:, :D]) if D != Dp else out

    F_new = rows(Fn_new) if Fn_new is not None else None
    if not z_only or not D:
        return LocalGrid(voxel_size, keys, rows(Fn), C, T, K, F_new, C_new)
    Z = np.zeros((len(ids), D), np.float64)
    if sample is not None and Dp:  # the samples in compact rows, z summed in the same order as over F_l
        Z = unit_rows(instance_sums(Fn, Dp, C[sample], np.arange(len(sample)), T[sample], ids)[:, :D])
    return LocalGrid(voxel_size, keys, None, C, T, K, F_new, C_new, Z=Z, Z_ids=ids, dim=D)
