"""Weighted scatter-add of per-Gaussian rows into a larger array: dst[rows[i]] += w * src[i].

The mapper sums each view's gradients (over the Gaussians that view rendered) into the step's total (over
the Gaussians being stepped). ``rows`` must be distinct, so every thread owns its destination row and the
sum needs no atomics; numpy's ``dst[rows] += w * src`` gathers, adds and scatters in three passes instead.
"""
import taichi as ti


@ti.kernel
def scatter_add_rows_kernel(src: ti.types.ndarray(dtype=ti.f32, ndim=2), rows: ti.types.ndarray(dtype=ti.i32, ndim=1),
                            w: ti.f32, dst: ti.types.ndarray(dtype=ti.f32, ndim=2)):
    for i in range(src.shape[0]):  # a thread per row (2.4x faster on the CPU than one per element)
        r = rows[i]
        for c in range(src.shape[1]):
            dst[r, c] = dst[r, c] + w * src[i, c]  # a plain store: rows are distinct (no race), no atomic add
