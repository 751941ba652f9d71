"""Stage 4 of the rasterizer: manual backward of the compositing, back to front (no ``ti.ad``).

Each pixel replays its tile list from its last contributor down to the first, recovering the transmittance
before each Gaussian as T_i = T_(i+1) / (1 - alpha_i) from the final T. With S the colour (and depth) already
composited behind Gaussian i, including T_final * background:

    dL/dc_i     = alpha_i T_i dL/dC                  dL/dz_i = alpha_i T_i dL/dD
    dL/dalpha_i = sum_k dL/dC_k (T_i c_ik - S_k / (1 - alpha_i))  (+ the same with z_i and S_D for depth)
                  + dL/dA T_final / (1 - alpha_i)               (the silhouette A = 1 - T_final)

and alpha = sigma exp(power) (when not clamped at 0.99) carries dL/dalpha to the opacity logit (through the
sigmoid), the 2D mean and the conic. With splat_depth = "affine" (``affine``, compiled in only then) z_i is
the Gaussian's depth at the pixel, z + g . d, and its slope g gets dL/dg = sum over pixels of dL/dz_i d (the
z + g . d term's pull on the 2D mean, -g dL/dz, is added by ``project_backward``). Gradients go to one row
per list *slot* (``grad_slot``, 12 numbers: mean2d x y, conic a b c, logit, colour r g b, z, slope x y; the
last two stay 0 for the centre depth); ``reduce_kernel`` then sums each Gaussian's slots, so no
gradient is added with a global per-Gaussian atomic. ``backward_kernel(BackwardSpec)`` compiles (and caches)
one kernel per schedule, splat depth and background; three schedules fill ``grad_slot`` (RasterConfig.schedule),
named in kernel profiles as:
  - ``backward_rows_kernel`` (CPUs): one thread per bin walks the list once, back to front, and replays the
    bin rows of each Gaussian's alpha >= 1/255 box with the row's pixels as vector lanes, branch-free; no
    atomics, so the result is deterministic.
  - ``backward_tiles_kernel``: the same walk pixel by pixel with branches (its scalar cross-check).
  - ``backward_pixels_kernel`` (GPUs): one thread per pixel, float atomics into the slot rows (contention
    only among the pixels of one tile).
The median depth (``raster_forward``) is the depth of one slot per pixel, so its backward is a separate pass,
``median_backward_kernel``: dL/dz of the pixel's median slot += dL/dmedian (its alpha, where T crosses, gets
nothing: the median is piecewise constant in everything but that depth; with ``affine`` its slope gets
dL/dmedian d).
"""
import dataclasses
import functools
from typing import Tuple

import numpy as np
import taichi as ti

from .constants import ALPHA_MAX, ALPHA_MIN, BIN

from .raster_forward import TILE_PIXELS, Row, exp_neg, gaussian_power, lanes, tile_pixel

NGRAD = 12
NGRAD_CENTRE = 10  # the columns a centre-depth render fills (the slope's two stay 0)
# vector elements, addressed once each (see raster_forward.Row)
Grad = ti.types.vector(NGRAD, ti.f32)
Vec3 = ti.types.vector(3, ti.f32)


@ti.func
def _slot_terms(p, u, v, T, S, SD, gC, gD, gAT, affine: ti.template()):
    """Replay the slot whose packed row is p at pixel (u, v): returns (hit, T before it, S, SD, grads[12]) with
    S, SD updated; gAT = dL/dA x T_final, the pixel's silhouette term (constant over its replay)."""
    g = ti.Vector.zero(ti.f32, NGRAD)
    hit = False
    dx = u - p[0]
    dy = v - p[1]
    a, b, c = p[2], p[3], p[4]
    power = gaussian_power(a * dx * dx, b * dx, c, dy)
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
            if ti.static(affine):
                z += p[13] * dx + p[14] * dy
                g[10] = w * gD * dx
                g[11] = w * gD * dy
            inv = 1.0 / (1.0 - alpha)
            d_alpha = (gC * (T * col - S * inv)).sum() + gD * (T * z - SD * inv) + gAT * inv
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


@ti.func
def _state(rows: ti.template(), row, q):
    """The tiles schedule's replay state of the pixel at lane q of bin row ``row``: T, S (r g b), S_D, kept
    in the first 5 of the row's NROW scratch lanes (the rows schedule's layout)."""
    return rows[row, 0][q], ti.Vector([rows[row, 1][q], rows[row, 2][q], rows[row, 3][q]]), rows[row, 4][q]


