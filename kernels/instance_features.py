"""Instance-level language features for matching (paper eq. 10's z): sum of C * F over each instance's voxels.

The caller groups the voxel rows by instance (``rows`` sorted by label, ``starts`` the ranges) and zeroes
``out``; one thread per instance adds its rows in order, a block of 16 channels at a time (rows as
``Row16`` vectors, see ``global_fuse.py``), so the result is deterministic on every backend and the float16
rows are read once, without a float32 copy of the grid. (One thread per (instance, block) instead was
2-4x slower on the CPU backend; the work per instance is bounded by ``matching.feature_samples``.)
"""
import taichi as ti

from .global_fuse import BLOCK, Row16

Sum16 = ti.types.vector(BLOCK, ti.f32)


@ti.kernel
def instance_sums_kernel(starts: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (n_ids + 1,) ranges into rows
                         rows: ti.types.ndarray(dtype=ti.i32, ndim=1),  # voxel rows grouped by instance
                         F: ti.types.ndarray(dtype=Row16, ndim=2),  # (voxels, D / BLOCK) grid features
                         C: ti.types.ndarray(dtype=ti.f32, ndim=1),  # (voxels,) confidence
                         out: ti.types.ndarray(dtype=Sum16, ndim=2)):  # (n_ids, D / BLOCK), zeroed by the caller
    for k in range(starts.shape[0] - 1):
        for p in range(starts[k], starts[k + 1]):
            r = rows[p]
            c = C[r]
            for b in range(F.shape[1]):
                out[k, b] += c * ti.cast(F[r, b], ti.f32)
