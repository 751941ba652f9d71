"""The output instance layer: from the fused global grid (F, C, T) to the panoptic segments a user gets.

Two ways, ``fusion.instances``:
  - ``paper``: T as fused (eq. 12-15), one class per instance by dropping the voxels whose class differs from
    their instance's (``GlobalMap.grid`` with ``split_instances``), instances under the size floor removed.
  - ``completed`` (default): the fused instances decide which objects exist and where touching objects part;
    the per-voxel classes decide which voxels belong to an object at all. Measured on the benchmark
    (docs/panoptic.md): the paper's layer leaves a quarter of the object voxels without an instance (masks
    dropped as under-segmented, voxels fused into a floor or wall instance, class disagreements), where a
    same-class component of the class map covers them. So:
      1. each instance's class is the argmax of its mean feature;
      2. an instance voxel of another class stays in the instance when its same-class component lies mostly
         inside the instance and is small beside the instance's own-class part (a class flip inside one
         object), and its output feature becomes the instance's, so its class agrees; otherwise (a neighbour the masks bled
         into, a floor under a chair) it leaves;
      3. every object voxel still without an instance joins the nearest instance of its own class inside its
         same-class component (multi-source shortest paths over the 26-neighbourhood);
      4. a same-class component that no instance reaches becomes an instance of its own, as the reference
         fusion would make it, if it has at least ``fusion.min_new_instance_voxels`` voxels: the small ones are
         mostly islands of a class flip on a floor or a wall, the false positives PRQ counts in full;
      5. (``consensus`` > 0) touching same-class instances whose keyframe masks hold them together join; with
         ``cross_consensus`` > 0, so do touching instances of two classes above that (stricter) consensus: the
         parts of one object whose features read as confusable classes (a chair's "sofa" side);
      6. (``fragment_ratio`` > 0) an instance smaller than that share of the same-class instance it touches
         most joins it: the pieces one window's masks cut off an object (eq. 14 keeps them apart for good);
      7. (``split_consensus`` > 0) an instance whose parts the keyframe masks hold together in fewer than that
         share of the views that see them splits there (``consensus_split``): touching objects the windows'
         clustering or matching fused, or that step 5 joined because some views' masks merged them;
      8. (``single_class``) one class per instance: its voxels of another class take its feature (``one_class``);
      9. instances under ``fusion.min_instance_voxels`` are left out.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence

import numpy as np

from ..config import VisibilitySettings
from .voxels import pack_keys, same_class_components, same_label_edge_chunks, same_label_edges, unpack_keys
from .clustering import mask_histograms
from .matching import instance_feature_sums, instance_features, unit_rows

INSTANCE_MODES = ("completed", "paper")


@dataclass
class KeyframeView:
    """What step 5 reads of a kept keyframe: its pose, camera and subsampled depth and compact mask ids."""

    pose: np.ndarray  # camera-to-world
    intrinsics: object  # Intrinsics of the full image
    vis_stride: int
    depth_small: np.ndarray
    mask_small: np.ndarray


@dataclass
class CompletedInstances:
    T: np.ndarray  # int32 (n,) output instance per voxel, -1 none
    F: np.ndarray  # float16 (n, D) output features (instance feature at the absorbed class flips)
    absorbed: int  # voxels of another class kept in their instance (step 2)
    left: int  # instance voxels that left their instance (step 2)
    grown: int  # unlabelled object voxels that joined an instance (step 3)
    new_instances: int  # components that became instances (step 4)
    fragments_merged: int = 0  # instances absorbed by a bigger neighbour of their class (step 5)
    absorbed_rows: Optional[np.ndarray] = None  # the voxels of ``absorbed`` (their F changed)


def instance_classes(F: np.ndarray, C: np.ndarray, T: np.ndarray, E: np.ndarray):
    """Step 1: ids of the instances, their unit mean features z and classes argmax_c z . e_c."""
    ids = np.unique(T[T >= 0])
    z = unit_rows(instance_feature_sums(F, C, T, ids)) if len(ids) else np.zeros((0, F.shape[1]))
    cls = np.argmax(z @ E.T.astype(np.float64), axis=1) if len(ids) else np.zeros(0, np.int64)
    return ids, z, cls


def nearest_source(n: int, edges, sources: np.ndarray) -> np.ndarray:
    """Per voxel, the source voxel nearest along the graph (hops), -1 where none is reachable."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    out = np.full(n, -1, np.int64)
    if not len(sources):
        return out
    r, c = edges
    graph = coo_matrix((np.ones(len(r)), (r, c)), shape=(n, n)).tocsr()
    dist, _, src = dijkstra(graph, directed=False, indices=sources, min_only=True, return_predecessors=True,
                            unweighted=True)
    ok = np.isfinite(dist)
    out[ok] = src[ok]
    return out


