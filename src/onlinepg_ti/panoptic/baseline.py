"""The numpy reference fusion (``fusion.method=reference``): a deliberately naive baseline, and the oracle for the
Taichi grid kernels.

Per keyframe: lift every valid depth pixel to its 3 cm voxel, add ``c * f`` and ``c`` of the pixel's language
feature to the voxel (so ``F = sum(c f) / sum(c)``, ``C = sum(c)``: eq. 9's confidence-weighted average, over
all keyframes instead of one window). At the end each voxel's class is the argmax cosine of ``F`` with the
text embeddings, and instances are connected components (26-neighbourhood) of same-class voxels.
No masks, no clustering, no matching: everything OnlinePG adds must beat this.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from ..io.frame import Frame
from ..io.priors import Priors, TextEmbeddings
from .voxels import CHUNK_ROWS, Grid, backproject, classify_voxels, pack_keys, same_class_components, unpack_keys


class ReferenceFusion:
    """Accumulates keyframes into a sparse voxel grid held as sorted int64 keys + dense rows."""

    def __init__(self, voxel_size: float = 0.03, max_depth: float = 6.0, pixel_stride: int = 1):
        self.voxel_size = float(voxel_size)
        self.max_depth = float(max_depth)
        self.pixel_stride = int(pixel_stride)
        self.dim: Optional[int] = None
        self.n = 0
        self._keys = np.zeros(0, np.int64)  # row order
        self._F = np.zeros((0, 0), np.float32)  # sum of c * f
        self._C = np.zeros(0, np.float32)  # sum of c
        self._N = np.zeros(0, np.float32)  # depth points that fell in the voxel
        self._sorted_keys = np.zeros(0, np.int64)
        self._sorted_rows = np.zeros(0, np.int64)

    def state_dict(self) -> dict:
        """The accumulated sums (row order kept), for checkpoints; ``load_state`` restores them exactly."""
        n = self.n
        return {"keys": self._keys[:n].copy(), "F": self._F[:n].copy(), "C": self._C[:n].copy(),
                "N": self._N[:n].copy(), "dim": np.array(-1 if self.dim is None else self.dim, np.int64)}

    def load_state(self, d: dict) -> None:
        self.dim = None if int(d["dim"]) < 0 else int(d["dim"])
        self.n = len(d["keys"])
        self._keys, self._C, self._N = (np.array(d[k]) for k in ("keys", "C", "N"))
        self._F = np.array(d["F"]) if self.dim else np.zeros((self.n, 0), np.float32)
        order = np.argsort(self._keys, kind="stable")
        self._sorted_keys, self._sorted_rows = self._keys[order], order

    def _rows_for(self, keys: np.ndarray) -> np.ndarray:
        """Row of each (unique) key, appending rows for keys not seen before."""
        n = self.n
        pos = np.searchsorted(self._sorted_keys, keys)
        pos_c = np.minimum(pos, max(n - 1, 0))
        found = (n > 0) & (self._sorted_keys[pos_c] == keys) if n else np.zeros(len(keys), bool)
        rows = np.empty(len(keys), np.int64)
        rows[found] = self._sorted_rows[pos_c[found]]
        new = np.nonzero(~found)[0]
        rows[new] = np.arange(n, n + len(new))
        if len(new):
            self._grow(n + len(new))
            self._keys[n:n + len(new)] = keys[new]
            self.n = n + len(new)
            order = np.argsort(self._keys[:self.n], kind="stable")
            self._sorted_keys = self._keys[:self.n][order]
            self._sorted_rows = order
        return rows

    def _grow(self, need: int) -> None:
        cap = len(self._keys)
        if need <= cap:
            return
        cap = max(need, 2 * cap, 1024)
        d = self.dim or 0

        def grow(a, shape):
            b = np.zeros(shape, a.dtype)
            b[:len(a)] = a
            return b

        self._keys = grow(self._keys, cap)
        self._F = grow(self._F, (cap, d))
        self._C = grow(self._C, cap)
        self._N = grow(self._N, cap)

    def integrate(self, frame: Frame, priors: Optional[Priors]) -> int:
        """Fuse one keyframe (geometry only when ``priors`` has no features). Returns the points fused."""
        world, v, u = backproject(frame, self.max_depth, self.pixel_stride)
        if len(world) == 0:
            return 0
        vox = np.floor(world / self.voxel_size).astype(np.int64)
        keys = pack_keys(vox)
        ukeys, inv = np.unique(keys, return_inverse=True)
        has_feat = priors is not None and priors.dim is not None
        if has_feat and self.dim is None:
            self.dim = priors.dim
            self._F = np.zeros((len(self._keys), self.dim), np.float32)
        rows = self._rows_for(ukeys)
        self._N[rows] += np.bincount(inv, minlength=len(ukeys)).astype(np.float32)
        if not has_feat:
            return len(world)
        if priors.dim != self.dim:
            raise ValueError(f"feature dimension changed from {self.dim} to {priors.dim}")
        H, W = frame.depth.shape
        table, conf, cell = priors.pixel_lookup(v, u, H, W)
        keep = conf > 0
        if not np.any(keep):
            return len(world)
        # W[voxel, cell] = summed confidence of the pixels of this voxel that read that feature cell, so the
        # D-wide work is one sparse-dense product per keyframe instead of one row per pixel.
        from scipy.sparse import coo_matrix

        W = coo_matrix((conf[keep], (inv[keep], cell[keep])), shape=(len(ukeys), len(table))).tocsr()
        CHUNK = 1 << 14  # bound the (voxels, D) temporary
        for a in range(0, len(ukeys), CHUNK):
            self._F[rows[a:a + CHUNK]] += W[a:a + CHUNK] @ table
        self._C[rows] += np.asarray(W.sum(axis=1), dtype=np.float32).ravel()
        return len(world)

    def grid(self, text: Optional[TextEmbeddings], min_instance_voxels: int = 20) -> Grid:
        """The fused grid: features, classes, and same-class connected components as instances."""
        order = self._sorted_rows
        keys = self._sorted_keys
        C = self._C[order]
        # Normalise in chunks straight into float16 (the grid's storage type): no full-size float32 copies.
        F = np.zeros((len(order), self.dim or 0), np.float16)
        if self.dim:
            for a in range(0, len(order), CHUNK_ROWS):
                c = C[a:a + CHUNK_ROWS]
                f = self._F[order[a:a + CHUNK_ROWS]]
                f /= np.maximum(c, 1e-12)[:, None]
                f[c <= 0] = 0
                F[a:a + CHUNK_ROWS] = f
        sem = classify_voxels(F, C, text)
        T = np.full(len(keys), -1, np.int32)
        K = np.zeros(len(keys), np.float32)
        if len(keys) and np.any(sem >= 0):
            comp = same_class_components(keys, sem)
            comp[sem < 0] = -1
            ids, counts = np.unique(comp[comp >= 0], return_counts=True)
            big = ids[counts >= min_instance_voxels]
            remap = np.full(comp.max() + 2, -1, np.int32)
            remap[big] = np.arange(len(big), dtype=np.int32)
            T = remap[comp]
            K[T >= 0] = 1.0
        return Grid(self.voxel_size, unpack_keys(keys).astype(np.int32), F, C, T, K, sem)
