"""``map.ply``: Gaussians in the standard 3DGS PLY layout (the README's outputs), which 3DGS viewers open.

Columns ``x y z nx ny nz f_dc_0..2 opacity scale_0..2 rot_0..3`` (float32), activations as graphdeco's
reference stores them: opacity as a logit, scales as logs, rotation as a (w, x, y, z) quaternion, colour as
the degree-0 spherical-harmonic coefficient, f_dc = (rgb - 0.5) / C0.
"""
from __future__ import annotations

import os

import numpy as np

from ..errors import DataError
from ..raster.rasterizer import GaussianParams
from .ply import write_vertex_ply

SH_C0 = 0.28209479177387814
COLUMNS = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
           + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)])


def write_gaussian_ply(path: os.PathLike | str, g: GaussianParams) -> None:
    n = len(g)
    f = lambda a: np.ascontiguousarray(a, np.float32)
    normals = np.zeros((n, 3), np.float32)
    dc = (g.colors - 0.5) / SH_C0
    cols = ([(c, f(g.means[:, i])) for i, c in enumerate("xyz")]
            + [(c, normals[:, i]) for i, c in enumerate(("nx", "ny", "nz"))]
            + [(f"f_dc_{i}", f(dc[:, i])) for i in range(3)] + [("opacity", f(g.opacity_logits))]
            + [(f"scale_{i}", f(g.log_scales[:, i])) for i in range(3)]
            + [(f"rot_{i}", f(g.quats[:, i])) for i in range(4)])
    write_vertex_ply(path, cols)


def read_gaussian_ply(path: os.PathLike | str) -> GaussianParams:
    """Read a 3DGS PLY (ours or graphdeco's; higher SH bands are ignored)."""
    from plyfile import PlyData

    try:
        v = PlyData.read(str(path))["vertex"].data
    except Exception as exc:  # plyfile raises several types for truncated or foreign files
        raise DataError(path, f"not a readable PLY ({exc})") from None
    missing = [c for c in COLUMNS if c not in v.dtype.names and c not in ("nx", "ny", "nz")]
    if missing:
        raise DataError(path, f"not a 3DGS PLY: missing columns {missing}")
    col = lambda names: np.stack([np.asarray(v[c], np.float32) for c in names], 1)
    dc = col([f"f_dc_{i}" for i in range(3)])
    return GaussianParams.cast(col("xyz"), col([f"scale_{i}" for i in range(3)]), col([f"rot_{i}" for i in range(4)]),
                               np.asarray(v["opacity"], np.float32), dc * SH_C0 + 0.5)