def absorb_fragments(keys: np.ndarray, comp: np.ndarray, T: np.ndarray, ratio: float):
    """Step 6: an instance smaller than ``ratio`` times the same-class instance it touches most (26-neighbour
    voxel pairs inside one same-class component) joins it, smallest first. Returns (T, instances merged)."""
    r, c = same_label_edges(keys, comp)
    a, b = T[r], T[c]
    ok = (a >= 0) & (b >= 0) & (a != b)
    if not ok.any():
        return T, 0
    a, b = np.minimum(a[ok], b[ok]), np.maximum(a[ok], b[ok])
    pairs, contact = np.unique(np.stack([a, b], 1), axis=0, return_counts=True)
    ids, size = np.unique(T[T >= 0], return_counts=True)
    parent = {int(i): int(i) for i in ids}
    cur = dict(zip(ids.tolist(), size.tolist()))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    nbrs: dict = {}
    for (x, y), n in zip(pairs.tolist(), contact.tolist()):
        nbrs.setdefault(x, []).append((n, y))
        nbrs.setdefault(y, []).append((n, x))
    merged = 0
    for x in ids[np.argsort(size, kind="stable")].tolist():
        if x not in nbrs or find(x) != x:
            continue
        best = {}
        for n, y in nbrs[x]:
            ry = find(y)
            if ry != x:
                best[ry] = best.get(ry, 0) + n
        if not best:
            continue
        y = max(best, key=lambda k: (best[k], -k))
        if cur[x] < ratio * cur[y]:
            parent[x] = y
            cur[y] += cur[x]
            merged += 1
    if merged:
        lut = np.full(int(ids.max()) + 1, -1, np.int64)
        lut[ids] = [find(int(i)) for i in ids]
        T = np.where(T >= 0, lut[np.maximum(T, 0)], -1)
    return T, merged


