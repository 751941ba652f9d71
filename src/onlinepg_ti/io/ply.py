"""Binary PLY with custom vertex properties (plyfile), written atomically."""
from __future__ import annotations

import os
from typing import List, Tuple

import numpy as np

from .atomic import atomic_path


def write_vertex_ply(path: os.PathLike | str, columns: List[Tuple[str, np.ndarray]]) -> None:
    """Write a binary little-endian PLY whose vertices have the given named columns, in order."""
    from plyfile import PlyData, PlyElement

    n = len(columns[0][1])
    arr = np.empty(n, dtype=[(name, col.dtype.str) for name, col in columns])
    for name, col in columns:
        if len(col) != n:
            raise ValueError(f"column {name} has {len(col)} rows, expected {n}")
        arr[name] = col
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(arr, "vertex")], text=False, byte_order="<").write(str(tmp))
