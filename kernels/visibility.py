"""Visibility and containment of segment voxels in the window's keyframes (geometry cue eq. 4, view consensus).

One thread per (voxel entry, keyframe): the voxel centre is projected into the keyframe's subsampled depth
image; it is *visible* there when it lands inside the image in front of the camera and is not occluded, i.e.
its depth is at most the observed depth + (tol_abs + tol_rel * z) (a voxel centre sits up to half a voxel
diagonal behind the surface it came from). Each visible entry adds 1 to ``vis[segment, keyframe]`` and 1 to
``hist[segment, keyframe, mask]`` for the compact mask id it lands on (0 = no mask), so containment (which
mask holds most of a segment's visible voxels) is read off the histogram. Flat 2D loop, integer atomics only.
"""
import taichi as ti


@ti.kernel
def visibility_kernel(centers: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (E, 3) world
                      entry_seg: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (E,)
                      w2c: ti.types.ndarray(dtype=ti.f32, ndim=3),  # (K, 3, 4)
                      intr: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (K, 4): fx fy cx cy of the small images
                      depth: ti.types.ndarray(dtype=ti.f32, ndim=3),  # (K, h, w)
                      masks: ti.types.ndarray(dtype=ti.i32, ndim=3),  # (K, h, w) compact ids
                      tol_abs: ti.f32, tol_rel: ti.f32, n_mask: ti.i32,
                      vis: ti.types.ndarray(dtype=ti.i32, ndim=2),  # (S, K) zeroed
                      hist: ti.types.ndarray(dtype=ti.i32, ndim=1)):  # (S * K * n_mask,) zeroed
    n_kf = w2c.shape[0]
    h, w = depth.shape[1], depth.shape[2]
    for e, k in ti.ndrange(centers.shape[0], n_kf):
        x, y, z0 = centers[e, 0], centers[e, 1], centers[e, 2]
        cx = w2c[k, 0, 0] * x + w2c[k, 0, 1] * y + w2c[k, 0, 2] * z0 + w2c[k, 0, 3]
        cy = w2c[k, 1, 0] * x + w2c[k, 1, 1] * y + w2c[k, 1, 2] * z0 + w2c[k, 1, 3]
        cz = w2c[k, 2, 0] * x + w2c[k, 2, 1] * y + w2c[k, 2, 2] * z0 + w2c[k, 2, 3]
        if cz > 0.05:
            fu = intr[k, 0] * cx / cz + intr[k, 2] + 0.5
            fv = intr[k, 1] * cy / cz + intr[k, 3] + 0.5
            if fu >= 0 and fv >= 0 and fu < w and fv < h:  # compared in float before any cast
                u = ti.cast(fu, ti.i32)
                v = ti.cast(fv, ti.i32)
                d = depth[k, v, u]
                if d > 0 and cz <= d + tol_abs + tol_rel * cz:
                    s = entry_seg[e]
                    ti.atomic_add(vis[s, k], 1)
                    m = ti.min(masks[k, v, u], n_mask - 1)
                    ti.atomic_add(hist[(s * n_kf + k) * n_mask + m], 1)
