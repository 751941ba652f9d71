"""The numpy reference fusion: a deliberately naive baseline, and the oracle for the Taichi grid kernels.

Per keyframe: lift every valid depth pixel to its 3 cm voxel, add ``c * f`` and ``c`` of the pixel's language
feature to the voxel (so ``F = sum(c f) / sum(c)``, ``C = sum(c)``: eq. 9's confidence-weighted average, over
all keyframes instead of one window). At the end each voxel's class is the argmax cosine of ``F`` with the
text embeddings, and instances are connected components (26-neighbourhood) of same-class voxels.
No masks, no clustering, no matching: everything OnlinePG adds must beat this.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..io.frame import Frame
from ..io.priors import Priors, TextEmbeddings

KEY_BITS = 21
KEY_OFFSET = 1 << (KEY_BITS - 1)  # voxel indices in [-2^20, 2^20): +-31 km at 3 cm
KEY_MASK = (1 << KEY_BITS) - 1
CHUNK_ROWS = 1 << 16  # rows per chunk when normalising/classifying the grid


def pack_keys(ijk: np.ndarray) -> np.ndarray:
    """Voxel indices (N, 3) int -> one sortable int64 key each."""
    ijk = ijk.astype(np.int64) + KEY_OFFSET
    return (ijk[:, 0] << (2 * KEY_BITS)) | (ijk[:, 1] << KEY_BITS) | ijk[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    return np.stack([(keys >> (2 * KEY_BITS)) & KEY_MASK, (keys >> KEY_BITS) & KEY_MASK, keys & KEY_MASK],
                    1).astype(np.int64) - KEY_OFFSET


def backproject(frame: Frame, max_depth: float, stride: int = 1):
    """World points (N, 3) of the valid depth pixels, with their pixel rows ``v`` and columns ``u``."""
    d = frame.depth[::stride, ::stride]
    vv, uu = np.nonzero((d > 0) & (d < max_depth))
    z = d[vv, uu].astype(np.float64)
    v, u = vv * stride, uu * stride
    K = frame.intrinsics
    cam = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], 1)
    world = cam @ frame.pose[:3, :3].T + frame.pose[:3, 3]
    return world, v, u


@dataclass
class Grid:
    """The spatial attribute grid, one row per occupied voxel (README's outputs: ``grid.npz``)."""

    voxel_size: float
    coords: np.ndarray  # int32 (M, 3)
    F: np.ndarray  # float16 (M, D), the confidence-weighted mean
    C: np.ndarray  # float32 (M,)
    T: np.ndarray  # int32 (M,), -1 none
    K: np.ndarray  # float32 (M,)
    semantic: np.ndarray  # int32 (M,): vocabulary row, -1 none

    @property
    def centers(self) -> np.ndarray:
        return (self.coords.astype(np.float64) + 0.5) * self.voxel_size


def classify_voxels(F: np.ndarray, C: np.ndarray, text: Optional[TextEmbeddings]) -> np.ndarray:
    """Vocabulary row of the highest cosine similarity per voxel; -1 where there is no feature."""
    sem = np.full(len(F), -1, np.int32)
    if text is None or F.shape[1] == 0 or len(F) == 0:
        return sem
    if text.embeddings.shape[1] != F.shape[1]:
        raise ValueError(f"feature dimension {F.shape[1]} != text embedding dimension {text.embeddings.shape[1]}")
    E = text.embeddings.T.astype(np.float32)
    for a in range(0, len(F), CHUNK_ROWS):  # chunks: F may be float16 and large
        f = F[a:a + CHUNK_ROWS].astype(np.float32)
        c = C[a:a + CHUNK_ROWS] > 0
        sem[a:a + CHUNK_ROWS] = np.where(c, np.argmax(f @ E, axis=1), -1)
    return sem


# Half of the 26-neighbourhood: each undirected edge once.
HALF_NEIGHBOURS = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
                   if (dx, dy, dz) > (0, 0, 0)]


def same_label_edges(keys: np.ndarray, label: np.ndarray):
    """Undirected 26-neighbour edges (i, j), each once, between voxels (sorted ``keys``) of one ``label`` >= 0."""
    n = len(keys)
    rows, cols = [], []
    for dx, dy, dz in HALF_NEIGHBOURS:
        nb = keys + (dx << (2 * KEY_BITS)) + (dy << KEY_BITS) + dz
        pos = np.minimum(np.searchsorted(keys, nb), n - 1)
        ok = (keys[pos] == nb) & (label[pos] == label) & (label >= 0)
        rows.append(np.nonzero(ok)[0])
        cols.append(pos[ok])
    return np.concatenate(rows), np.concatenate(cols)


def same_class_components(keys: np.ndarray, label: np.ndarray) -> np.ndarray:
    """Connected components of voxels (sorted ``keys``) joined to 26-neighbours of the same ``label`` >= 0."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(keys)
    r, c = same_label_edges(keys, label)
    graph = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    return comp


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