def complete_instances(keys: np.ndarray, sem: np.ndarray, T: np.ndarray, F: np.ndarray, C: np.ndarray,
                       E: np.ndarray, stuff: Sequence[bool], min_voxels: int,
                       comp: Optional[np.ndarray] = None, absorb_share: float = 0.5,
                       fragment_ratio: float = 0.0, absorb_max: float = 0.5, views: Sequence = (),
                       consensus: float = 0.0, voxel_size: float = 0.03,
                       min_new_voxels: int = 0, split_consensus: float = 0.0,
                       inplace: bool = False, visibility: Optional[VisibilitySettings] = None,
                       cross_consensus: float = 0.0, single_class: bool = False) -> CompletedInstances:
    """Steps 1-9 above on the grid in key order (``sem``: class per voxel, -1 none; ``stuff`` per class;
    ``min_new_voxels``: step 4's floor). ``inplace``: step 2 writes the absorbed voxels' features into ``F``
    itself (a caller that owns F saves a copy of the whole grid's features) instead of into a copy.
    ``visibility``: when a keyframe sees a voxel, for steps 5 and 7 (the clustering's, clustering.visibility);
    ``cross_consensus`` and ``single_class``: steps 5 (across classes) and 8."""
    n = len(keys)
    T = T.astype(np.int64).copy()
    F_out = F
    stuff = np.asarray(stuff, bool)
    thing = (sem >= 0) & ~stuff[np.maximum(sem, 0)]
    if comp is None:
        comp = same_class_components(keys, sem) if n else np.zeros(0, np.int64)
    comp = np.where(sem >= 0, comp, -1)
    has = T >= 0
    ids, z, cls = instance_classes(F, C, T, E)
    own = np.full(n, -1, np.int64)
    own[has] = cls[np.searchsorted(ids, T[has])]
    absorbed = left = 0
    k = np.zeros(0, np.int64)
    other = has & (sem != own)
    if other.any():
        # Step 2: a flip stays when its component lies mostly inside the instance.
        both_thing = other & thing & ~stuff[np.maximum(own, 0)]
        idx = np.nonzero(both_thing)[0]
        keep = np.zeros(n, bool)
        if len(idx):
            comp_size = np.bincount(comp[comp >= 0], minlength=int(comp.max()) + 1)
            pair = comp[idx] * (int(T.max()) + 1) + T[idx]  # (component, instance) of each flipped voxel
            _, inv, cnt = np.unique(pair, return_inverse=True, return_counts=True)
            share = cnt[inv] / comp_size[comp[idx]]
            # ... and is small beside the instance's own-class part: a mask that merged a sofa into a chair
            # must not turn the sofa into chair
            own_n = np.bincount(T[has & (sem == own)], minlength=int(T.max()) + 1)
            small = comp_size[comp[idx]] <= absorb_max * own_n[T[idx]]
            keep[idx[(share >= absorb_share) & small]] = True
        absorbed = int(keep.sum())
        leave = other & ~keep
        left = int(leave.sum())
        T[leave] = -1
        if absorbed:
            F_out = F if inplace else F.copy()
            k = np.nonzero(keep)[0]
            F_out[k] = z[np.searchsorted(ids, T[k])].astype(F.dtype)
    # Step 3: unlabelled object voxels join the nearest instance voxel of their own class and component.
    src_ok = (T >= 0) & thing & (sem == own)
    todo = thing & (T < 0)
    grown = new = 0
    if todo.any():
        active = np.where(thing, comp, -1)
        src = nearest_source(n, same_label_edges(keys, active), np.nonzero(src_ok)[0])
        reach = todo & (src >= 0)
        T[reach] = T[src[reach]]
        grown = int(reach.sum())
        # Step 4: components no instance reached become instances.
        rest = todo & (src < 0)
        if rest.any():
            u, inv, cnt = np.unique(comp[rest], return_inverse=True, return_counts=True)
            base = int(T.max()) + 1
            ok = cnt[inv] >= min_new_voxels
            T[np.nonzero(rest)[0][ok]] = base + inv[ok]
            new = int((cnt >= min_new_voxels).sum())
    merged = 0
    if max(consensus, cross_consensus) > 0 and len(views) and np.any(T >= 0):
        T, merged = consensus_merge(keys, np.where(thing, comp, -1), T, views, voxel_size, consensus, visibility,
                                    cross_consensus, thing)
    if fragment_ratio > 0 and np.any(T >= 0):
        T, m2 = absorb_fragments(keys, np.where(thing, comp, -1), T, fragment_ratio)
        merged += m2
    if split_consensus > 0 and len(views) and np.any(T >= 0):
        T, _ = consensus_split(keys, T, thing, views, voxel_size, split_consensus, visibility=visibility)
    if single_class and np.any(T >= 0):
        cur = sem.copy()
        if len(k):
            cur[k] = own[k]
        T, k2, z2 = one_class(T, cur, F_out, C, E, stuff)
        if len(k2):
            if F_out is F and not inplace:
                F_out = F.copy()
            F_out[k2] = z2
            k = np.union1d(k, k2)
            absorbed += len(k2)
    if np.any(T >= 0):
        _, inv, counts = np.unique(T[T >= 0], return_inverse=True, return_counts=True)
        small = np.nonzero(T >= 0)[0][counts[inv] < min_voxels]
        T[small] = -1
        new_ids, first = np.unique(T[T >= 0], return_index=True)
        new = int(np.sum(new_ids >= (int(ids.max()) + 1 if len(ids) else 0)))
    return CompletedInstances(T.astype(np.int32), F_out, absorbed, left, grown, new, merged, k)


