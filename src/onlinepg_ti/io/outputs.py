"""What a run writes (the README's outputs): grid.npz, panoptic.ply, instances.json, timings.json, metrics.json.

Every file is written atomically (temporary file + rename): a killed run leaves the previous version or none.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..errors import DataError
from .atomic import atomic_path, atomic_write_text
from .ply import write_vertex_ply


def write_npz(path: os.PathLike | str, **arrays) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:  # a file object: np.savez would append ".npz" to a name
            np.savez(fh, **arrays)


def write_json(path: os.PathLike | str, data) -> None:
    atomic_write_text(path, json.dumps(data, indent=1))


def write_grid(path: os.PathLike | str, grid) -> None:
    write_npz(path, voxel_size=np.float64(grid.voxel_size), coords=grid.coords.astype(np.int32),
              F=grid.F.astype(np.float16, copy=False), C=grid.C.astype(np.float32), T=grid.T.astype(np.int32),
              K=grid.K.astype(np.float32))


def read_grid(path: os.PathLike | str) -> dict:
    """Read a ``grid.npz``; checks the arrays a grid must hold."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "grid.npz not found (is this a run folder?)")
    try:
        with np.load(path, allow_pickle=False) as z:
            g = {k: z[k] for k in z.files}
    except Exception as exc:
        raise DataError(path, f"could not read ({exc})") from None
    for k in ("voxel_size", "coords", "F", "C", "T", "K"):
        if k not in g:
            raise DataError(path, f"array {k!r} missing")
    M = len(g["coords"])
    if g["coords"].shape != (M, 3) or len(g["F"]) != M or len(g["T"]) != M:
        raise DataError(path, "coords, F and T must have one row per voxel")
    g["voxel_size"] = float(g["voxel_size"])
    return g


def instance_colors(ids: np.ndarray) -> np.ndarray:
    """A stable, distinct-ish colour per instance id (grey for -1)."""
    ids = ids.astype(np.int64)
    h = (ids * 2654435761 + 97) & 0xFFFFFF
    col = np.stack([(h >> 16) & 255, (h >> 8) & 255, h & 255], 1).astype(np.uint8) // 2 + 96
    col[ids < 0] = 128
    return col


def class_colors(ids: np.ndarray) -> np.ndarray:
    """A stable colour per class id (grey for -1), from another hash than the instances' so the two differ."""
    ids = np.asarray(ids, np.int64)
    return np.where((ids < 0)[:, None], 128, instance_colors(ids * 40503 + 11)).astype(np.uint8)


def write_panoptic_ply(path: os.PathLike | str, centers: np.ndarray, semantic: np.ndarray,
                       instance: np.ndarray) -> None:
    col = instance_colors(instance)
    write_vertex_ply(path, [
        ("x", centers[:, 0].astype(np.float32)), ("y", centers[:, 1].astype(np.float32)),
        ("z", centers[:, 2].astype(np.float32)),
        ("semantic", semantic.astype(np.int32)), ("instance", instance.astype(np.int32)),
        ("red", col[:, 0]), ("green", col[:, 1]), ("blue", col[:, 2]),
    ])

