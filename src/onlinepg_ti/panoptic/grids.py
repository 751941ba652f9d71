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


_SCRATCH = [np.zeros(0, np.float32)]


def _scratch(n: int) -> np.ndarray:
    """A zeroed float32 buffer of n, reused across windows: a fresh one costs more in page faults (first
    touch of ~300 MB at D = 512) than the kernels spend adding into it."""
    if len(_SCRATCH[0]) < n:
        _SCRATCH[0] = np.zeros(int(n * 1.25), np.float32)
    buf = _SCRATCH[0][:n]
    buf.fill(0.0)
    return buf


def fuse_window_features(obs: Sequence[KeyframeObservation], keys: np.ndarray, new: int = 0):
    """(sum c f, sum c) per grid row over the window's keyframes (eq. 9; ``kernels/grid_fuse.py``).

    Returns F as a flat float32 array of rows x Dp (Dp = D padded to the kernels' block) and C; with ``new``
    > 0 also the normalised float16 means and C of the last ``new`` keyframes alone (else None, None).
    """
    from onlinepg_ti.kernels.grid_fuse import combine_kernel, normalize_kernel

    dims = {o.vox_mean.shape[1] for o in obs if o.vox_mean is not None}
    if len(dims) > 1:
        raise ValueError(f"feature dimensions differ inside the window: {sorted(dims)}")
    Dp = dims.pop() if dims else 0
    F = _scratch(len(keys) * Dp)
    C = np.zeros(len(keys), np.float32)
    new = min(max(int(new), 0), len(obs))
    order = list(obs[len(obs) - new:]) + list(obs[:len(obs) - new])  # the new keyframes first
    Fn_new = C_new = None
    for j, o in enumerate(order):
        if j == new and new:  # the sums so far are the new keyframes': keep their means
            C_new = C.copy()
            Fn_new = np.zeros(len(keys) * Dp, np.float16)
            if Dp:
                normalize_kernel(F, C_new, Dp, Fn_new)
        if o.vox_mean is None or len(o.vox_keys) == 0:
            continue
        rows = np.searchsorted(keys, o.vox_keys).astype(np.int32)
        combine_kernel(rows, o.vox_mean.reshape(-1), o.vox_conf, Dp, F)
        C[rows] += o.vox_conf  # rows are unique within a keyframe
    if new and C_new is None:  # every keyframe is new
        C_new = C.copy()
        Fn_new = np.zeros(len(keys) * Dp, np.float16)
        if Dp:
            normalize_kernel(F, C_new, Dp, Fn_new)
    return F, C, Dp, Fn_new, C_new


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
    from onlinepg_ti.kernels.grid_fuse import normalize_kernel

    F, C, Dp, Fn_new, C_new = fuse_window_features(obs, keys, new)
    Fn = np.zeros(len(keys) * Dp, np.float16)
    if Dp:
        normalize_kernel(F, C, Dp, Fn)
    D = next((o.dim for o in obs if o.dim), Dp)

    def rows(flat):
        out = flat.reshape(len(keys), Dp)
        return np.ascontiguousarray(out[:, :D]) if D != Dp else out

    T, K = label_voxels(keys, inst)
    return LocalGrid(voxel_size, keys, rows(Fn), C, T, K, rows(Fn_new) if Fn_new is not None else None, C_new)
