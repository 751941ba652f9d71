"""Sparse voxel grids: voxel keys, back-projection of depth pixels to voxels, the output ``Grid`` and the class
of each voxel, same-label 26-neighbour edges and components. Every grid of a run (the segments, the local and
global grids, the baseline in ``baseline.py``, the outputs) is keyed and classified here."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..io.frame import Frame
from ..io.priors import TextEmbeddings

KEY_BITS = 21
KEY_OFFSET = 1 << (KEY_BITS - 1)  # voxel indices in [-2^20, 2^20): +-31 km at 3 cm
KEY_MASK = (1 << KEY_BITS) - 1
CHUNK_ROWS = 1 << 16  # rows per chunk when normalising/classifying the grid


def pack_keys(ijk: np.ndarray) -> np.ndarray:
    """Voxel indices (N, 3) int -> one sortable int64 key each."""
    ijk = ijk.astype(np.int64) + KEY_OFFSET
    return (ijk[:, 0] << (2 * KEY_BITS)) | (ijk[:, 1] << KEY_BITS) | ijk[:, 2]


def sorted_unique(x: np.ndarray) -> np.ndarray:
    """``np.unique(x)`` of a 1-D array by a stable sort: numpy 2.4's ``np.unique`` goes through a hash table
    that is tens of times slower on millions of distinct int64 keys, where a stable sort merges the sorted
    runs of a concatenation of key lists in about linear time."""
    if len(x) == 0:
        return np.sort(x)
    s = np.sort(x, kind="stable")
    keep = np.empty(len(s), bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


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


def same_label_edge_chunks(keys: np.ndarray, label: np.ndarray):
    """``same_label_edges`` one neighbour direction at a time: (i, j) per direction of HALF_NEIGHBOURS, so a
    caller that keeps only some edges (or a narrower index type) never holds all of them at full width: on a
    million-voxel grid that is ten million edges, 160 MB as int64 pairs."""
    n = len(keys)
    for dx, dy, dz in HALF_NEIGHBOURS:
        nb = keys + (dx << (2 * KEY_BITS)) + (dy << KEY_BITS) + dz
        pos = np.minimum(np.searchsorted(keys, nb), n - 1)
        ok = (keys[pos] == nb) & (label[pos] == label) & (label >= 0)
        yield np.nonzero(ok)[0], pos[ok]


def same_label_edges(keys: np.ndarray, label: np.ndarray):
    """Undirected 26-neighbour edges (i, j), each once, between voxels (sorted ``keys``) of one ``label`` >= 0."""
    rows, cols = zip(*same_label_edge_chunks(keys, label))
    return np.concatenate(rows), np.concatenate(cols)


def same_class_components(keys: np.ndarray, label: np.ndarray) -> np.ndarray:
    """Connected components of voxels (sorted ``keys``) joined to 26-neighbours of the same ``label`` >= 0."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(keys)
    idx = np.int32 if n < 2 ** 31 else np.int64  # the graph's indices: half the memory of int64 edges
    rows, cols = zip(*((r.astype(idx), c.astype(idx)) for r, c in same_label_edge_chunks(keys, label)))
    r, c = np.concatenate(rows), np.concatenate(cols)
    del rows, cols
    graph = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    return comp