def pair_consensus(vis: np.ndarray, hist: np.ndarray, sizes: np.ndarray, a: np.ndarray, b: np.ndarray,
                   visible_ratio: float = VisibilitySettings.ratio) -> np.ndarray:
    """Over the views that see both units of a pair (``visible_ratio`` of each), the mean share of their visible
    voxels that one mask holds for both: sum_m min(p_a(m), p_b(m)), p = a unit's mask distribution. Two parts
    of one object that some views' masks cut apart score the views that keep it whole; two touching objects
    score only the views that merge them. NaN where no view sees both."""
    seen = (vis > 0) & (vis >= visible_ratio * sizes[:, None])
    p = hist[:, :, 1:] / np.maximum(vis, 1)[:, :, None]
    out = np.full(len(a), np.nan)
    for i, (x, y) in enumerate(zip(a.tolist(), b.tolist())):
        both = seen[x] & seen[y]
        if both.any():
            out[i] = float(np.minimum(p[x, both], p[y, both]).sum(axis=1).mean())
    return out


def _touching_pairs(keys: np.ndarray, label: np.ndarray, T: np.ndarray, comp: Optional[np.ndarray] = None):
    """(pairs, inside): the distinct (a, b), a < b, sorted, of instances with 26-neighbour voxels of one ``label``
    >= 0, and whether each pair touches inside one ``comp`` >= 0 (a same-class component; all True without it)."""
    m = int(T.max()) + 1
    codes, within = [], []
    for r, c in same_label_edge_chunks(keys, label):  # only the edges between two instances are kept
        a, b = T[r], T[c]
        ok = (a >= 0) & (b >= 0) & (a != b)
        a, b = a[ok], b[ok]
        codes.append(np.minimum(a, b) * m + np.maximum(a, b))
        if comp is not None:
            r, c = r[ok], c[ok]
            within.append((comp[r] >= 0) & (comp[r] == comp[c]))
    u, inv = np.unique(np.concatenate(codes), return_inverse=True)
    pairs = np.stack([u // m, u % m], 1)
    if comp is None:
        return pairs, np.ones(len(u), bool)
    inside = np.zeros(len(u), bool)
    np.logical_or.at(inside, inv.ravel(), np.concatenate(within))
    return pairs, inside


def consensus_merge(keys: np.ndarray, comp: np.ndarray, T: np.ndarray, views: Sequence, voxel_size: float,
                    threshold: float, visibility: Optional[VisibilitySettings] = None, cross: float = 0.0,
                    active: Optional[np.ndarray] = None):
    """Step 5: touching same-class instances whose keyframe masks hold them together (``pair_consensus`` above
    ``threshold``) become one; a view sees a voxel as the clustering does (``visibility``, clustering.visibility).
    With ``cross`` > 0, instances that touch only across classes (26-neighbours among the ``active`` voxels)
    join above ``cross``: the parts of one object whose features read as two confusable classes. Returns
    (T, instances merged)."""
    vs = visibility or VisibilitySettings()
    if not len(views):
        return T, 0
    same = threshold if threshold > 0 else np.inf
    if cross > 0 and active is not None:  # one pass over the touching object voxels: pairs of either kind
        pairs, inside = _touching_pairs(keys, np.where(active & (T >= 0), 0, -1), T, comp)
        limit = np.where(inside, same, cross)
    else:
        pairs, _ = _touching_pairs(keys, comp, T)
        limit = np.full(len(pairs), same)
    if not len(pairs):
        return T, 0
    ids = np.unique(pairs)
    order = np.argsort(T, kind="stable")
    st = np.searchsorted(T[order], ids)
    en = np.searchsorted(T[order], ids, side="right")
    units = [np.sort(keys[order[x:y]]) for x, y in zip(st, en)]
    vis, hist = mask_histograms(units, views, voxel_size, vs.occlusion_abs, vs.occlusion_rel)
    pa, pb = np.searchsorted(ids, pairs[:, 0]), np.searchsorted(ids, pairs[:, 1])
    score = pair_consensus(vis, hist, (en - st).astype(np.float64), pa, pb, vs.ratio)
    join = np.nan_to_num(score, nan=0.0) > limit
    if not join.any():
        return T, 0
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(int(join.sum())), (pa[join], pb[join])), shape=(len(ids), len(ids)))
    n, lab = connected_components(g, directed=False)
    lut = np.arange(int(T.max()) + 1, dtype=np.int64)
    first = np.full(n, -1, np.int64)
    for i, l in enumerate(lab.tolist()):
        if first[l] < 0:
            first[l] = ids[i]
    lut[ids] = first[lab]
    T = np.where(T >= 0, lut[np.maximum(T, 0)], -1)
    return T, len(ids) - n


