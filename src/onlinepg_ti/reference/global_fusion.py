"""Numpy oracles for ``kernels/global_fuse.py``: the global grid update of paper eq. 12-15, written plainly."""
from __future__ import annotations

import numpy as np


def fuse_features_reference(rows: np.ndarray, F_l: np.ndarray, C_l: np.ndarray, F_g: np.ndarray,
                            C_g: np.ndarray):
    """Eq. 12 in float64: returns new (F_g, C_g); rows with C_l = 0 keep their feature."""
    F = F_g.astype(np.float64).copy()
    C = C_g.astype(np.float64).copy()
    for i, r in enumerate(rows):
        if C_l[i] > 0:
            F[r] = (C_l[i] * F_l[i].astype(np.float64) + C[r] * F[r]) / (C_l[i] + C[r])
            C[r] += C_l[i]
    return F, C


def update_labels_reference(rows: np.ndarray, T_l: np.ndarray, K_l: np.ndarray, T_g: np.ndarray,
                            K_g: np.ndarray):
    """Eq. 13-15 voxel by voxel: returns new (T_g, K_g)."""
    T, K = T_g.copy(), K_g.astype(np.float64).copy()
    for i, r in enumerate(rows):
        t, kl = int(T_l[i]), float(K_l[i])
        if t < 0:
            continue
        if T[r] < 0:
            T[r], K[r] = t, kl
        elif T[r] == t:
            K[r] += kl
        elif kl <= K[r]:
            K[r] -= kl
        else:
            T[r], K[r] = t, kl - K[r]
    return T, K


def fuse_features_numpy(rows: np.ndarray, F_l: np.ndarray, C_l: np.ndarray, F_g: np.ndarray,
                        C_g: np.ndarray) -> None:
    """Eq. 12 vectorised in numpy, in place on float16 ``F_g`` (M, D) and ``C_g``: the benchmark baseline."""
    on = C_l > 0
    r, cl = rows[on], C_l[on].astype(np.float32)
    cg = C_g[r]
    F_g[r] = ((cl[:, None] * F_l[on].astype(np.float32) + cg[:, None] * F_g[r].astype(np.float32))
              / (cl + cg)[:, None]).astype(np.float16)
    C_g[r] = cg + cl


def update_labels_numpy(rows: np.ndarray, T_l: np.ndarray, K_l: np.ndarray, T_g: np.ndarray,
                        K_g: np.ndarray) -> None:
    """Eq. 13-15 vectorised in numpy, in place: the benchmark baseline."""
    on = T_l >= 0
    r, t, kl = rows[on], T_l[on], K_l[on]
    tg, kg = T_g[r], K_g[r]
    free, same = tg < 0, tg == t
    keep = ~free & ~same & (kl <= kg)
    take = ~free & ~same & (kl > kg)
    K_g[r] = np.select([free, same, keep, take], [kl, kg + kl, kg - kl, kl - kg])
    T_g[r] = np.where(free | take, t, tg)
