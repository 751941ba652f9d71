"""Feature grid fusion (paper eq. 9): confidence-weighted feature sums per voxel, in two kernels.

``pool_keyframe_kernel`` (once per keyframe): the keyframe's pixels arrive pooled per (voxel, feature cell)
with their summed confidence, grouped by voxel; one thread per (voxel, block of 16 channels) sums
c * f over the voxel's pairs from the keyframe's feature table (float32 accumulators, unrolled) and writes
the keyframe's per-voxel mean feature in float16. ``combine_kernel`` (once per window and keyframe) adds a keyframe's per-voxel
mean feature times its confidence into the window's rows. Every output element has one writer per call, so
no atomics: deterministic on every backend. D must be a multiple of ``BLOCK`` (the caller pads).
"""
import taichi as ti

BLOCK = 16


@ti.kernel
def pool_keyframe_kernel(group_start: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (R + 1,) pair ranges per voxel
                         cells: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (P,) feature cell of each pair
                         conf: ti.types.ndarray(dtype=ti.f32, ndim=1),  # (P,)
                         table: ti.types.ndarray(dtype=ti.f32, ndim=1),  # (cells * D,) flat
                         D: ti.i32,
                         out: ti.types.ndarray(dtype=ti.f16, ndim=1)):  # (R * D,) mean c f / sum c per voxel
    for i, b in ti.ndrange(group_start.shape[0] - 1, D // BLOCK):
        acc = ti.Vector.zero(ti.f32, BLOCK)
        csum = 0.0
        for p in range(group_start[i], group_start[i + 1]):
            c = conf[p]
            csum += c
            base = cells[p] * D + b * BLOCK
            for q in ti.static(range(BLOCK)):
                acc[q] += c * table[base + q]
        inv = 0.0
        if csum > 0:
            inv = 1.0 / csum
        o = i * D + b * BLOCK
        for q in ti.static(range(BLOCK)):
            out[o + q] = ti.cast(acc[q] * inv, ti.f16)


@ti.kernel
def combine_kernel(rows: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (R,) window row of each keyframe voxel
                   mean: ti.types.ndarray(dtype=ti.f16, ndim=1),  # (R * D,) the keyframe's per-voxel mean
                   conf: ti.types.ndarray(dtype=ti.f32, ndim=1),  # (R,) its summed confidence
                   D: ti.i32,
                   F: ti.types.ndarray(dtype=ti.f32, ndim=1)):  # (window rows * D,) accumulated sum of c f
    for i, b in ti.ndrange(rows.shape[0], D // BLOCK):
        c = conf[i]
        src = i * D + b * BLOCK
        dst = rows[i] * D + b * BLOCK
        for q in ti.static(range(BLOCK)):
            F[dst + q] += c * ti.cast(mean[src + q], ti.f32)


@ti.kernel
def normalize_kernel(F: ti.types.ndarray(dtype=ti.f32, ndim=1), C: ti.types.ndarray(dtype=ti.f32, ndim=1), D: ti.i32,
                     out: ti.types.ndarray(dtype=ti.f16, ndim=1)):
    """out = F / C per row (0 where C = 0), stored in float16."""
    for r, b in ti.ndrange(C.shape[0], D // BLOCK):
        inv = 0.0
        if C[r] > 0:
            inv = 1.0 / C[r]
        o = r * D + b * BLOCK
        for q in ti.static(range(BLOCK)):
            out[o + q] = ti.cast(F[o + q] * inv, ti.f16)
