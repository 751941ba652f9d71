"""The surface depth, an output-only pass after the forward: per pixel, the weighted mean depth of the Gaussians
it composites within a band around its median depth (``reference.raster.surface_depth_band``, the oracle).

One thread per pixel (every backend: no atomics, no shared memory) replays the pixel's bin list, as the
forward composited it, up to its last contributor (``out_last``): the same power, alpha and transmittance
expressions (``raster_forward``'s ``slot_at``), so the same slots count. With the
centre depth a list is sorted by depth, so the walk stops at the first slot past the band; with ``affine``
(a Gaussian's depth at the pixel is z + g . d, not sorted) it walks to the last contributor. Never in the
optimiser's loop: the quality views and ``onlinepg-ti render`` call it, so it has no backward.
"""
import taichi as ti

from .constants import BIN, T_MIN

from .raster_forward import TILE_PIXELS, Row, slot_at, slot_depth, tile_pixel


@ti.kernel
def surface_depth_kernel(
    packed: ti.types.ndarray(dtype=Row, ndim=1),
    tile_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
    last: ti.types.ndarray(dtype=ti.i32, ndim=2),  # (H, W) the forward's list entries up to the last contributor
    median: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (H, W) the forward's median depth; 0 = none
    band: ti.f32, band_rel: ti.f32,
    out: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (H, W) the surface depth; 0 where the pixel has no median
    affine: ti.template(),  # splat_depth = "affine" (raster_forward)
):
    H, W = out.shape[0], out.shape[1]
    tiles_x, tiles_y = (W + BIN - 1) // BIN, (H + BIN - 1) // BIN
    for k in range(tiles_x * tiles_y * TILE_PIXELS):
        t, u, v = tile_pixel(k, tiles_x)
        if u < W and v < H:
            zm = median[v, u]
            lim = ti.max(band, band_rel * zm)
            T = 1.0
            sw = 0.0
            sz = 0.0
            j = tile_start[t]
            end = j + last[v, u]
            if zm <= 0.0:
                end = j  # no median, no surface
            while j < end:
                p = packed[j]
                if ti.static(not affine):
                    if p[9] > zm + lim:  # sorted by depth: every later slot lies past the band too
                        break
                alpha, dx, dy = slot_at(p, u, v)
                if alpha > 0.0:
                    test_T = T * (1.0 - alpha)
                    if test_T < T_MIN:
                        break
                    z = slot_depth(p, dx, dy, affine)
                    if ti.abs(z - zm) <= lim:
                        w = alpha * T
                        sw += w
                        sz += w * z
                    T = test_T
                j += 1
            res = 0.0
            if sw > 0.0:
                res = sz / sw
            out[v, u] = res
