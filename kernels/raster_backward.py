"""Stage 4 of the rasterizer: manual backward of the compositing, back to front (no ``ti.ad``).

Each pixel replays its tile list from its last contributor down to the first, recovering the transmittance
before each Gaussian as T_i = T_(i+1) / (1 - alpha_i) from the final T. With S the colour (and depth) already
composited behind Gaussian i, including T_final * background:

    dL/dc_i     = alpha_i T_i dL/dC                  dL/dz_i = alpha_i T_i dL/dD
    dL/dalpha_i = sum_k dL/dC_k (T_i c_ik - S_k / (1 - alpha_i))  (+ the same with z_i and S_D for depth)

and alpha = sigma exp(power) (when not clamped at 0.99) carries dL/dalpha to the opacity logit (through the
sigmoid), the 2D mean and the conic. Gradients go to one row per list *slot* (``grad_slot``, 10 numbers:
mean2d x y, conic a b c, logit, colour r g b, z); ``reduce_kernel`` then sums each Gaussian's slots, so no
gradient is added with a global per-Gaussian atomic. Two schedules fill ``grad_slot``:
  - ``backward_tiles_kernel`` (CPU only, see RasterConfig): one thread per bin walks the list once, back to
    front, over the pixels of each Gaussian's alpha >= 1/255 box, keeping each pixel's replay state (T, S, S_D)
    in a scratch image; no atomics at all, so the result is deterministic.
  - ``backward_pixels_kernel`` (GPU): one thread per pixel, float atomics into the slot rows (contention only
    among the pixels of one tile).
"""
import taichi as ti

from onlinepg_ti.reference.raster import ALPHA_MAX, ALPHA_MIN, BIN

from .raster_forward import TILE_PIXELS, Row, exp_neg, tile_pixel

NGRAD = 10
# vector elements, addressed once each (see raster_forward.Row)
Grad = ti.types.vector(NGRAD, ti.f32)
State = ti.types.vector(5, ti.f32)  # a pixel's replay state: T, S r g b, S_D
Vec3 = ti.types.vector(3, ti.f32)


@ti.func
def _slot_terms(p, u, v, T, S, SD, gC, gD):
    """Replay the slot whose packed row is p at pixel (u, v): returns (hit, T before it, S, SD, grads[10]) with
    S, SD updated."""
    g = ti.Vector.zero(ti.f32, NGRAD)
    hit = False
    dx = u - p[0]
    dy = v - p[1]
    a, b, c = p[2], p[3], p[4]
    power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
    if power <= 0.0 and power >= p[10]:
        op = p[5]
        G = exp_neg(power)  # the forward's exp, so both agree on the thresholds
        alpha = ti.min(ALPHA_MAX, op * G)
        if alpha >= ALPHA_MIN:
            hit = True
            T = T / (1.0 - alpha)  # transmittance in front of this Gaussian
            w = alpha * T
            col = ti.Vector([p[6], p[7], p[8]])
            z = p[9]
            inv = 1.0 / (1.0 - alpha)
            d_alpha = (gC * (T * col - S * inv)).sum() + gD * (T * z - SD * inv)
            S += w * col
            SD += w * z
            g[6] = w * gC[0]
            g[7] = w * gC[1]
            g[8] = w * gC[2]
            g[9] = w * gD
            if op * G < ALPHA_MAX:
                d_power = d_alpha * alpha
                g[5] = d_alpha * G * op * (1.0 - op)
                g[0] = d_power * (a * dx + b * dy)
                g[1] = d_power * (c * dy + b * dx)
                g[2] = -0.5 * d_power * dx * dx
                g[3] = -d_power * dx * dy
                g[4] = -0.5 * d_power * dy * dy
    return hit, T, S, SD, g


