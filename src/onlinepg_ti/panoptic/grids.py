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
from .segments import KeyframeObservation


@dataclass
class LocalGrid:
    voxel_size: float
    keys: np.ndarray  # int64 (M,) sorted
    F: np.ndarray  # float16 (M, D)
    C: np.ndarray  # float32 (M,)
    T: np.ndarray  # int32 (M,) local instance id, -1 none
    K: np.ndarray  # float32 (M,) N_i of that instance, 0 none
    F_fuse: Optional[np.ndarray] = None  # float16 (M, D): F_l over the keyframes new to this window; None: F
    C_fuse: Optional[np.ndarray] = None  # float32 (M,): their C_l

    def __len__(self) -> int:
        return len(self.keys)


# Window rows summed per block: the float32 sums of a block of rows x D stay small (16 MB at D = 512), where
# one buffer for all the window's rows took 600 MB of a run's peak memory at D = 512.
BLOCK_ROWS = 8192


def fuse_window_features(obs: Sequence[KeyframeObservation], keys: np.ndarray, new: int = 0,
                         block_rows: int = BLOCK_ROWS):
    """F_l, C_l per grid row over the window's keyframes (eq. 9; ``kernels/grid_fuse.py``).

    Returns F_l as a flat float16 array of rows x Dp (Dp = D padded to the kernels' block), C_l and Dp; with
    ``new`` > 0 also the same means and C over the last ``new`` keyframes alone (else None, None). The float32
    sums run over ``block_rows`` rows at a time, each element summed in the same keyframe order whatever the
    block, so the result does not depend on it.
    """
    from onlinepg_ti.kernels.grid_fuse import combine_kernel, normalize_kernel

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
    Fn = np.zeros(M * Dp, np.float16)
    Fn_new = np.zeros(M * Dp, np.float16) if new else None
    if not Dp or not M:
        return Fn, C, Dp, Fn_new, C_new
    step = max(int(block_rows), 1)
    F = np.zeros(min(step, M) * Dp, np.float32)
    for lo in range(0, M, step):
        hi = min(lo + step, M)
        Fb = F[:(hi - lo) * Dp]
        Fb.fill(0.0)
        for j, (o, rows) in enumerate(parts):
            if j == n_new and new:  # the sums so far are the new keyframes': keep their means
                normalize_kernel(Fb, C_new[lo:hi], Dp, Fn_new[lo * Dp:hi * Dp])
            a, b = np.searchsorted(rows, (lo, hi))
            if a < b:
                combine_kernel(rows[a:b] - np.int32(lo), o.vox_mean[a:b].reshape(-1), o.vox_conf[a:b], Dp, Fb)
        if new and n_new == len(parts):  # every keyframe with features is new
            normalize_kernel(Fb, C_new[lo:hi], Dp, Fn_new[lo * Dp:hi * Dp])
        normalize_kernel(Fb, C[lo:hi], Dp, Fn[lo * Dp:hi * Dp])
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
                     new: int = 0) -> LocalGrid:
    """The window's local grids F_l, C_l, T_l, K_l (eq. 8-9); with ``new`` > 0 also F_fuse, C_fuse over the
    last ``new`` keyframes."""
    parts = [o.vox_keys for o in obs] + [s.keys for s in inst.segments]
    keys = np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
    Fn, C, Dp, Fn_new, C_new = fuse_window_features(obs, keys, new)
    D = next((o.dim for o in obs if o.dim), Dp)

    def rows(flat):
        out = flat.reshape(len(keys), Dp)
        return np.ascontiguousarray(out[:, :D]) if D != Dp else out

    T, K = label_voxels(keys, inst)
    return LocalGrid(voxel_size, keys, rows(Fn), C, T, K, rows(Fn_new) if Fn_new is not None else None, C_new)