@ti.func
def _set_state(rows: ti.template(), row, q, T, S, SD):
    """Store ``_state``'s numbers."""
    rows[row, 0][q] = T
    for k in ti.static(range(3)):
        rows[row, 1 + k][q] = S[k]
    rows[row, 4][q] = SD


@ti.func
def _alpha_box_in_bin(p, x0, x1, y0, y1):
    """The pixel box [u0, u1) x [v0, v1) of slot row p's alpha >= 1/255 box (see raster_forward.pack) clipped
    to the bin [x0, x1) x [y0, y1); clamped in float before the cast, since a Gaussian near the camera plane
    has a huge 2D mean."""
    mx, my, ex, ey = p[0], p[1], p[11], p[12]
    u0 = ti.cast(ti.min(ti.max(ti.ceil(mx - ex), x0), x1), ti.i32)
    u1 = ti.cast(ti.min(ti.max(ti.floor(mx + ex) + 1.0, x0), x1), ti.i32)
    v0 = ti.cast(ti.min(ti.max(ti.ceil(my - ey), y0), y1), ti.i32)
    v1 = ti.cast(ti.min(ti.max(ti.floor(my + ey) + 1.0, y0), y1), ti.i32)
    return u0, u1, v0, v1


@ti.func
def _zero_unreached(t, n_tiles, begin, tile_start: ti.template(), grad_slot: ti.template()):
    """Zero bin t's slots behind every pixel's last contributor (begin .. the next bin's start).

    The per-bin kernels write grad_slot and never read it, and a Vulkan launch uploads a numpy array only if
    the kernel reads it: a slot left unwritten comes back holding whatever the device buffer held before
    (seen: another kernel's sort keys), not the caller's zeros. So these kernels write every slot."""
    end = grad_slot.shape[0]
    if t + 1 < n_tiles:
        end = tile_start[t + 1]
    for j in range(begin, end):
        grad_slot[j] = ti.Vector.zero(ti.f32, NGRAD)


Lane = ti.types.vector(BIN, ti.f32)  # one number for each pixel of a bin row
# per bin row: T and X = dL/dC . S + dL/dD S_D (the replay state), dL/dC r g b, dL/dD, last (read-only)
NROW = 7


@dataclasses.dataclass(frozen=True)
class BackwardSpec:
    """What one compiled backward kernel is specialised on (``backward_kernel`` builds and caches one per spec):
    the schedule, the splat depth (``affine``, raster_forward's) and the background colour the forward used."""

    schedule: str = "rows"  # "rows" (CPUs), "tiles" (rows' scalar cross-check) or "pixels" (GPUs)
    affine: bool = False
    background: Tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if self.schedule not in BACKWARD_SCHEDULES:
            raise ValueError(f"BackwardSpec.schedule must be one of {BACKWARD_SCHEDULES}, got {self.schedule!r}")


BACKWARD_SCHEDULES = ("rows", "tiles", "pixels")


def backward_scratch(schedule: str, n_bins: int):
    """The scratch arrays a backward kernel of ``schedule`` takes over ``n_bins`` list bins: (rows, row_last,
    accs), each bin row's replay state, largest `last` and gradient sums (rows); the per-bin state of each
    pixel in the first 5 lanes of ``rows`` (tiles); one-element stand-ins (pixels, which needs none)."""
    n = n_bins if schedule != "pixels" else 1
    return (np.empty((n * BIN, NROW, BIN), np.float32), np.empty(n * BIN, np.int32),
            np.empty((n, NGRAD, BIN), np.float32))


