"""What a run writes (the README's outputs): grid.npz, panoptic.ply, instances.json, timings.json, metrics.json.

Every file is written atomically (temporary file + rename): a killed run leaves the previous version or none.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import List, Optional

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


def instance_table(centers: np.ndarray, voxel_size: float, F: np.ndarray, C: np.ndarray, T: np.ndarray,
                   names: Optional[List[str]], embeddings: Optional[np.ndarray]):
    """Per instance: id, class (argmax cosine of its feature with the text embeddings), score (that cosine),
    voxel count and axis-aligned box [min xyz, max xyz] in metres. Also returns (ids, features): each
    instance's feature, the confidence-weighted mean of F over its voxels, L2-normalised."""
    from ..panoptic.matching import instance_features

    ids = np.unique(T[T >= 0]) if len(T) else np.zeros(0, np.int64)
    Z = instance_features(F, C, T, ids) if len(ids) and F.ndim == 2 and F.shape[1] else np.zeros((len(ids), 0))
    out = []
    if not len(ids):
        return out, ids, Z.astype(np.float32)
    E = embeddings.astype(np.float64) if embeddings is not None else None
    order = np.argsort(T, kind="stable")
    Ts = T[order]
    starts = np.searchsorted(Ts, ids)
    ends = np.searchsorted(Ts, ids, side="right")
    for k, (tid, a, b) in enumerate(zip(ids.tolist(), starts, ends)):
        rows = order[a:b]
        cls, score = -1, None
        if E is not None and Z.shape[1] and np.any(Z[k]):
            cos = E @ Z[k]
            cls, score = int(np.argmax(cos)), float(np.max(cos))
        lo = centers[rows].min(0) - voxel_size / 2
        hi = centers[rows].max(0) + voxel_size / 2
        out.append(dict(id=int(tid), class_id=cls, class_name=names[cls] if (names and cls >= 0) else None,
                        score=None if score is None else round(score, 4), voxels=int(b - a),
                        box=[[round(float(x), 4) for x in lo], [round(float(x), 4) for x in hi]]))
    return out, ids, Z.astype(np.float32)
