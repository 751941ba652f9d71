"""Stage 2 of the rasterizer: bin (tile, Gaussian) pairs and order each tile's list by depth.

Nothing here is CUDA-only (no ``ti.simt``, no warp intrinsics, no radix sort library):
  1. ``pair_count_kernel``: per Gaussian, the number of tiles its rectangle covers (no atomics).
  1b. With ``RasterConfig.bin_cull = ellipse`` (the default), ``bin_cull_kernel`` then marks, per Gaussian, the
     bins of its rectangle its alpha >= 1/255 ellipse can reach (``bin_meets_ellipse``) and counts those;
     the kernels below take the marks (``ellipse``, a template flag) and skip the unmarked bins.
  2. Host: exclusive prefix sum over Gaussians -> each Gaussian's first pair slot; P = total pairs.
  3. ``pair_tiles_kernel``: one thread per Gaussian writes its (Gaussian, tile) pairs at its offset;
     ``tile_count_kernel``: one thread per pair counts it into its tile (an integer atomic in a flat loop).
  4. Host: exclusive prefix sum over tiles (a few hundred to a few thousand numbers) -> tile_start.
  5. ``fill_kernel``: one thread per pair claims a slot in its tile (atomic increment) and writes the
     Gaussian index and depth there, in whatever order the atomics gave.
  6. ``sort_tiles_kernel``: one thread per tile heap-sorts its own segment by (depth, pair index): O(n log n),
     in place, no scratch memory, deterministic because pair indices enumerate Gaussians in order.
  7. ``finish_kernel``: slots get their Gaussian; pairs learn their slot (for the atomic-free reduction of
     per-slot gradients in the backward).
On the CPU a cheaper scheme replaces steps 3-7 (``RasterConfig.sort = ordered``, the CPU default):
  3'. ``bin_count_kernel``: per Gaussian, add 1 to each bin of its rectangle (integer atomics).
  4'. Host: prefix sum over bins -> tile_start; a stable argsort of the visible Gaussians by depth.
  5'. ``fill_ordered_kernel``: one serial pass over the Gaussians in depth order appends each to its bins'
      lists, so every list comes out sorted by (depth, Gaussian index) with no sort at all, and each pair
      learns its slot. The same lists and slots as steps 3-7, bit for bit; serial, so only for CPUs.
Every integer atomic of the portable scheme sits in a flat loop over pairs: on Vulkan (lavapipe, Taichi 1.7.4) integer atomics
inside a loop with data-dependent bounds lose increments (tests/test_raster.py::test_binning_vs_numpy).
Cost: two host prefix sums (N and tiles numbers), O(P) stores, O(P) atomics, and
sum over tiles of n_t log n_t comparisons.
"""
import taichi as ti

from .constants import BIN


@ti.func
def _parabola_min(p2, p1, p0, lo, hi):
    """min of p2 t^2 + p1 t + p0 (p2 > 0) over t in [lo, hi]: at the vertex, clamped to the interval."""
    t = ti.min(ti.max(-p1 / (2.0 * p2), lo), hi)
    return (p2 * t + p1) * t + p0


@ti.func
def quadratic_min_on_box(a, b, c, x0, x1, y0, y1):
    """min of a dx^2 + 2 b dx dy + c dy^2 (positive definite) over the box [x0, x1] x [y0, y1]: 0 if the box holds
    the origin, else the least of its four edges' minima."""
    m = 0.0
    if not (x0 <= 0.0 and 0.0 <= x1 and y0 <= 0.0 and 0.0 <= y1):
        m = ti.min(ti.min(_parabola_min(c, 2.0 * b * x0, a * x0 * x0, y0, y1),
                          _parabola_min(c, 2.0 * b * x1, a * x1 * x1, y0, y1)),
                   ti.min(_parabola_min(a, 2.0 * b * y0, c * y0 * y0, x0, x1),
                          _parabola_min(a, 2.0 * b * y1, c * y1 * y1, x0, x1)))
    return m


@ti.func
def bin_meets_ellipse(mean2d: ti.template(), conic: ti.template(), lim: ti.template(), i, bx, by):
    """Whether bin (bx, by) can hold a pixel where Gaussian i reaches alpha >= 1/255: the least d^T Q d over the
    bin's pixel centres (a box, so a superset of them) is within ``lim[i]`` (RasterConfig.bin_cull)."""
    x0 = ti.cast(bx * BIN, ti.f32) - mean2d[i, 0]
    y0 = ti.cast(by * BIN, ti.f32) - mean2d[i, 1]
    a, b, c = conic[i, 0], conic[i, 1], conic[i, 2]
    # first the box's point nearest the mean along each axis: it usually settles a bin the ellipse covers
    px = ti.min(ti.max(0.0, x0), x0 + (BIN - 1))
    py = ti.min(ti.max(0.0, y0), y0 + (BIN - 1))
    hit = (a * px + 2.0 * b * py) * px + c * py * py <= lim[i]
    if not hit:
        hit = quadratic_min_on_box(a, b, c, x0, x0 + (BIN - 1), y0, y0 + (BIN - 1)) <= lim[i]
    return hit