@functools.lru_cache(maxsize=None)
def backward_kernel(spec: BackwardSpec):
    """The compositing backward for ``spec``, named ``backward_{schedule}_kernel`` in kernel profiles. Its
    arguments are the arrays alone (scratch from ``backward_scratch``); the image size and the bin grid come
    from ``final_T``'s shape, everything else from ``spec``. grad_slot: every slot is written by the per-bin
    schedules, added to with atomics by ``pixels`` (the caller zeroes it).

    The rows schedule is the tiles schedule's replay with each bin row's BIN pixels as vector lanes,
    branch-free (CPUs).

    One thread per bin walks its list back to front once; for each slot it visits the bin rows of the
    slot's alpha >= 1/255 box that still have a pixel at or before its last contributor, and replays all
    BIN pixels of such a row together. A lane that the slot does not
    reach (outside the ellipse, alpha < 1/255, or at or after the pixel's last contributor) replays alpha = 0,
    which leaves its state exactly as it was (T / 1, X + 0), and its gradient terms are selected away (a
    select, not a product, so a non-finite intermediate cannot leak). Since dL/dC and dL/dD are fixed per
    pixel, the four sums S, S_D enter dL/dalpha only as X = dL/dC . S + dL/dD S_D, so a pixel replays two
    numbers, not five: dL/dalpha_i = T_i (dL/dC . c_i + dL/dD z_i) - X / (1 - alpha_i). The silhouette's
    term dL/dA T_final / (1 - alpha_i) has X's form with a constant numerator, so X simply starts at
    T_final (dL/dC . background - dL/dA). State, inputs and the slot's gradient sums live in BIN-wide
    vector scratch rows (written as whole vectors, which LLVM's vectoriser turns into SIMD code;
    register-carried vector sums were left half scalar). Same slots and terms as the per-pixel kernels; only
    the summation order differs.
    """
    affine = spec.affine
    bg_r, bg_g, bg_b = (float(c) for c in spec.background)
    schedule = spec.schedule

    def backward(
        packed: ti.types.ndarray(dtype=Row, ndim=1),
        tile_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
        final_T: ti.types.ndarray(dtype=ti.f32, ndim=2),
        last: ti.types.ndarray(dtype=ti.i32, ndim=2),
        grad_color_img: ti.types.ndarray(dtype=Vec3, ndim=2),
        grad_depth_img: ti.types.ndarray(dtype=ti.f32, ndim=2),
        grad_alpha_img: ti.types.ndarray(dtype=ti.f32, ndim=2),
        rows: ti.types.ndarray(dtype=Lane, ndim=2),  # scratch (bins * BIN, NROW)
        row_last: ti.types.ndarray(dtype=ti.i32, ndim=1),  # scratch (bins * BIN,): a bin row's largest `last`
        accs: ti.types.ndarray(dtype=Lane, ndim=2),  # scratch (bins, NGRAD)
        grad_slot: ti.types.ndarray(dtype=Grad, ndim=1),  # out (slots,)
    ):
        H, W = final_T.shape[0], final_T.shape[1]
        tiles_x, tiles_y = (W + BIN - 1) // BIN, (H + BIN - 1) // BIN
        if ti.static(schedule == "rows"):
            for t in range(tiles_x * tiles_y):
                start = tile_start[t]
                x0 = (t % tiles_x) * BIN
                y0 = (t // tiles_x) * BIN
                ux = lanes(0.0)
                for q in ti.static(range(BIN)):
                    ux[q] = ti.cast(x0 + q, ti.f32)
                max_last = 0
                for r in range(BIN):
                    v = y0 + r
                    T = lanes(0.0)
                    gr, gg, gb, gd, ga = lanes(0.0), lanes(0.0), lanes(0.0), lanes(0.0), lanes(0.0)  # dL/dC, D, A
                    lst = lanes(0.0)  # exact in float below 2^24 list entries
                    r_last = 0
                    if v < H:
                        for q in ti.static(range(BIN)):
                            if x0 + q < W:
                                T[q] = final_T[v, x0 + q]
                                gc = grad_color_img[v, x0 + q]
                                gr[q], gg[q], gb[q] = gc[0], gc[1], gc[2]
                                gd[q] = grad_depth_img[v, x0 + q]
                                ga[q] = grad_alpha_img[v, x0 + q]
                                lst[q] = ti.cast(last[v, x0 + q], ti.f32)
                                r_last = ti.max(r_last, last[v, x0 + q])
                    max_last = ti.max(max_last, r_last)
                    row = t * BIN + r
                    row_last[row] = r_last
                    rows[row, 0] = T
                    # S starts as T_final * background, S_D as 0; the silhouette's dL/dA T_final / (1 - alpha_i) is the
                    # same shape as X's term, so it enters X's start with a minus sign and is carried along unchanged
                    rows[row, 1] = T * (gr * bg_r + gg * bg_g + gb * bg_b - ga)
                    rows[row, 2] = gr
                    rows[row, 3] = gg
                    rows[row, 4] = gb
                    rows[row, 5] = gd
                    rows[row, 6] = lst
                x1 = ti.min(x0 + BIN, W)
                y1 = ti.min(y0 + BIN, H)
                jj = max_last - 1
                while jj >= 0:
                    j = start + jj
                    p = packed[j]
                    mx, my = p[0], p[1]
                    acc = ti.Vector.zero(ti.f32, NGRAD)
                    bu0, bu1, bv0, bv1 = _alpha_box_in_bin(p, x0, x1, y0, y1)
                    if p[11] > 0 and bu0 < bu1:  # the box meets the bin (so |dx| stays bounded in the lanes)
                        a, b, c, op, thr = p[2], p[3], p[4], p[5], p[10]
                        cr, cg, cb, z = p[6], p[7], p[8], p[9]
                        dop = op * (1.0 - op)  # d sigma / d logit
                        fj = ti.cast(jj, ti.f32)
                        dx = ux - mx
                        adx = a * dx  # the row-invariant parts of power and of its derivatives
                        adx2 = adx * dx
                        bdx = b * dx
                        dx2 = dx * dx
                        for k in ti.static(range(NGRAD if affine else NGRAD_CENTRE)):
                            accs[t, k] = lanes(0.0)
                        for v in range(bv0, bv1):
                            row = t * BIN + v - y0
                            if jj >= row_last[row]:  # every pixel of the row stopped before this slot
                                continue
                            T, X, gr, gg, gb, gd, lst = (rows[row, 0], rows[row, 1], rows[row, 2], rows[row, 3],
                                                         rows[row, 4], rows[row, 5], rows[row, 6])
                            dy = ti.cast(v, ti.f32) - my
                            power = gaussian_power(adx2, bdx, c, dy)  # the forward's rounding, bit for bit
                            zl = lanes(z)  # the slot's depth at each lane's pixel
                            if ti.static(affine):
                                zl = z + p[13] * dx + p[14] * dy
                            cdot = gr * cr + gg * cg + gb * cb + gd * zl
                            d_power = lanes(0.0)
                            g_op = lanes(0.0)
                            w = lanes(0.0)
                            for q in ti.static(range(BIN)):
                                G = exp_neg(power[q])
                                opG = op * G
                                al = ti.min(ALPHA_MAX, opG)
                                act = (fj < lst[q]) & (power[q] <= 0.0) & (power[q] >= thr) & (al >= ALPHA_MIN)
                                al = ti.select(act, al, 0.0)
                                inv = 1.0 / (1.0 - al)
                                Tq = T[q] * inv  # transmittance in front of this Gaussian
                                d_alpha = ti.select(act & (opG < ALPHA_MAX), Tq * cdot[q] - X[q] * inv, 0.0)
                                d_power[q] = d_alpha * al
                                g_op[q] = d_alpha * G
                                w[q] = al * Tq
                                T[q] = Tq
                            accs[t, 0] += d_power * (adx + b * dy)
                            accs[t, 1] += d_power * (c * dy + bdx)
                            accs[t, 2] += d_power * dx2
                            accs[t, 3] += d_power * (dx * dy)
                            accs[t, 4] += d_power * (dy * dy)
                            accs[t, 5] += g_op
                            accs[t, 6] += w * gr
                            accs[t, 7] += w * gg
                            accs[t, 8] += w * gb
                            accs[t, 9] += w * gd
                            if ti.static(affine):
                                accs[t, 10] += w * gd * dx
                                accs[t, 11] += w * gd * dy
                            rows[row, 0] = T
                            rows[row, 1] = X + w * cdot
                        acc = ti.Vector([accs[t, 0].sum(), accs[t, 1].sum(), -0.5 * accs[t, 2].sum(),
                                         -accs[t, 3].sum(), -0.5 * accs[t, 4].sum(), dop * accs[t, 5].sum(),
                                         accs[t, 6].sum(), accs[t, 7].sum(), accs[t, 8].sum(), accs[t, 9].sum(),
                                         0.0, 0.0])
                        if ti.static(affine):
                            acc[10] = accs[t, 10].sum()
                            acc[11] = accs[t, 11].sum()
                    grad_slot[j] = acc
                    jj -= 1
                _zero_unreached(t, tiles_x * tiles_y, start + max_last, tile_start, grad_slot)
        elif ti.static(schedule == "tiles"):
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
                        _set_state(rows, t * BIN + l // BIN, l % BIN, T, T * ti.Vector([bg_r, bg_g, bg_b]), 0.0)
                        max_last = ti.max(max_last, last[v, u])
                x1 = ti.min(x0 + BIN, W)
                y1 = ti.min(y0 + BIN, H)
                jj = max_last - 1
                while jj >= 0:
                    j = start + jj
                    acc = ti.Vector.zero(ti.f32, NGRAD)
                    p = packed[j]
                    if p[11] > 0:  # only the pixels of the box where alpha can reach 1/255
                        bu0, bu1, bv0, bv1 = _alpha_box_in_bin(p, x0, x1, y0, y1)
                        for v in range(bv0, bv1):
                            for u in range(bu0, bu1):
                                if jj < last[v, u]:
                                    row, q = t * BIN + v - y0, u - x0
                                    T, S, SD = _state(rows, row, q)
                                    hit, T, S, SD, g = _slot_terms(p, u, v, T, S, SD, grad_color_img[v, u],
                                                                   grad_depth_img[v, u],
                                                                   grad_alpha_img[v, u] * final_T[v, u], affine)
                                    if hit:
                                        acc += g
                                        _set_state(rows, row, q, T, S, SD)
                    grad_slot[j] = acc
                    jj -= 1
                _zero_unreached(t, tiles_x * tiles_y, start + max_last, tile_start, grad_slot)

        else:
            for k in range(tiles_x * tiles_y * TILE_PIXELS):
                t, u, v = tile_pixel(k, tiles_x)
                if u < W and v < H:
                    start = tile_start[t]
                    T = final_T[v, u]
                    S = T * ti.Vector([bg_r, bg_g, bg_b])
                    SD = 0.0
                    gC = grad_color_img[v, u]
                    gD = grad_depth_img[v, u]
                    gAT = grad_alpha_img[v, u] * T
                    j = start + last[v, u] - 1
                    while j >= start:
                        hit, T, S, SD, g = _slot_terms(packed[j], u, v, T, S, SD, gC, gD, gAT, affine)
                        if hit:
                            for q in ti.static(range(NGRAD if affine else NGRAD_CENTRE)):
                                ti.atomic_add(grad_slot[j][q], g[q])
                        j -= 1

    backward.__name__ = backward.__qualname__ = f"backward_{schedule}_kernel"
    return ti.kernel(backward)


@ti.kernel
def median_backward_kernel(median_slot: ti.types.ndarray(dtype=ti.i32, ndim=2),
                           grad_median: ti.types.ndarray(dtype=ti.f32, ndim=2),
                           packed: ti.types.ndarray(dtype=Row, ndim=1),
                           grad_slot: ti.types.ndarray(dtype=ti.f32, ndim=2), affine: ti.template()):
    """grad_slot[s, 9] (the slot's dL/dz) += dL/dmedian of every pixel whose median slot is s (-1: none), and
    with ``affine`` its slope's columns 10:12 += dL/dmedian d. Pixels of one bin can share a slot, hence the
    atomic."""
    for v, u in median_slot:
        s = median_slot[v, u]
        if s >= 0:
            gm = grad_median[v, u]
            ti.atomic_add(grad_slot[s, 9], gm)
            if ti.static(affine):
                p = packed[s]
                ti.atomic_add(grad_slot[s, 10], gm * (u - p[0]))
                ti.atomic_add(grad_slot[s, 11], gm * (v - p[1]))


@ti.kernel
def reduce_kernel(n: ti.i32, offset_end: ti.types.ndarray(dtype=ti.i32, ndim=1),
                  pair_slot: ti.types.ndarray(dtype=ti.i32, ndim=1), grad_slot: ti.types.ndarray(dtype=Grad, ndim=1),
                  g_screen: ti.types.ndarray(dtype=Grad, ndim=1)):
    """Sum each Gaussian's slot rows (its pairs are contiguous: offset_end[i-1] .. offset_end[i]) into its
    row of g_screen (N, NGRAD: mean2d x y, conic a b c, logit, colour r g b, z, slope x y), every row written."""
    for i in range(n):
        begin = 0
        if i > 0:
            begin = offset_end[i - 1]
        acc = ti.Vector.zero(ti.f32, NGRAD)
        for p in range(begin, offset_end[i]):
            acc += grad_slot[pair_slot[p]]
        g_screen[i] = acc