@ti.kernel
def backward_tiles_kernel(
    packed: ti.types.ndarray(dtype=Row, ndim=1),
    tile_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
    tiles_x: ti.i32, tiles_y: ti.i32,
    bg_r: ti.f32, bg_g: ti.f32, bg_b: ti.f32,
    final_T: ti.types.ndarray(dtype=ti.f32, ndim=2),
    last: ti.types.ndarray(dtype=ti.i32, ndim=2),
    grad_color_img: ti.types.ndarray(dtype=Vec3, ndim=2),
    grad_depth_img: ti.types.ndarray(dtype=ti.f32, ndim=2),
    state: ti.types.ndarray(dtype=State, ndim=2),  # scratch (H, W): T, S r g b, S_D
    grad_slot: ti.types.ndarray(dtype=Grad, ndim=1),  # out (slots,); every slot it covers is written
):
    H, W = final_T.shape[0], final_T.shape[1]
    for t in range(tiles_x * tiles_y):
        start = tile_start[t]
        x0 = (t % tiles_x) * BIN
        y0 = (t // tiles_x) * BIN
        max_last = 0
        for l in range(TILE_PIXELS):
            u = x0 + l % BIN
            v = y0 + l // BIN
            if u < W and v < H:
                T = final_T[v, u]
                state[v, u] = State(T, T * bg_r, T * bg_g, T * bg_b, 0.0)
                max_last = ti.max(max_last, last[v, u])
        x1 = ti.min(x0 + BIN, W)
        y1 = ti.min(y0 + BIN, H)
        jj = max_last - 1
        while jj >= 0:
            j = start + jj
            acc = ti.Vector.zero(ti.f32, NGRAD)
            p = packed[j]
            mx, my, ex, ey = p[0], p[1], p[11], p[12]
            if ex > 0:  # only the pixels of the box where alpha can reach 1/255 (see raster_forward.pack)
                # clamp in float before the cast: a Gaussian near the camera plane has a huge 2D mean
                bu0 = ti.cast(ti.min(ti.max(ti.ceil(mx - ex), x0), x1), ti.i32)
                bu1 = ti.cast(ti.min(ti.max(ti.floor(mx + ex) + 1.0, x0), x1), ti.i32)
                bv0 = ti.cast(ti.min(ti.max(ti.ceil(my - ey), y0), y1), ti.i32)
                bv1 = ti.cast(ti.min(ti.max(ti.floor(my + ey) + 1.0, y0), y1), ti.i32)
                for v in range(bv0, bv1):
                    for u in range(bu0, bu1):
                        if jj < last[v, u]:
                            st = state[v, u]
                            hit, T, S, SD, g = _slot_terms(p, u, v, st[0], ti.Vector([st[1], st[2], st[3]]), st[4],
                                                           grad_color_img[v, u], grad_depth_img[v, u])
                            if hit:
                                acc += g
                                state[v, u] = State(T, S[0], S[1], S[2], SD)
            grad_slot[j] = acc
            jj -= 1


@ti.kernel
def backward_pixels_kernel(
    packed: ti.types.ndarray(dtype=Row, ndim=1),
    tile_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
    tiles_x: ti.i32, tiles_y: ti.i32,
    bg_r: ti.f32, bg_g: ti.f32, bg_b: ti.f32,
    final_T: ti.types.ndarray(dtype=ti.f32, ndim=2),
    last: ti.types.ndarray(dtype=ti.i32, ndim=2),
    grad_color_img: ti.types.ndarray(dtype=Vec3, ndim=2),
    grad_depth_img: ti.types.ndarray(dtype=ti.f32, ndim=2),
    grad_slot: ti.types.ndarray(dtype=ti.f32, ndim=2),  # out (slots, 10), zeroed by the caller
):
    H, W = final_T.shape[0], final_T.shape[1]
    for k in range(tiles_x * tiles_y * TILE_PIXELS):
        t, u, v = tile_pixel(k, tiles_x)
        if u < W and v < H:
            start = tile_start[t]
            T = final_T[v, u]
            S = T * ti.Vector([bg_r, bg_g, bg_b])
            SD = 0.0
            gC = grad_color_img[v, u]
            gD = grad_depth_img[v, u]
            j = start + last[v, u] - 1
            while j >= start:
                hit, T, S, SD, g = _slot_terms(packed[j], u, v, T, S, SD, gC, gD)
                if hit:
                    for q in ti.static(range(NGRAD)):
                        ti.atomic_add(grad_slot[j, q], g[q])
                j -= 1


@ti.kernel
def reduce_kernel(n: ti.i32, offset_end: ti.types.ndarray(dtype=ti.i32, ndim=1),
                  pair_slot: ti.types.ndarray(dtype=ti.i32, ndim=1), grad_slot: ti.types.ndarray(dtype=Grad, ndim=1),
                  g_mean2d: ti.types.ndarray(dtype=ti.f32, ndim=2), g_conic: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  g_opacity: ti.types.ndarray(dtype=ti.f32, ndim=1), g_colors: ti.types.ndarray(dtype=ti.f32, ndim=2),
                  g_depth: ti.types.ndarray(dtype=ti.f32, ndim=1)):
    """Sum each Gaussian's slot rows (its pairs are contiguous: offset_end[i-1] .. offset_end[i])."""
    for i in range(n):
        begin = 0
        if i > 0:
            begin = offset_end[i - 1]
        acc = ti.Vector.zero(ti.f32, NGRAD)
        for p in range(begin, offset_end[i]):
            acc += grad_slot[pair_slot[p]]
        g_mean2d[i, 0] = acc[0]
        g_mean2d[i, 1] = acc[1]
        for q in ti.static(range(3)):
            g_conic[i, q] = acc[2 + q]
            g_colors[i, q] = acc[6 + q]
        g_opacity[i] = acc[5]
        g_depth[i] = acc[9]
