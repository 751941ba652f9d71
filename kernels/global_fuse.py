"""Local-to-global grid update (paper eq. 12-15): one thread per local voxel.

``fuse_features_kernel`` (eq. 12): F_g <- (C_l F_l + C_g F_g) / (C_l + C_g) for the global rows the window's
voxels landed in (new rows arrive zeroed with C_g = 0, so they take the local values); ``add_confidence_kernel``
then C_g <- C_g + C_l, in a second kernel so that every block of a row reads the old C_g.
``update_labels_kernel`` (eq. 13-15) applies the instance label rule per voxel. Local rows are unique in
the global grid, so every output element has one writer: no atomics, the same result on every backend.

Feature rows are (rows, D / BLOCK) arrays of ``Row16`` (16 float16 channels), one thread per row looping over
its blocks. On the CPU backend a scalar ndarray access reloads the array's address after every store, so
the LLVM code stays scalar; a vector element is addressed once per block. The update of `bench fuse`
fell from ~260 to ~110 ms per window with this layout (commit 879f037 against its parent).
"""
import taichi as ti

from .grid_fuse import BLOCK

Row16 = ti.types.vector(BLOCK, ti.f16)


@ti.kernel
def fuse_features_kernel(rows: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (n,) global row of each local voxel
                         F_l: ti.types.ndarray(dtype=Row16, ndim=2),  # (n, D / BLOCK) local means
                         C_l: ti.types.ndarray(dtype=ti.f32, ndim=1),  # (n,)
                         F_g: ti.types.ndarray(dtype=Row16, ndim=2),  # (capacity, D / BLOCK) global means
                         C_g: ti.types.ndarray(dtype=ti.f32, ndim=1)):  # (capacity,), read only here
    for i in range(rows.shape[0]):
        cl = C_l[i]
        if cl > 0:
            r = rows[i]
            cg = C_g[r]
            inv = 1.0 / (cl + cg)
            for b in range(F_l.shape[1]):
                f = (cl * ti.cast(F_l[i, b], ti.f32) + cg * ti.cast(F_g[r, b], ti.f32)) * inv
                F_g[r, b] = ti.cast(f, ti.f16)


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
