"""Local feature grid (paper eq. 9): sum of c * f over the window's pixels, per voxel, for one keyframe.

The keyframe's pixels arrive pooled per (voxel, feature cell) with their summed confidence and grouped by
voxel row; one thread per (row, channel) sums its row's pairs from the keyframe's feature table and adds the
result to ``F`` (each row appears once per call, so no atomics: deterministic on every backend).
"""
import taichi as ti


@ti.kernel
def fuse_features_kernel(rows: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (R,) grid row of each group
                         group_start: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (R + 1,) pair ranges
                         cells: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (P,) feature cell of each pair
                         conf: ti.types.ndarray(dtype=ti.f32, ndim=1),  # (P,)
                         table: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (cells, D)
                         F: ti.types.ndarray(dtype=ti.f32, ndim=2)):  # (grid rows, D), accumulated
    for i, d in ti.ndrange(rows.shape[0], table.shape[1]):
        acc = 0.0
        for p in range(group_start[i], group_start[i + 1]):
            acc += conf[p] * table[cells[p], d]
        F[rows[i], d] += acc
