"""Stage 3 of the rasterizer: per-pixel front-to-back alpha compositing over the pixel's tile list.

alpha = min(0.99, sigma exp(power)); a Gaussian with power > 0 or alpha < 1/255 is skipped; a pixel stops
(without adding the Gaussian) once T (1 - alpha) would fall below 1e-4. Outputs colour (+ T * background),
expected depth D = sum w_i z_i, the final transmittance T (alpha image = 1 - T), the number of list entries
up to and including the last contributor (where the backward replay starts), and optionally an F-channel
feature image. One thread per pixel, no shared memory or block sync, so every backend runs it.

Speed on a CPU comes from layout, not from intrinsics: ``pack_kernel`` copies what compositing reads into
one row per list slot (in tile order, so the 256 pixels of a tile stream the same rows), pixels are visited
tile by tile, and ``power`` is compared with log(1 / (255 sigma)) before any exp.
"""
import taichi as ti

from onlinepg_ti.reference.raster import ALPHA_MAX, ALPHA_MIN, BIN, T_MIN

PACK = 13  # mx, my, a, b, c, sigma, r, g, b, z, log(1/(255 sigma)), half extents ex, ey of alpha >= 1/255
TILE_PIXELS = BIN * BIN  # pixels of one list bin
# A row is one vector element: the CPU backend addresses it once, instead of once per number (a scalar
# ndarray access reloads the array's address after any store); a few per cent on `bench raster`.
Row = ti.types.vector(PACK, ti.f32)


@ti.kernel
def pack_gauss_kernel(n: ti.i32, mean2d: ti.types.ndarray(dtype=ti.f32, ndim=2),
                      conic: ti.types.ndarray(dtype=ti.f32, ndim=2), depth: ti.types.ndarray(dtype=ti.f32, ndim=1),
                      opacity_logits: ti.types.ndarray(dtype=ti.f32, ndim=1),
                      colors: ti.types.ndarray(dtype=ti.f32, ndim=2), rows: ti.types.ndarray(dtype=Row, ndim=1)):
    """One row of PACK numbers per Gaussian (the exp, log and sqrt once per Gaussian, not once per slot)."""
    for g in range(n):
        op = 1.0 / (1.0 + ti.exp(-opacity_logits[g]))
        thr = ti.log(ALPHA_MIN / op)  # alpha < 1/255 whenever power < thr
        # Bounding box of the ellipse power >= thr (d^T Q d <= -2 thr): |dx| <= sqrt(-2 thr Sigma'_xx), +1 px
        # for rounding. Every pixel outside it has alpha < 1/255; the per-bin backward visits only the box.
        a, b, c = conic[g, 0], conic[g, 1], conic[g, 2]
        det = a * c - b * b
        ex = -1.0
        ey = -1.0
        if thr < 0 and det > 0:
            ex = ti.sqrt(-2.0 * thr * c / det) + 1.0
            ey = ti.sqrt(-2.0 * thr * a / det) + 1.0
        rows[g] = Row(mean2d[g, 0], mean2d[g, 1], a, b, c, op, colors[g, 0], colors[g, 1], colors[g, 2], depth[g], thr,
                      ex, ey)


@ti.kernel
def pack_kernel(n_slots: ti.i32, gauss_ids: ti.types.ndarray(dtype=ti.i32, ndim=1),
                rows: ti.types.ndarray(dtype=Row, ndim=1), packed: ti.types.ndarray(dtype=Row, ndim=1)):
    """Slot s gets its Gaussian's row, so compositing streams the rows of a bin in list order."""
    for s in range(n_slots):
        packed[s] = rows[gauss_ids[s]]


@ti.func
def tile_pixel(k, tiles_x):
    """k-th pixel in tile-major order -> (tile, u, v)."""
    t = k // TILE_PIXELS
    l = k % TILE_PIXELS
    return t, (t % tiles_x) * BIN + l % BIN, (t // tiles_x) * BIN + l // BIN


@ti.kernel
def raster_forward_kernel(
    packed: ti.types.ndarray(dtype=Row, ndim=1),
    gauss_ids: ti.types.ndarray(dtype=ti.i32, ndim=1),
    features: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (N, F); F = 0 renders none
    n_feat: ti.i32,
    tile_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
    tile_count: ti.types.ndarray(dtype=ti.i32, ndim=1),
    tiles_x: ti.i32, tiles_y: ti.i32,
    bg_r: ti.f32, bg_g: ti.f32, bg_b: ti.f32,
    out_color: ti.types.ndarray(dtype=ti.f32, ndim=3),  # (H, W, 3)
    out_depth: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (H, W)
    out_T: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (H, W)
    out_last: ti.types.ndarray(dtype=ti.i32, ndim=2),  # (H, W)
    out_feat: ti.types.ndarray(dtype=ti.f32, ndim=3),  # (H, W, F)
):
    H, W = out_depth.shape[0], out_depth.shape[1]
    for k in range(tiles_x * tiles_y * TILE_PIXELS):
        t, u, v = tile_pixel(k, tiles_x)
        if u < W and v < H:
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
                p = packed[j]
                dx = u - p[0]
                dy = v - p[1]
                power = -0.5 * (p[2] * dx * dx + p[4] * dy * dy) - p[3] * dx * dy
                if power <= 0.0 and power >= p[10]:
                    alpha = ti.min(ALPHA_MAX, p[5] * ti.exp(power))
                    if alpha >= ALPHA_MIN:
                        test_T = T * (1.0 - alpha)
                        if test_T < T_MIN:
                            break
                        w = alpha * T
                        C += w * ti.Vector([p[6], p[7], p[8]])
                        D += w * p[9]
                        if n_feat > 0:
                            g = gauss_ids[j]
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
