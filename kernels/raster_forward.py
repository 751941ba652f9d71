"""Stage 3 of the rasterizer: front-to-back alpha compositing over each pixel's bin list.

alpha = min(0.99, sigma exp(power)); a Gaussian with power > 0 or alpha < 1/255 is skipped; a pixel stops
(without adding the Gaussian) once T (1 - alpha) would fall below 1e-4. Outputs colour (+ T * background),
expected depth D = sum w_i z_i, the final transmittance T (alpha image = 1 - T), the number of list entries
up to and including the last contributor (where the backward replay starts), the median depth (the depth of
the Gaussian that takes T across MEDIAN_T; 0 where T stays above) with that Gaussian's list slot (-1; the
backward of the median depth adds to that slot) when ``ForwardSpec.median``, and optionally an F-channel feature
image. With ``affine`` (RasterConfig.splat_depth = "affine") a Gaussian's depth at a pixel is z + g . d (d the
pixel's offset from its 2D mean, g its depth slope from the projection) instead of its centre's z: compiled
in only then, so the centre depth's kernels are unchanged. ``forward_kernel(ForwardSpec)`` compiles (and
caches) one kernel per schedule, median, splat depth and background. No shared memory or block sync, so
every backend runs both schedules: ``pixels`` (one thread per pixel: GPUs; ``raster_forward_kernel`` in
kernel profiles) and ``rows`` (one thread per pixel row of a bin, its pixels as vector lanes, branch-free:
CPUs; ``raster_forward_rows_kernel``).

Speed on a CPU comes from layout, not from intrinsics: ``pack_kernel`` copies what compositing reads into
one row per list slot (in bin order, so the pixels of a bin stream the same rows), pixels are visited bin by
bin, and the rows kernel keeps a bin row in SIMD registers.
"""
import dataclasses
import functools
from typing import Tuple

import taichi as ti

from .constants import ALPHA_MAX, ALPHA_MIN, BIN, MEDIAN_T, T_MIN

PACK = 15  # mx, my, a, b, c, sigma, r, g, b, z, log(1/(255 sigma)), half extents ex, ey of alpha >= 1/255,
#           depth slope gx, gy
TILE_PIXELS = BIN * BIN  # pixels of one list bin
# A row is one vector element: the CPU backend addresses it once, instead of once per number (a scalar
# ndarray access reloads the array's address after any store); a few per cent on `bench raster`.
Row = ti.types.vector(PACK, ti.f32)


@ti.kernel
def pack_gauss_kernel(n: ti.i32, mean2d: ti.types.ndarray(dtype=ti.f32, ndim=2),
                      conic: ti.types.ndarray(dtype=ti.f32, ndim=2), depth: ti.types.ndarray(dtype=ti.f32, ndim=1),
                      opacity_logits: ti.types.ndarray(dtype=ti.f32, ndim=1),
                      colors: ti.types.ndarray(dtype=ti.f32, ndim=2), slope: ti.types.ndarray(dtype=ti.f32, ndim=2),
                      rows: ti.types.ndarray(dtype=Row, ndim=1)):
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
                      ex, ey, slope[g, 0], slope[g, 1])


@ti.kernel
def pack_kernel(n_slots: ti.i32, gauss_ids: ti.types.ndarray(dtype=ti.i32, ndim=1),
                rows: ti.types.ndarray(dtype=Row, ndim=1), packed: ti.types.ndarray(dtype=Row, ndim=1)):
    """Slot s gets its Gaussian's row, so compositing streams the rows of a bin in list order."""
    for s in range(n_slots):
        packed[s] = rows[gauss_ids[s]]