def one_class(T: np.ndarray, sem: np.ndarray, F: np.ndarray, C: np.ndarray, E: np.ndarray, stuff: np.ndarray):
    """Step 8: one class per instance, its own (the argmax of its mean feature): its voxels of another class take
    the instance's feature; in an instance of a stuff class they become an instance per class instead (a thing
    is not made wall). Returns (T, rows that took the feature, their features)."""
    none = np.zeros(0, np.int64), np.zeros((0, F.shape[1]), F.dtype)
    has = T >= 0
    if not has.any():
        return (T,) + none
    ids, z, cls = instance_classes(F, C, T, E)
    own = np.full(len(T), -1, np.int64)
    own[has] = cls[np.searchsorted(ids, T[has])]
    other = np.nonzero(has & (sem >= 0) & (sem != own))[0]  # a voxel without a feature has no class to change
    if not len(other):
        return (T,) + none
    into = ~stuff[own[other]]
    k = other[into]
    rest = other[~into]
    T = T.copy()
    if len(rest):
        _, part = np.unique(T[rest] * (int(sem.max()) + 2) + (sem[rest] + 1), return_inverse=True)
        T[rest] = int(T.max()) + 1 + part.ravel()
    return T, k, z[np.searchsorted(ids, T[k])].astype(F.dtype)


def block_consensus(hist: np.ndarray):
    """Per view and pair of voxel blocks: the voxel pairs one mask holds (``tog``) and the voxel pairs seen
    inside masks (``both``), each (K, B, B), from ``mask_histograms``' (B, K, n_mask) counts (mask 0 = none)."""
    H = hist[:, :, 1:].transpose(1, 0, 2).astype(np.float64)  # (K, B, masks)
    v = H.sum(axis=2)
    return H @ H.transpose(0, 2, 1), v[:, :, None] * v[:, None, :]


def _view_mean(tog: np.ndarray, both: np.ndarray):
    """Over the views (axis 0) that see a pair inside masks: the mean of tog / both, and how many views."""
    seen = both > 0
    share = np.where(seen, tog / np.where(seen, both, 1), 0).sum(axis=0)
    n = seen.sum(axis=0)
    return np.where(n > 0, share / np.maximum(n, 1), 0), n


