"""Numpy references for the window kernels: pairwise segment overlap and voxel visibility, written plainly.

``overlap_reference`` intersects every pair of voxel sets (O(S^2) intersections): obviously right, slow.
``overlap_sparse`` is the fast way numpy/scipy can do the same work (incidence matrix times its transpose),
the baseline of ``onlinepg-ti bench cluster``. ``visibility_reference`` loops over keyframes.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np


def overlap_reference(key_sets: Sequence[np.ndarray]) -> np.ndarray:
    S = len(key_sets)
    out = np.zeros((S, S), np.int32)
    for i in range(S):
        for j in range(i + 1, S):
            out[i, j] = out[j, i] = len(np.intersect1d(key_sets[i], key_sets[j], assume_unique=True))
    return out


def overlap_sparse(key_sets: Sequence[np.ndarray]) -> np.ndarray:
    from scipy.sparse import csr_matrix

    S = len(key_sets)
    keys = np.concatenate(key_sets)
    seg = np.repeat(np.arange(S), [len(k) for k in key_sets])
    _, col = np.unique(keys, return_inverse=True)
    A = csr_matrix((np.ones(len(keys), np.int32), (seg, col.ravel())), shape=(S, col.max() + 1 if len(col) else 0))
    out = (A @ A.T).toarray().astype(np.int32)
    np.fill_diagonal(out, 0)
    return out


def visibility_reference(centers: np.ndarray, entry_seg: np.ndarray, n_seg: int, w2c: np.ndarray, intr: np.ndarray,
                         depth: np.ndarray, masks: np.ndarray, tol_abs: float, tol_rel: float, n_mask: int):
    """(vis (S, K), hist (S, K, n_mask)) with the kernel's rule, in float32 like the kernel."""
    K = len(w2c)
    h, w = depth.shape[1:]
    vis = np.zeros((n_seg, K), np.int64)
    hist = np.zeros((n_seg, K, n_mask), np.int64)
    c = centers.astype(np.float32)
    for k in range(K):
        R, t = w2c[k, :, :3].astype(np.float32), w2c[k, :, 3].astype(np.float32)
        p = c @ R.T + t
        ok = p[:, 2] > np.float32(0.05)
        z = np.where(ok, p[:, 2], np.float32(1))
        fu = intr[k, 0] * p[:, 0] / z + intr[k, 2] + np.float32(0.5)
        fv = intr[k, 1] * p[:, 1] / z + intr[k, 3] + np.float32(0.5)
        ok &= (fu >= 0) & (fv >= 0) & (fu < w) & (fv < h)
        u = np.where(ok, fu, 0).astype(np.int64)
        v = np.where(ok, fv, 0).astype(np.int64)
        d = depth[k, v, u]
        ok &= (d > 0) & (p[:, 2] <= d + np.float32(tol_abs) + np.float32(tol_rel) * p[:, 2])
        np.add.at(vis[:, k], entry_seg[ok], 1)
        m = np.minimum(masks[k, v[ok], u[ok]], n_mask - 1)
        np.add.at(hist[:, k, :], (entry_seg[ok], m), 1)
    return vis, hist