@ti.func
def exp_neg(x):
    """exp(x) for x <= 0 (clamped to [-80, 0]), inline and branch-free: 2^k p(r) with k = round(x / ln 2),
    |r| <= ln 2 / 2 and p the degree-7 Taylor polynomial (relative error < 2e-8, under float32 rounding).
    Every compositing kernel, forward and backward, takes alpha from this one function, so they agree on
    which slots pass the thresholds; unlike a libm call it vectorises across the lanes of a bin row."""
    y = ti.min(ti.max(x, -80.0), 0.0)
    k = ti.cast(y * 1.4426950408889634 - 0.5, ti.i32)  # truncation toward zero rounds y / ln 2 (y <= 0)
    r = y - ti.cast(k, ti.f32) * 0.6931471805599453
    q = 1.0 + r * (1.0 + r * (1.0 / 2.0 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (
        1.0 / 720.0 + r * (1.0 / 5040.0)))))))
    return q * ti.bit_cast((k + 127) << 23, ti.f32)


@ti.func
def gaussian_power(a_dx_dx, b_dx, c, dy):
    """The exponent -1/2 d^T Q d (Q the conic [[a, b], [b, c]], d = (dx, dy)) from its x-only parts
    a dx dx and b dx, which the per-bin backward computes once per bin row. Every compositing kernel, forward
    and backward, evaluates power through this one expression, in this order: an algebraically equal
    rearrangement rounds differently, and a pair within an ulp of alpha = 1/255 then counts in the forward
    and not in the backward (seen on 1 random room in 30: a 0.3 % error in one Gaussian's gradient)."""
    return -0.5 * (a_dx_dx + c * dy * dy) - b_dx * dy


@ti.func
def lanes(x):
    """A BIN-wide vector of x, one lane per pixel of a bin row (the rows schedules' registers)."""
    return ti.Vector([x] * BIN)


@ti.func
def slot_at(p, u, v):
    """(alpha, dx, dy) of the slot whose packed row is p at pixel (u, v), d = (dx, dy) the pixel's offset
    from the slot's 2D mean: alpha = min(0.99, sigma exp(power)), and 0 where the slot does not count there
    (power > 0, power below the row's alpha >= 1/255 limit, or alpha < 1/255). The test of every per-pixel
    walk of a list (the pixels forward, the surface depth), so they count the same slots."""
    dx = u - p[0]
    dy = v - p[1]
    alpha = 0.0
    power = gaussian_power(p[2] * dx * dx, p[3] * dx, p[4], dy)
    if power <= 0.0 and power >= p[10]:
        a = ti.min(ALPHA_MAX, p[5] * exp_neg(power))
        if a >= ALPHA_MIN:
            alpha = a
    return alpha, dx, dy


@ti.func
def slot_depth(p, dx, dy, affine: ti.template()):
    """The slot's depth at offset (dx, dy): its centre's z, or with ``affine`` z + g . d."""
    z = p[9]
    if ti.static(affine):
        z += p[13] * dx + p[14] * dy
    return z