@ti.kernel
def pair_count_kernel(rect: ti.types.ndarray(dtype=ti.i32, ndim=2), n: ti.i32,
                      count: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    for i in range(n):
        count[i] = (rect[i, 2] - rect[i, 0]) * (rect[i, 3] - rect[i, 1])


@ti.kernel
def bin_cull_kernel(rect: ti.types.ndarray(dtype=ti.i32, ndim=2), n: ti.i32,
                    mean2d: ti.types.ndarray(dtype=ti.f32, ndim=2), conic: ti.types.ndarray(dtype=ti.f32, ndim=2),
                    lim: ti.types.ndarray(dtype=ti.f32, ndim=1),
                    box_end: ti.types.ndarray(dtype=ti.i32, ndim=1),  # inclusive prefix sum of rectangle areas
                    keep: ti.types.ndarray(dtype=ti.i32, ndim=1),  # out: per rectangle bin, row-major
                    count: ti.types.ndarray(dtype=ti.i32, ndim=1)):  # out: kept bins per Gaussian
    """bin_cull = ellipse: one thread per Gaussian marks the bins of its rectangle that ``bin_meets_ellipse``
    (once, so the count and fill kernels after it only read the marks) and counts them."""
    for i in range(n):
        w = rect[i, 2] - rect[i, 0]
        cnt = w * (rect[i, 3] - rect[i, 1])
        begin = box_end[i] - cnt
        k = 0
        for m in range(cnt):
            hit = bin_meets_ellipse(mean2d, conic, lim, i, rect[i, 0] + m % w, rect[i, 1] + m // w)
            keep[begin + m] = ti.cast(hit, ti.i32)
            k += ti.cast(hit, ti.i32)
        count[i] = k


@ti.kernel
def pair_tiles_kernel(rect: ti.types.ndarray(dtype=ti.i32, ndim=2), n: ti.i32, tiles_x: ti.i32,
                      offset_end: ti.types.ndarray(dtype=ti.i32, ndim=1),  # inclusive prefix sum of counts
                      pair_gauss: ti.types.ndarray(dtype=ti.i32, ndim=1),
                      pair_tile: ti.types.ndarray(dtype=ti.i32, ndim=1),
                      ellipse: ti.template(), box_end: ti.types.ndarray(dtype=ti.i32, ndim=1),
                      keep: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    """One thread per Gaussian writes its pairs (plain stores; no atomics here); with ``ellipse``, only the bins
    ``bin_cull_kernel`` kept, in the same row-major order."""
    for i in range(n):
        w = rect[i, 2] - rect[i, 0]
        cnt = w * (rect[i, 3] - rect[i, 1])
        if ti.static(not ellipse):
            begin = offset_end[i] - cnt
            for k in range(cnt):
                pair_gauss[begin + k] = i
                pair_tile[begin + k] = (rect[i, 1] + k // w) * tiles_x + rect[i, 0] + k % w
        else:
            p = 0
            if i > 0:
                p = offset_end[i - 1]
            box = box_end[i] - cnt
            for k in range(cnt):
                if keep[box + k] != 0:
                    pair_gauss[p] = i
                    pair_tile[p] = (rect[i, 1] + k // w) * tiles_x + rect[i, 0] + k % w
                    p += 1


@ti.kernel
def tile_count_kernel(n_pairs: ti.i32, pair_tile: ti.types.ndarray(dtype=ti.i32, ndim=1),
                      tile_count: ti.types.ndarray(dtype=ti.i32, ndim=1)):  # arrives zeroed
    for p in range(n_pairs):  # a flat loop: see the module docstring
        ti.atomic_add(tile_count[pair_tile[p]], 1)


@ti.kernel
def fill_kernel(n_pairs: ti.i32, pair_gauss: ti.types.ndarray(dtype=ti.i32, ndim=1),
                pair_tile: ti.types.ndarray(dtype=ti.i32, ndim=1), depth: ti.types.ndarray(dtype=ti.f32, ndim=1),
                tile_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
                tile_fill: ti.types.ndarray(dtype=ti.i32, ndim=1),  # arrives zeroed
                gauss_ids: ti.types.ndarray(dtype=ti.i32, ndim=1),
                keys: ti.types.ndarray(dtype=ti.f32, ndim=1)):
    for p in range(n_pairs):
        t = pair_tile[p]
        slot = tile_start[t] + ti.atomic_add(tile_fill[t], 1)
        gauss_ids[slot] = p  # the pair, for now: sort_tiles_kernel keeps pairs, pair_gauss maps them back
        keys[slot] = depth[pair_gauss[p]]


@ti.kernel
def finish_kernel(n_pairs: ti.i32, pair_gauss: ti.types.ndarray(dtype=ti.i32, ndim=1),
                  slot_pair: ti.types.ndarray(dtype=ti.i32, ndim=1),
                  pair_slot: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    """After the sort: ``slot_pair`` (the sorted pair per slot) becomes the Gaussian per slot, and each pair
    learns its slot (``pair_slot``), so per-slot gradients can be summed per Gaussian without atomics."""
    for s in range(n_pairs):
        p = slot_pair[s]
        pair_slot[p] = s
        slot_pair[s] = pair_gauss[p]


@ti.func
def _less(keys: ti.template(), ids: ti.template(), a, b):
    # ids hold pair indices, which enumerate Gaussians in order: ties break on the Gaussian index
    return (keys[a] < keys[b]) or (keys[a] == keys[b] and ids[a] < ids[b])


@ti.func
def _swap(keys: ti.template(), ids: ti.template(), a, b):
    k = keys[a]
    keys[a] = keys[b]
    keys[b] = k
    g = ids[a]
    ids[a] = ids[b]
    ids[b] = g


@ti.func
def _sift_down(keys: ti.template(), ids: ti.template(), base, start, end):
    root = start
    while 2 * root + 1 < end:
        child = 2 * root + 1
        if child + 1 < end and _less(keys, ids, base + child, base + child + 1):
            child += 1
        if _less(keys, ids, base + root, base + child):
            _swap(keys, ids, base + root, base + child)
            root = child
        else:
            break


@ti.kernel
def sort_tiles_kernel(tile_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
                      tile_count: ti.types.ndarray(dtype=ti.i32, ndim=1),
                      gauss_ids: ti.types.ndarray(dtype=ti.i32, ndim=1),
                      keys: ti.types.ndarray(dtype=ti.f32, ndim=1)):
    for t in tile_count:
        base = tile_start[t]
        n = tile_count[t]
        start = n // 2 - 1
        while start >= 0:  # heapify
            _sift_down(keys, gauss_ids, base, start, n)
            start -= 1
        end = n - 1
        while end > 0:
            _swap(keys, gauss_ids, base, base + end)
            _sift_down(keys, gauss_ids, base, 0, end)
            end -= 1


@ti.kernel
def bin_count_kernel(rect: ti.types.ndarray(dtype=ti.i32, ndim=2), n: ti.i32, tiles_x: ti.i32,
                     tile_count: ti.types.ndarray(dtype=ti.i32, ndim=1),  # arrives zeroed
                     ellipse: ti.template(), box_end: ti.types.ndarray(dtype=ti.i32, ndim=1),
                     keep: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    """CPU scheme, step 3': pairs per bin (atomics inside a data-dependent loop: fine on CPUs only)."""
    for i in range(n):
        m = 0
        if ti.static(ellipse):
            m = box_end[i] - (rect[i, 2] - rect[i, 0]) * (rect[i, 3] - rect[i, 1])
        for y in range(rect[i, 1], rect[i, 3]):
            for x in range(rect[i, 0], rect[i, 2]):
                if ti.static(not ellipse):
                    ti.atomic_add(tile_count[y * tiles_x + x], 1)
                else:
                    if keep[m] != 0:
                        ti.atomic_add(tile_count[y * tiles_x + x], 1)
                    m += 1


@ti.kernel
def fill_ordered_kernel(order: ti.types.ndarray(dtype=ti.i32, ndim=1), n_order: ti.i32,
                        rect: ti.types.ndarray(dtype=ti.i32, ndim=2), tiles_x: ti.i32,
                        offset_end: ti.types.ndarray(dtype=ti.i32, ndim=1),
                        cursor: ti.types.ndarray(dtype=ti.i32, ndim=1),  # arrives = tile_start
                        gauss_ids: ti.types.ndarray(dtype=ti.i32, ndim=1),
                        pair_slot: ti.types.ndarray(dtype=ti.i32, ndim=1),
                        ellipse: ti.template(), box_end: ti.types.ndarray(dtype=ti.i32, ndim=1),
                        keep: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    """CPU scheme, step 5': append the Gaussians in depth order to their bins (one serial pass)."""
    ti.loop_config(serialize=True)
    for j in range(n_order):
        i = order[j]
        w = rect[i, 2] - rect[i, 0]
        p = offset_end[i] - w * (rect[i, 3] - rect[i, 1])
        m = 0
        if ti.static(ellipse):
            m = box_end[i] - w * (rect[i, 3] - rect[i, 1])
            p = 0
            if i > 0:
                p = offset_end[i - 1]
        for y in range(rect[i, 1], rect[i, 3]):  # the pair order of pair_tiles_kernel: row-major
            for x in range(rect[i, 0], rect[i, 2]):
                if ti.static(ellipse):
                    m += 1
                    if keep[m - 1] == 0:
                        continue
                t = y * tiles_x + x
                s = cursor[t]
                cursor[t] = s + 1
                gauss_ids[s] = i
                pair_slot[p] = s
                p += 1
