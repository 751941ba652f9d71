"""Stage 2 of the rasterizer: bin (tile, Gaussian) pairs and order each tile's list by depth.

Nothing here is CUDA-only (no ``ti.simt``, no warp intrinsics, no radix sort library):
  1. ``count_kernel``: one thread per Gaussian adds 1 to the counter of every tile its rectangle covers
     (integer atomics, which every backend has).
  2. The host takes an exclusive prefix sum of the per-tile counts. There are only a few hundred to a few
     thousand tiles, so this costs one tiny copy, whatever the number of Gaussians.
  3. ``fill_kernel``: each Gaussian claims a slot in each of its tiles with an atomic increment and writes its
     index and depth there (the order inside a tile is whatever the atomics gave).
  4. ``sort_tiles_kernel``: one thread per tile heap-sorts its own segment by (depth, index): O(n log n), in
     place, no scratch memory, and deterministic because ties break on the Gaussian index.
Cost: O(pairs) atomics plus sum over tiles of n_t log n_t comparisons; parallelism is one thread per tile in
the sort, enough for CPUs and fine for GPUs at these tile counts.
"""
import taichi as ti


@ti.kernel
def count_kernel(rect: ti.types.ndarray(dtype=ti.i32, ndim=2), n: ti.i32, tiles_x: ti.i32,
                 tile_count: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    for t in tile_count:
        tile_count[t] = 0
    for i in range(n):
        for ty in range(rect[i, 1], rect[i, 3]):
            for tx in range(rect[i, 0], rect[i, 2]):
                ti.atomic_add(tile_count[ty * tiles_x + tx], 1)


@ti.kernel
def fill_kernel(rect: ti.types.ndarray(dtype=ti.i32, ndim=2), depth: ti.types.ndarray(dtype=ti.f32, ndim=1),
                n: ti.i32, tiles_x: ti.i32, tile_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
                tile_fill: ti.types.ndarray(dtype=ti.i32, ndim=1),
                gauss_ids: ti.types.ndarray(dtype=ti.i32, ndim=1),
                keys: ti.types.ndarray(dtype=ti.f32, ndim=1)):
    for t in tile_fill:
        tile_fill[t] = 0
    for i in range(n):
        for ty in range(rect[i, 1], rect[i, 3]):
            for tx in range(rect[i, 0], rect[i, 2]):
                t = ty * tiles_x + tx
                slot = tile_start[t] + ti.atomic_add(tile_fill[t], 1)
                gauss_ids[slot] = i
                keys[slot] = depth[i]


@ti.func
def _less(keys, ids, a, b):
    return (keys[a] < keys[b]) or (keys[a] == keys[b] and ids[a] < ids[b])


@ti.func
def _swap(keys, ids, a, b):
    k = keys[a]
    keys[a] = keys[b]
    keys[b] = k
    g = ids[a]
    ids[a] = ids[b]
    ids[b] = g


@ti.func
def _sift_down(keys, ids, base, start, end):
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