@ti.func
def tile_pixel(k, tiles_x):
    """k-th pixel in tile-major order -> (tile, u, v)."""
    t = k // TILE_PIXELS
    l = k % TILE_PIXELS
    return t, (t % tiles_x) * BIN + l % BIN, (t // tiles_x) * BIN + l // BIN


@dataclasses.dataclass(frozen=True)
class ForwardSpec:
    """What one compiled forward kernel is specialised on (``forward_kernel`` builds and caches one per spec):
    the schedule, whether the median depth is compiled in (it costs the CPU forward about a fifth), the splat
    depth (``affine``: z + g . d at each pixel, the slope in packed[13:15]) and the background colour."""

    schedule: str = "rows"  # "rows" (CPUs) or "pixels" (GPUs)
    median: bool = False
    affine: bool = False
    background: Tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if self.schedule not in FORWARD_SCHEDULES:
            raise ValueError(f"ForwardSpec.schedule must be one of {FORWARD_SCHEDULES}, got {self.schedule!r}")


FORWARD_SCHEDULES = ("rows", "pixels")


@functools.lru_cache(maxsize=None)
def forward_kernel(spec: ForwardSpec):
    """The compositing kernel for ``spec``, named ``raster_forward_rows_kernel`` (rows) or
    ``raster_forward_kernel`` (pixels) in kernel profiles. Its arguments are the arrays alone; the image
    size and the bin grid come from ``out_depth``'s shape, everything else from ``spec``.

    The rows schedule is the pixels schedule's compositing with one thread per pixel row of a bin: its BIN
    pixels are the lanes of vectors, and each slot is tested against all of them at once, without branches.

    A lane whose slot misses, or whose pixel has stopped, composites alpha = 0, which leaves T, C and D as
    they were, so every pixel takes the per-pixel kernel's steps: the same slots, `last` identical, colours
    within float rounding (~2e-7), as under Taichi's fast math the compiler may fuse and reassociate the same
    expressions differently in the two kernels. That rounding can also tip a decision that sits within an
    ulp of a threshold (alpha = 1/255, or the T >= 1e-4 stop): one pixel in 7,777 of a CI run composited
    two slots fewer here than in the per-pixel kernel (tests/test_raster.py::test_forward_schedules_agree
    checks that every such pixel is a tie). Written this way LLVM
    keeps the row in SIMD registers; the per-pixel kernel spends most of its time in mispredicted hit/miss
    branches (a third of the slots a pixel walks hit it). The row walks its list until every lane has stopped,
    skipping with one scalar test the slots whose alpha >= 1/255 box misses the row (about a quarter of them
    on the benchmark room; its pixels would all have failed the alpha test).
    `onlinepg-ti bench raster --forward rows pixels` times the two side by side.
    """
    with_median, affine = spec.median, spec.affine
    bg_r, bg_g, bg_b = (float(c) for c in spec.background)
    rows_schedule = spec.schedule == "rows"

    def composite(
        packed: ti.types.ndarray(dtype=Row, ndim=1),
        gauss_ids: ti.types.ndarray(dtype=ti.i32, ndim=1),
        features: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (N, F); F = 0 renders none
        n_feat: ti.i32,
        tile_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
        tile_count: ti.types.ndarray(dtype=ti.i32, ndim=1),
        out_color: ti.types.ndarray(dtype=ti.f32, ndim=3),  # (H, W, 3)
        out_depth: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (H, W)
        out_T: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (H, W)
        out_last: ti.types.ndarray(dtype=ti.i32, ndim=2),  # (H, W)
        out_feat: ti.types.ndarray(dtype=ti.f32, ndim=3),  # (H, W, F)
        out_median: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (H, W) if spec.median
        out_median_slot: ti.types.ndarray(dtype=ti.i32, ndim=2),  # (H, W) if spec.median
    ):
        H, W = out_depth.shape[0], out_depth.shape[1]
        tiles_x, tiles_y = (W + BIN - 1) // BIN, (H + BIN - 1) // BIN
        if ti.static(rows_schedule):
            for k in range(tiles_x * tiles_y * BIN):
                t = k // BIN
                v = (t // tiles_x) * BIN + k % BIN
                x0 = (t % tiles_x) * BIN
                if v < H:
                    start = tile_start[t]
                    end = start + tile_count[t]
                    T = lanes(1.0)
                    R, G, B, D = lanes(0.0), lanes(0.0), lanes(0.0), lanes(0.0)  # colour and depth sums
                    last, med, med_slot = lanes(0), lanes(0.0), lanes(-1)
                    live = lanes(0)  # 1 while the lane's pixel is in the image and has not stopped
                    ux = lanes(0.0)
                    for q in ti.static(range(BIN)):
                        live[q] = ti.select(x0 + q < W, 1, 0)
                        ux[q] = ti.cast(x0 + q, ti.f32)
                        if x0 + q < W:
                            for f in range(n_feat):
                                out_feat[v, x0 + q, f] = 0.0
                    n_live = live.sum()
                    fv = ti.cast(v, ti.f32)
                    j = start
                    while j < end and n_live > 0:
                        p = packed[j]
                        dy = fv - p[1]
                        if ti.abs(dy) > p[12]:  # the row is outside the slot's alpha >= 1/255 box (or it has none)
                            j += 1
                            continue
                        dx = ux - p[0]
                        power = gaussian_power(p[2] * dx * dx, p[3] * dx, p[4], dy)
                        zl = lanes(p[9])  # the slot's depth at each lane's pixel
                        if ti.static(affine):
                            zl = p[9] + p[13] * dx + p[14] * dy
                        wv = lanes(0.0)
                        for q in ti.static(range(BIN)):
                            a = ti.min(ALPHA_MAX, p[5] * exp_neg(power[q]))
                            hit = (live[q] != 0) & (power[q] <= 0.0) & (power[q] >= p[10]) & (a >= ALPHA_MIN)
                            test_T = T[q] * (1.0 - a)
                            stop = hit & (test_T < T_MIN)
                            comp = hit & (test_T >= T_MIN)
                            w = ti.select(comp, a * T[q], 0.0)
                            wv[q] = w
                            R[q] += w * p[6]
                            G[q] += w * p[7]
                            B[q] += w * p[8]
                            D[q] += w * zl[q]
                            if ti.static(with_median):
                                cross = comp & (T[q] > MEDIAN_T) & (test_T <= MEDIAN_T)
                                med[q] = ti.select(cross, zl[q], med[q])
                                med_slot[q] = ti.select(cross, j, med_slot[q])
                            T[q] = ti.select(comp, test_T, T[q])
                            last[q] = ti.select(comp, j - start + 1, last[q])
                            live[q] = ti.select(stop, 0, live[q])
                        if n_feat > 0:
                            g = gauss_ids[j]
                            for q in ti.static(range(BIN)):
                                if wv[q] > 0.0:  # composited at lane q (w = alpha T > 0 exactly then)
                                    for f in range(n_feat):
                                        out_feat[v, x0 + q, f] += wv[q] * features[g, f]
                        n_live = live.sum()
                        j += 1
                    for q in ti.static(range(BIN)):
                        if x0 + q < W:
                            u = x0 + q
                            out_color[v, u, 0] = R[q] + T[q] * bg_r
                            out_color[v, u, 1] = G[q] + T[q] * bg_g
                            out_color[v, u, 2] = B[q] + T[q] * bg_b
                            out_depth[v, u] = D[q]
                            out_T[v, u] = T[q]
                            out_last[v, u] = last[q]
                            if ti.static(with_median):
                                out_median[v, u] = med[q]
                                out_median_slot[v, u] = med_slot[q]
        else:
            for k in range(tiles_x * tiles_y * TILE_PIXELS):
                t, u, v = tile_pixel(k, tiles_x)
                if u < W and v < H:
                    start = tile_start[t]
                    end = start + tile_count[t]
                    T = 1.0
                    C = ti.Vector([0.0, 0.0, 0.0])
                    D = 0.0
                    last = 0
                    med = 0.0
                    med_slot = -1
                    for f in range(n_feat):
                        out_feat[v, u, f] = 0.0
                    j = start
                    while j < end:
                        p = packed[j]
                        alpha, dx, dy = slot_at(p, u, v)
                        if alpha > 0.0:
                            test_T = T * (1.0 - alpha)
                            if test_T < T_MIN:
                                break
                            w = alpha * T
                            z = slot_depth(p, dx, dy, affine)
                            if ti.static(with_median):
                                if T > MEDIAN_T and test_T <= MEDIAN_T:
                                    med = z
                                    med_slot = j
                            C += w * ti.Vector([p[6], p[7], p[8]])
                            D += w * z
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
                    if ti.static(with_median):
                        out_median[v, u] = med
                        out_median_slot[v, u] = med_slot

    composite.__name__ = composite.__qualname__ = ("raster_forward_rows_kernel" if rows_schedule
                                                   else "raster_forward_kernel")
    return ti.kernel(composite)