def consensus_linkage(tog: np.ndarray, both: np.ndarray, weight: np.ndarray, threshold: float, min_views: int,
                      min_share: float = 0.1):
    """Average-linkage clustering of blocks by view consensus: two clusters' consensus is, over the views that
    see both inside masks, the mean share of their voxel pairs one mask holds; the most consistent pair joins
    while its consensus is at least ``threshold`` and ``min_views`` views see it. The clusters holding
    ``min_share`` of the ``weight`` are the parts, two of which fewer than ``min_views`` views see together
    are not told apart (nothing says they are two objects). Returns a part per block (-1: in no part)."""
    from scipy.sparse.csgraph import connected_components

    K, B, _ = tog.shape
    tog, both = tog.copy(), both.copy()
    alive = np.ones(B, bool)
    label = np.arange(B)
    w = weight.astype(np.float64).copy()

    ratio, nv = _view_mean(tog, both)
    r = np.where(nv >= min_views, ratio, -1.0)  # the candidates' consensus; -1: not a candidate
    np.fill_diagonal(r, -1.0)
    while alive.sum() > 1:
        i, j = np.unravel_index(np.argmax(r), r.shape)
        if r[i, j] < threshold:
            break
        for a in (tog, both):
            a[:, i] += a[:, j]
            a[:, :, i] += a[:, :, j]
        w[i] += w[j]
        alive[j] = False
        label[label == j] = i
        ratio[i], nv[i] = _view_mean(tog[:, i], both[:, i])
        ratio[:, i], nv[:, i] = ratio[i], nv[i]
        # only the merged cluster's row and column change; the absorbed one leaves
        r[i] = np.where((nv[i] >= min_views) & alive, ratio[i], -1.0)
        r[i, i] = -1.0
        r[:, i] = r[i]
        r[j, :] = r[:, j] = -1.0
    ids = np.nonzero(alive & (w >= min_share * weight.sum()))[0]
    weak = nv[np.ix_(ids, ids)] < min_views
    np.fill_diagonal(weak, False)
    _, comp = connected_components(weak, directed=False)
    lut = np.full(B, -1)
    lut[ids] = comp
    return lut[label]


