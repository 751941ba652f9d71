"""Stage 4 of the rasterizer: manual backward of the compositing, back to front (no ``ti.ad``).

Each pixel replays its tile list from its last contributor down to the first, recovering the transmittance
before each Gaussian as T_i = T_(i+1) / (1 - alpha_i) from the final T. With S the colour (and depth) already
composited behind Gaussian i, including T_final * background:

    dL/dc_i     = alpha_i T_i dL/dC                  dL/dz_i = alpha_i T_i dL/dD
    dL/dalpha_i = sum_k dL/dC_k (T_i c_ik - S_k / (1 - alpha_i))  (+ the same with z_i and S_D for depth)

and alpha = sigma exp(power) (when not clamped at 0.99) carries dL/dalpha to the opacity logit (through the
sigmoid), the 2D mean and the conic. Per-Gaussian sums use float atomics.
"""
import taichi as ti

from onlinepg_ti.reference.raster import ALPHA_MAX, ALPHA_MIN, TILE


@ti.kernel
def raster_backward_kernel(
    mean2d: ti.types.ndarray(dtype=ti.f32, ndim=2),
    conic: ti.types.ndarray(dtype=ti.f32, ndim=2),
    depth: ti.types.ndarray(dtype=ti.f32, ndim=1),
    opacity_logits: ti.types.ndarray(dtype=ti.f32, ndim=1),
    colors: ti.types.ndarray(dtype=ti.f32, ndim=2),
    tile_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
    gauss_ids: ti.types.ndarray(dtype=ti.i32, ndim=1),
    tiles_x: ti.i32,
    bg_r: ti.f32, bg_g: ti.f32, bg_b: ti.f32,
    final_T: ti.types.ndarray(dtype=ti.f32, ndim=2),
    last: ti.types.ndarray(dtype=ti.i32, ndim=2),
    grad_color_img: ti.types.ndarray(dtype=ti.f32, ndim=3),  # dL/dC (H, W, 3)
    grad_depth_img: ti.types.ndarray(dtype=ti.f32, ndim=2),  # dL/dD (H, W)
    g_mean2d: ti.types.ndarray(dtype=ti.f32, ndim=2),  # out, accumulated (zero it first)
    g_conic: ti.types.ndarray(dtype=ti.f32, ndim=2),
    g_opacity: ti.types.ndarray(dtype=ti.f32, ndim=1),  # w.r.t. the logit
    g_colors: ti.types.ndarray(dtype=ti.f32, ndim=2),
    g_depth: ti.types.ndarray(dtype=ti.f32, ndim=1),
):
    H, W = final_T.shape[0], final_T.shape[1]
    for v, u in ti.ndrange(H, W):
        t = (v // TILE) * tiles_x + u // TILE
        start = tile_start[t]
        n = last[v, u]
        T = final_T[v, u]
        gC = ti.Vector([grad_color_img[v, u, 0], grad_color_img[v, u, 1], grad_color_img[v, u, 2]])
        gD = grad_depth_img[v, u]
        S = T * ti.Vector([bg_r, bg_g, bg_b])
        SD = 0.0
        j = start + n - 1
        while j >= start:
            g = gauss_ids[j]
            dx = u - mean2d[g, 0]
            dy = v - mean2d[g, 1]
            a, b, c = conic[g, 0], conic[g, 1], conic[g, 2]
            power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
            if power <= 0.0:
                op = 1.0 / (1.0 + ti.exp(-opacity_logits[g]))
                G = ti.exp(power)
                alpha = ti.min(ALPHA_MAX, op * G)
                if alpha >= ALPHA_MIN:
                    T = T / (1.0 - alpha)  # transmittance in front of g
                    w = alpha * T
                    col = ti.Vector([colors[g, 0], colors[g, 1], colors[g, 2]])
                    z = depth[g]
                    for k in ti.static(range(3)):
                        ti.atomic_add(g_colors[g, k], w * gC[k])
                    ti.atomic_add(g_depth[g], w * gD)
                    inv = 1.0 / (1.0 - alpha)
                    d_alpha = (gC * (T * col - S * inv)).sum() + gD * (T * z - SD * inv)
                    S += w * col
                    SD += w * z
                    if op * G < ALPHA_MAX:
                        d_power = d_alpha * alpha
                        ti.atomic_add(g_opacity[g], d_alpha * G * op * (1.0 - op))
                        ti.atomic_add(g_mean2d[g, 0], d_power * (a * dx + b * dy))
                        ti.atomic_add(g_mean2d[g, 1], d_power * (c * dy + b * dx))
                        ti.atomic_add(g_conic[g, 0], -0.5 * d_power * dx * dx)
                        ti.atomic_add(g_conic[g, 1], -d_power * dx * dy)
                        ti.atomic_add(g_conic[g, 2], -0.5 * d_power * dy * dy)
            j -= 1
