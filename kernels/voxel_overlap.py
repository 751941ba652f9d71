"""Segment overlap counting for the geometry cue (paper eq. 4): |S_i n S_j| for every pair in one pass.

The window's (voxel key, segment) entries arrive sorted by key, so the segments sharing a voxel form a run.
Entry e pairs with each later entry of its run: ``pair_end`` is the inclusive prefix sum of those counts over
entries, and one thread per pair finds its entry by binary search in it, its partner by the offset, and adds
1 to the pair's cell of the dense (S x S) count matrix. A flat loop over pairs with one integer atomic each:
the form that counts correctly on Vulkan too (see kernels/binning.py). Work: O(P log E) for P pairs.
"""
import taichi as ti


@ti.kernel
def overlap_pairs_kernel(n_pairs: ti.i32, n_entries: ti.i32, n_seg: ti.i32,
                         pair_end: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (E,) inclusive prefix of pairs
                         entry_seg: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (E,) segment of each sorted entry
                         counts: ti.types.ndarray(dtype=ti.i32, ndim=1)):  # (S * S,) zeroed; i < j cells filled
    for p in range(n_pairs):
        lo = 0
        hi = n_entries - 1
        while lo < hi:  # the first entry whose pair_end exceeds p
            mid = (lo + hi) // 2
            if pair_end[mid] > p:
                hi = mid
            else:
                lo = mid + 1
        before = 0
        if lo > 0:
            before = pair_end[lo - 1]
        a = entry_seg[lo]
        b = entry_seg[lo + 1 + p - before]
        ti.atomic_add(counts[ti.min(a, b) * n_seg + ti.max(a, b)], 1)