def consensus_split(keys: np.ndarray, T: np.ndarray, active: np.ndarray, views: Sequence, voxel_size: float,
                    threshold: float, min_part: int = 300, max_blocks: int = 200, min_views: int = 3,
                    visibility: Optional[VisibilitySettings] = None):
    """Split an instance where the keyframe masks consistently part it: its voxels, in cubic blocks (as small
    as keeps ``max_blocks``; what each view's masks hold of a block is ``mask_histograms``'), are clustered by
    how often the views put them in one mask (``consensus_linkage``); the parts' blocks keep their part and
    every other voxel takes the part of its nearest such voxel inside the instance. A segmenter's random per-view cuts keep the parts of one object together in most views; two
    touching objects are together only in the views that merge them. Parts of at least ``min_part`` voxels
    become instances (the largest keeps the id). Only ``active`` voxels take part. Returns (T, instances
    added)."""
    vs = visibility or VisibilitySettings()
    lab = np.nonzero((T >= 0) & active)[0]
    if not len(lab) or not len(views):
        return T, 0
    Ta = np.where(active, T, -1)
    ids, inv, size = np.unique(Ta[lab], return_inverse=True, return_counts=True)
    order = np.argsort(inv, kind="stable")
    starts = np.concatenate([[0], np.cumsum(size)])
    out = T.copy()
    next_id = int(T.max()) + 1
    added = 0
    for u in np.nonzero(size >= 2 * min_part)[0].tolist():
        vox = lab[order[starts[u]:starts[u + 1]]]  # key order
        ukeys = keys[vox]
        xyz = unpack_keys(ukeys).astype(np.int64)
        b = 1
        while True:  # packed keys sort as the (x, y, z) rows do: the blocks are numbered as np.unique(axis=0)'s
            _, block = np.unique(pack_keys(xyz // b), return_inverse=True)
            block = block.ravel()
            if block.max() < max_blocks:
                break
            b += 1
        nb = int(block.max()) + 1
        by_block = np.argsort(block, kind="stable")  # each block's voxels in key order
        cuts = np.cumsum(np.bincount(block, minlength=nb))[:-1]
        _, hist = mask_histograms(np.split(ukeys[by_block], cuts), views, voxel_size, vs.occlusion_abs,
                                  vs.occlusion_rel)
        tog, both = block_consensus(hist)
        cl = consensus_linkage(tog, both, np.bincount(block, minlength=nb), threshold, min_views)
        if cl.max() < 1:
            continue
        vpart = cl[block]
        near = nearest_source(len(vox), same_label_edges(ukeys, np.zeros(len(vox), np.int64)),
                              np.nonzero(vpart >= 0)[0])
        part = np.where(near >= 0, vpart[np.maximum(near, 0)], -1)
        pu, pc = np.unique(part[part >= 0], return_counts=True)
        keep = pu[pc >= min_part]
        if len(keep) < 2:
            continue
        largest = pu[np.argmax(pc)]
        for p_ in keep.tolist():
            if p_ != largest:
                out[vox[part == p_]] = next_id
                next_id += 1
                added += 1
    return out, added


BOX_PIECE_SHARE = 0.1  # an instance's box holds its pieces of at least this share of its largest piece


def instance_boxes(centers: np.ndarray, voxel_size: float, T: np.ndarray):
    """Per instance of T (sorted ids): the axis-aligned box [lo, hi] in metres of its pieces (26-connected)
    holding at least BOX_PIECE_SHARE of its largest piece's voxels, so that a few islands the fusion gave
    the id far away (a chair's 12 voxels on another chair) do not stretch it. Returns (ids, lo, hi)."""
    rows = np.nonzero(T >= 0)[0]
    if not len(rows):
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    keys = pack_keys(np.floor(centers[rows] / voxel_size).astype(np.int64))
    o = np.argsort(keys, kind="stable")
    rows, keys = rows[o], keys[o]
    piece = same_class_components(keys, T[rows])
    _, piece, size = np.unique(piece, return_inverse=True, return_counts=True)
    piece = piece.ravel()
    ids, inst = np.unique(T[rows], return_inverse=True)
    inst = inst.ravel()
    largest = np.zeros(len(ids), np.int64)
    np.maximum.at(largest, inst, size[piece])
    keep = size[piece] >= BOX_PIECE_SHARE * largest[inst]
    lo = np.full((len(ids), 3), np.inf)
    hi = np.full((len(ids), 3), -np.inf)
    np.minimum.at(lo, inst[keep], centers[rows[keep]])
    np.maximum.at(hi, inst[keep], centers[rows[keep]])
    return ids, lo - voxel_size / 2, hi + voxel_size / 2


def instance_table(centers: np.ndarray, voxel_size: float, F: np.ndarray, C: np.ndarray, T: np.ndarray,
                   names: Optional[List[str]], embeddings: Optional[np.ndarray]):
    """Per instance: id, class (argmax cosine of its feature with the text embeddings), score (that cosine),
    voxel count and axis-aligned box [min xyz, max xyz] in metres (``instance_boxes``). Also returns (ids, features): each
    instance's feature, the confidence-weighted mean of F over its voxels, L2-normalised."""
    ids = np.unique(T[T >= 0]) if len(T) else np.zeros(0, np.int64)
    Z = instance_features(F, C, T, ids) if len(ids) and F.ndim == 2 and F.shape[1] else np.zeros((len(ids), 0))
    out = []
    if not len(ids):
        return out, ids, Z.astype(np.float32)
    E = embeddings.astype(np.float64) if embeddings is not None else None
    _, box_lo, box_hi = instance_boxes(centers, voxel_size, T)
    order = np.argsort(T, kind="stable")
    Ts = T[order]
    starts = np.searchsorted(Ts, ids)
    ends = np.searchsorted(Ts, ids, side="right")
    for k, (tid, a, b) in enumerate(zip(ids.tolist(), starts, ends)):
        cls, score = -1, None
        if E is not None and Z.shape[1] and np.any(Z[k]):
            cos = E @ Z[k]
            cls, score = int(np.argmax(cos)), float(np.max(cos))
        lo, hi = box_lo[k], box_hi[k]
        out.append(dict(id=int(tid), class_id=cls, class_name=names[cls] if (names and cls >= 0) else None,
                        score=None if score is None else round(score, 4), voxels=int(b - a),
                        box=[[round(float(x), 4) for x in lo], [round(float(x), 4) for x in hi]]))
    return out, ids, Z.astype(np.float32)
