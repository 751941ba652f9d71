"""Stage 3 of the rasterizer: per-pixel front-to-back alpha compositing over the pixel's tile list.

alpha = min(0.99, sigma exp(power)); a Gaussian with power > 0 or alpha < 1/255 is skipped; a pixel stops
(without adding the Gaussian) once T (1 - alpha) would fall below 1e-4. Outputs colour (+ T * background),
expected depth D = sum w_i z_i, the final transmittance T (alpha image = 1 - T), the number of list entries
up to and including the last contributor (where the backward replay starts), and optionally an F-channel
feature image. One thread per pixel: no shared memory or block sync, so every backend runs it.
"""
import taichi as ti

from onlinepg_ti.reference.raster import ALPHA_MAX, ALPHA_MIN, T_MIN, TILE


@ti.kernel
def raster_forward_kernel(
    mean2d: ti.types.ndarray(dtype=ti.f32, ndim=2),
    conic: ti.types.ndarray(dtype=ti.f32, ndim=2),
    depth: ti.types.ndarray(dtype=ti.f32, ndim=1),
    opacity_logits: ti.types.ndarray(dtype=ti.f32, ndim=1),
    colors: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (N, 3)
    features: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (N, F); F = 0 renders none
    n_feat: ti.i32,
    tile_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
    tile_count: ti.types.ndarray(dtype=ti.i32, ndim=1),
    gauss_ids: ti.types.ndarray(dtype=ti.i32, ndim=1),
    tiles_x: ti.i32,
    bg_r: ti.f32, bg_g: ti.f32, bg_b: ti.f32,
    out_color: ti.types.ndarray(dtype=ti.f32, ndim=3),  # (H, W, 3)
    out_depth: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (H, W)
    out_T: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (H, W)
    out_last: ti.types.ndarray(dtype=ti.i32, ndim=2),  # (H, W)
    out_feat: ti.types.ndarray(dtype=ti.f32, ndim=3),  # (H, W, F)
):
    H, W = out_depth.shape[0], out_depth.shape[1]
    for v, u in ti.ndrange(H, W):
        t = (v // TILE) * tiles_x + u // TILE
        start = tile_start[t]
        end = start + tile_count[t]
        T = 1.0
        C = ti.Vector([0.0, 0.0, 0.0])
        D = 0.0
        last = 0
        for f in range(n_feat):
            out_feat[v, u, f] = 0.0
        j = start
        while j < end:
            g = gauss_ids[j]
            dx = u - mean2d[g, 0]
            dy = v - mean2d[g, 1]
            power = -0.5 * (conic[g, 0] * dx * dx + conic[g, 2] * dy * dy) - conic[g, 1] * dx * dy
            if power <= 0.0:
                op = 1.0 / (1.0 + ti.exp(-opacity_logits[g]))
                alpha = ti.min(ALPHA_MAX, op * ti.exp(power))
                if alpha >= ALPHA_MIN:
                    test_T = T * (1.0 - alpha)
                    if test_T < T_MIN:
                        break
                    w = alpha * T
                    C += w * ti.Vector([colors[g, 0], colors[g, 1], colors[g, 2]])
                    D += w * depth[g]
                    for f in range(n_feat):
                        out_feat[v, u, f] += w * features[g, f]
                    T = test_T
                    last = j - start + 1
            j += 1
        out_color[v, u, 0] = C[0] + T * bg_r
        out_color[v, u, 1] = C[1] + T * bg_g
        out_color[v, u, 2] = C[2] + T * bg_b
        out_depth[v, u] = D
        out_T[v, u] = T
        out_last[v, u] = last
