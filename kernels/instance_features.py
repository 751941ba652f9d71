"""Instance-level language features for matching (paper eq. 10's z): sum of C * F over each instance's voxels.

The caller groups the voxel rows by instance (``rows`` sorted by label, ``starts`` the ranges); one thread
per (instance, block of 16 channels) sums its rows in order, so the result is deterministic on every
backend and the float16 rows are read once, without a float32 copy of the grid.
"""
import taichi as ti

from .grid_fuse import BLOCK


@ti.kernel
def instance_sums_kernel(starts: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (n_ids + 1,) ranges into rows
                         rows: ti.types.ndarray(dtype=ti.i32, ndim=1),  # voxel rows grouped by instance
                         F: ti.types.ndarray(dtype=ti.f16, ndim=1),  # (voxels * D,) grid features
                         C: ti.types.ndarray(dtype=ti.f32, ndim=1),  # (voxels,) confidence
                         D: ti.i32,
                         out: ti.types.ndarray(dtype=ti.f32, ndim=1)):  # (n_ids * D,)
    for k, b in ti.ndrange(starts.shape[0] - 1, D // BLOCK):
        acc = ti.Vector.zero(ti.f32, BLOCK)
        for p in range(starts[k], starts[k + 1]):
            r = rows[p]
            c = C[r]
            base = r * D + b * BLOCK
            for q in ti.static(range(BLOCK)):
                acc[q] += c * ti.cast(F[base + q], ti.f32)
        o = k * D + b * BLOCK
        for q in ti.static(range(BLOCK)):
            out[o + q] = acc[q]
