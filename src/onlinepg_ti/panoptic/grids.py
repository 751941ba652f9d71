"""Local spatial attribute grids of a window (paper eq. 8-9), stored as sorted voxel keys + dense rows.

Sorted int64 keys with dense row arrays work on every backend (Taichi's sparse SNodes do not exist on
Vulkan): lookups are ``searchsorted`` on the host, the D-wide sums run in ``kernels/grid_fuse.py``.

  - Voxels: every voxel a window pixel with depth fell in (with a feature), and every voxel of a segment.
  - F_l, C_l (eq. 9): F_l = sum c f / C_l, C_l = sum c over the window's pixels in the voxel, features read
    at their own resolution per pixel (pooled per (voxel, feature cell) first). F_l is stored in float16.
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

    def __len__(self) -> int:
        return len(self.keys)


def fuse_window_features(obs: Sequence[KeyframeObservation], keys: np.ndarray):
    """sum c f and sum c per grid row over the window's pooled pixels (the grid-fusion kernel, eq. 9)."""
    from onlinepg_ti.kernels.grid_fuse import fuse_features_kernel

    dims = {o.table.shape[1] for o in obs if o.table is not None}
    if len(dims) > 1:
        raise ValueError(f"feature dimensions differ inside the window: {sorted(dims)}")
    D = dims.pop() if dims else 0
    F = np.zeros((len(keys), D), np.float32)
    C = np.zeros(len(keys), np.float32)
    for o in obs:
        if o.table is None or len(o.pair_keys) == 0:
            continue
        rows = np.searchsorted(keys, o.pair_keys).astype(np.int32)
        # pairs are sorted by (key, cell): each key's pairs are one run
        starts = np.flatnonzero(np.concatenate([[True], o.pair_keys[1:] != o.pair_keys[:-1]]))
        group_start = np.concatenate([starts, [len(rows)]]).astype(np.int32)
        fuse_features_kernel(rows[starts], group_start, o.pair_cells.astype(np.int32), o.pair_conf,
                             o.table.astype(np.float32), F)
        np.add.at(C, rows, o.pair_conf)
    return F, C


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


def build_local_grid(obs: Sequence[KeyframeObservation], inst: LocalInstances, voxel_size: float) -> LocalGrid:
    """The window's local grids F_l, C_l, T_l, K_l (eq. 8-9)."""
    parts = [o.pair_keys for o in obs] + [s.keys for s in inst.segments]
    keys = np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
    F, C = fuse_window_features(obs, keys)
    Fn = np.zeros(F.shape, np.float16)
    for a in range(0, len(keys), 1 << 15):  # normalise in chunks: no second full-size float32 array
        c = C[a:a + (1 << 15), None]
        Fn[a:a + (1 << 15)] = np.where(c > 0, F[a:a + (1 << 15)] / np.maximum(c, 1e-12), 0.0)
    T, K = label_voxels(keys, inst)
    return LocalGrid(voxel_size, keys, Fn, C, T, K)
