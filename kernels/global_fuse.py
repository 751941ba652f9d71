"""Local-to-global grid update (paper eq. 12-15): one thread per local voxel (and channel block).

``fuse_features_kernel`` (eq. 12): F_g <- (C_l F_l + C_g F_g) / (C_l + C_g) for the global rows the window's
voxels landed in (new rows arrive zeroed, so they take the local values); ``add_confidence_kernel`` then
C_g <- C_g + C_l. Two kernels because every channel block of a row reads the old C_g.
``copy_rows_kernel`` serves the rows new to the map's features (C_g = 0, so eq. 12 is F_g = F_l): it moves
them as 32-bit words, ~3x faster than the float16 arithmetic (the first window is all new rows). Such rows
hold zeros, so it ORs the words in: the read matters, because Taichi's Vulkan launcher uploads an ndarray
only when the kernel reads it, and a write-only argument comes back with its other elements zeroed.
``update_labels_kernel`` (eq. 13-15) applies the instance label rule per voxel. Local rows are unique in
the global grid, so every output element has one writer: no atomics, the same result on every backend.
"""
import taichi as ti

from .grid_fuse import BLOCK


@ti.kernel
def fuse_features_kernel(rows: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (n,) global row of each local voxel
                         F_l: ti.types.ndarray(dtype=ti.f16, ndim=1),  # (n * D,) local means
                         C_l: ti.types.ndarray(dtype=ti.f32, ndim=1),  # (n,)
                         D: ti.i32,
                         F_g: ti.types.ndarray(dtype=ti.f16, ndim=1),  # (capacity * D,) global means
                         C_g: ti.types.ndarray(dtype=ti.f32, ndim=1)):  # (capacity,), read only here
    for i, b in ti.ndrange(rows.shape[0], D // BLOCK):
        cl = C_l[i]
        if cl > 0:
            r = rows[i]
            cg = C_g[r]
            inv = 1.0 / (cl + cg)
            src = i * D + b * BLOCK
            dst = r * D + b * BLOCK
            for q in ti.static(range(BLOCK)):
                f = (cl * ti.cast(F_l[src + q], ti.f32) + cg * ti.cast(F_g[dst + q], ti.f32)) * inv
                F_g[dst + q] = ti.cast(f, ti.f16)


@ti.kernel
def copy_rows_kernel(src: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (m,) local row
                     dst: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (m,) global row it lands in
                     F_l: ti.types.ndarray(dtype=ti.u32, ndim=1),  # local rows as words (two float16 each)
                     W: ti.i32,  # words per row
                     F_g: ti.types.ndarray(dtype=ti.u32, ndim=1)):
    for i in range(src.shape[0]):
        s = src[i] * W
        d = dst[i] * W
        for k in range(W):
            F_g[d + k] = F_g[d + k] | F_l[s + k]  # the row holds zeros: a copy


@ti.kernel
def add_confidence_kernel(rows: ti.types.ndarray(dtype=ti.i32, ndim=1), C_l: ti.types.ndarray(dtype=ti.f32, ndim=1),
                          C_g: ti.types.ndarray(dtype=ti.f32, ndim=1)):
    for i in range(rows.shape[0]):
        C_g[rows[i]] += C_l[i]


@ti.kernel
def update_labels_kernel(rows: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (n,) global row of each local voxel
                         T_l: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (n,) local label as a global id, -1 none
                         K_l: ti.types.ndarray(dtype=ti.f32, ndim=1),  # (n,)
                         T_g: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (capacity,)
                         K_g: ti.types.ndarray(dtype=ti.f32, ndim=1)):
    for i in range(rows.shape[0]):
        t = T_l[i]
        if t >= 0:
            r = rows[i]
            tg = T_g[r]
            kg = K_g[r]
            kl = K_l[i]
            if tg < 0:  # a voxel no instance holds yet takes the local one
                T_g[r] = t
                K_g[r] = kl
            elif tg == t:  # eq. 13: the matched global instance gains weight
                K_g[r] = kg + kl
            elif kl <= kg:  # eq. 14: another instance holds it more firmly; it keeps it, weakened
                K_g[r] = kg - kl
            else:  # eq. 15: the local segmentation is more reliable here
                T_g[r] = t
                K_g[r] = kl - kg
