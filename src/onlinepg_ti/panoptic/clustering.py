"""Segment clustering in a sliding window: the multi-cue graph (paper eq. 4-7).

Vertices are the window's 3D segments (``segments.py``); an edge merges two segments when
``Delta_ij = ((O_ij + X_ij) > lambda1) or (V_ij > lambda2)`` (eq. 6); instances are its connected components
(eq. 7), and each instance records N_i, the number of segments merged into it.

Visibility (shared by O and V): a segment's voxel is visible from a keyframe when it projects inside the
image, in front of the camera and not behind the observed depth by more than a tolerance
(``kernels/visibility.py``). A segment is *visible* in a keyframe when at least ``visible_ratio`` of its voxels
are, and *contained* by a mask of that keyframe when at least ``contained_ratio`` (0.8, MaskClustering) of its
visible voxels land on that one mask.

Choices where the paper is terse (each a config key of ``clustering``):
  - Cont.(S_i, S_j) (eq. 4) is read as the number of S_j's voxels visible from S_i's keyframe, so
    |S_i n S_j| / Cont.(S_i, S_j) is the share of the visible part of S_j that S_i covers; a term whose
    Cont. is 0 counts 0, and O is clipped to [0, 1].
  - V = N_supp / N_vis (MaskClustering): N_vis counts the window's keyframes where both segments are
    visible, N_supp those where one mask contains both; 0 when N_vis = 0.
  - Under-segmented masks: MaskClustering drops a mask that the other views split. We drop a segment when it
    is visible but contained by no single mask in *more than* ``undersegment_ratio`` (0.5) of the keyframes
    that see it (its own included): a majority of views outvotes the mask. With one view that splits a mask
    and one that does not, the mask stays. Set 1.0 to keep every segment.
  - A cue switched off (``clustering.cues``) counts 0; the sum threshold scales with the cues present in it,
    (O + X) > lambda1 * n / 2, so O or X alone is compared with lambda1 / 2 (not a rule that can never fire).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence

import numpy as np

from ..config import ClusteringConfig
from .voxels import unpack_keys
from .segments import KeyframeObservation, Segment


@dataclass
class WindowCues:
    overlap: np.ndarray  # int32 (S, S) shared voxels, symmetric, 0 diagonal
    vis: np.ndarray  # int32 (S, K) voxels of each segment visible from each keyframe of the window
    visible: np.ndarray  # bool (S, K)
    contain: np.ndarray  # int32 (S, K) compact id of the mask containing the segment, -1 none
    O: np.ndarray  # float (S, S)
    X: np.ndarray
    V: np.ndarray


@dataclass
class LocalInstances:
    """The clustering of one window: a label per segment (-1 dropped) and N_i per instance."""

    segments: List[Segment]
    labels: np.ndarray  # int32 (S,)
    observations: np.ndarray  # int32 (n_instances,) N_i: segments merged into instance i
    dropped: np.ndarray  # bool (S,) under-segmented
    cues: Optional[WindowCues] = None
    seconds: Dict[str, float] = field(default_factory=dict)

    @property
    def n_instances(self) -> int:
        return len(self.observations)


def voxel_centers(keys: np.ndarray, voxel_size: float) -> np.ndarray:
    return ((unpack_keys(keys) + 0.5) * voxel_size).astype(np.float32)


def count_overlaps(segments: Sequence[Segment]) -> np.ndarray:
    """|S_i n S_j| for all pairs (int32, symmetric) with the Taichi pair-counting kernel (one pass)."""
    from onlinepg_ti.kernels.voxel_overlap import overlap_pairs_kernel

    S = len(segments)
    out = np.zeros((S, S), np.int32)
    if S < 2:
        return out
    keys = np.concatenate([s.keys for s in segments])
    seg = np.repeat(np.arange(S, dtype=np.int32), [len(s.keys) for s in segments])
    order = np.argsort(keys, kind="stable")
    keys, seg = keys[order], seg[order]
    E = len(keys)
    # run end (exclusive) of each entry's voxel run
    starts = np.flatnonzero(np.concatenate([[True], keys[1:] != keys[:-1]]))
    ends = np.concatenate([starts[1:], [E]])
    run_end = np.repeat(ends, ends - starts)
    later = run_end - np.arange(E) - 1
    pair_end = np.cumsum(later, dtype=np.int64)
    P = int(pair_end[-1])
    if P == 0:
        return out
    if P >= 2**31 or S * S >= 2**31:
        raise OverflowError(f"{P} segment pairs or {S} segments exceed int32 indexing")
    flat = np.zeros(S * S, np.int32)
    overlap_pairs_kernel(P, E, S, pair_end.astype(np.int32), seg, flat)
    up = flat.reshape(S, S)
    return up + up.T


def mask_histograms(units: Sequence[np.ndarray], views: Sequence, voxel_size: float, occlusion_abs: float,
                    occlusion_rel: float):
    """Per unit (sorted voxel keys) and keyframe view (pose, intrinsics, vis_stride, depth_small, mask_small):
    visible voxels ``vis`` (U, K) and how many of them fall in each of the view's compact masks ``hist``
    (U, K, n_mask), by the visibility kernel."""
    from onlinepg_ti.kernels.visibility import visibility_kernel

    U, K = len(units), len(views)
    centers = np.concatenate([voxel_centers(u, voxel_size) for u in units])
    seg = np.repeat(np.arange(U, dtype=np.int32), [len(u) for u in units])
    w2c = np.zeros((K, 3, 4), np.float32)
    intr = np.zeros((K, 4), np.float32)
    for k, o in enumerate(views):
        R = o.pose[:3, :3].T
        w2c[k, :, :3], w2c[k, :, 3] = R, -R @ o.pose[:3, 3]
        s = o.vis_stride
        intr[k] = (o.intrinsics.fx / s, o.intrinsics.fy / s, o.intrinsics.cx / s, o.intrinsics.cy / s)
    depth = np.ascontiguousarray(np.stack([o.depth_small for o in views]), np.float32)
    masks = np.ascontiguousarray(np.stack([o.mask_small for o in views]), np.int32)
    n_mask = int(masks.max()) + 1
    vis = np.zeros((U, K), np.int32)
    hist = np.zeros(U * K * n_mask, np.int32)
    visibility_kernel(centers, seg, w2c, intr, depth, masks, occlusion_abs, occlusion_rel, n_mask, vis, hist)
    return vis, hist.reshape(U, K, n_mask)


def segment_visibility(segments: Sequence[Segment], obs: Sequence[KeyframeObservation], cfg: ClusteringConfig,
                       voxel_size: float):
    """Per segment and window keyframe: visible voxel count ``vis`` (S, K) and the containing mask (S, K)."""
    S, K = len(segments), len(obs)
    if S == 0 or K == 0:
        return np.zeros((S, K), np.int32), np.full((S, K), -1, np.int32)
    contain = np.full((S, K), -1, np.int32)
    vis, hist = mask_histograms([s.keys for s in segments], obs, voxel_size, cfg.visibility.occlusion_abs,
                                cfg.visibility.occlusion_rel)
    n_mask = hist.shape[2]
    best = hist[:, :, 1:].argmax(axis=2) + 1 if n_mask > 1 else np.zeros((S, K), np.int64)
    best_n = np.take_along_axis(hist, best[..., None], axis=2)[..., 0] if n_mask > 1 else np.zeros((S, K))
    ok = (vis > 0) & (best_n >= cfg.visibility.contained_ratio * np.maximum(vis, 1))
    contain[ok] = best[ok]
    return vis, contain


def geometry_cue(overlap: np.ndarray, vis: np.ndarray, seg_kf: np.ndarray,
                 visible: Optional[np.ndarray] = None) -> np.ndarray:
    """Eq. 4: O_ij = 1/2 (|S_i n S_j| / Cont.(S_i, S_j) + |S_i n S_j| / Cont.(S_j, S_i)), clipped to [0, 1].

    Cont.(S_i, S_j) = voxels of S_j visible from S_i's keyframe (see the module docstring). With
    ``visible`` (S, K), a term counts only where S_j is visible from S_i's keyframe (``visible_ratio``): a
    segment of which a handful of voxels show there gives a tiny Cont. and a meaningless ratio of 1.
    """
    cont_ij = vis[:, seg_kf].T.astype(np.float64)  # [i, j] = vis[j, kf(i)]
    cont_ji = cont_ij.T
    ok_ij = cont_ij > 0
    if visible is not None:
        ok_ij &= visible[:, seg_kf].T
    ok_ji = ok_ij.T
    ov = overlap.astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(ok_ij, ov / cont_ij, 0.0)
        b = np.where(ok_ji, ov / cont_ji, 0.0)
    O = np.clip(0.5 * (a + b), 0.0, 1.0)
    np.fill_diagonal(O, 0.0)
    return O


def semantic_cue(features: Sequence[Optional[np.ndarray]]) -> np.ndarray:
    """X_ij = cos(z_i, z_j) (§3.2, semantic cue); 0 for a segment without a feature."""
    S = len(features)
    if S == 0 or all(f is None for f in features):
        return np.zeros((S, S))
    D = next(len(f) for f in features if f is not None)
    Z = np.zeros((S, D), np.float64)
    for i, f in enumerate(features):
        if f is not None:
            n = np.linalg.norm(f)
            if n > 0:
                Z[i] = f / n
    X = Z @ Z.T
    np.fill_diagonal(X, 0.0)
    return X


def view_consensus(visible: np.ndarray, contain: np.ndarray, min_views: int = 1) -> np.ndarray:
    """Eq. 5: V_ij = N_supp / N_vis (MaskClustering's view consensus rate), 0 where N_vis < ``min_views``
    (MaskClustering's observer threshold: a rate of 1/1 or 2/2 is one noisy mask, not a consensus)."""
    vis = visible.astype(np.float64)
    n_vis = vis @ vis.T
    n_supp = np.zeros_like(n_vis)
    for k in range(visible.shape[1]):
        c = np.where(visible[:, k], contain[:, k], -1)
        has = c >= 0
        same = (c[:, None] == c[None, :]) & has[:, None] & has[None, :]
        n_supp += same
    with np.errstate(divide="ignore", invalid="ignore"):
        V = np.where(n_vis >= max(min_views, 1), n_supp / n_vis, 0.0)
    np.fill_diagonal(V, 0.0)
    return V


def undersegmented(visible: np.ndarray, contain: np.ndarray, ratio: float) -> np.ndarray:
    """Segments that most views split (visible there, contained by no single mask): see the module docstring.

    The segment's own keyframe votes too (its mask contains it). Leaving it out was measured: a whole wall
    seen once is then dropped by the one other view that over-segments it (tests/test_clustering.py).
    """
    n_vis = visible.sum(axis=1)
    split = (visible & (contain < 0)).sum(axis=1)
    return (n_vis > 0) & (split > ratio * n_vis)


def merge_decision(O: np.ndarray, X: np.ndarray, V: np.ndarray, cues: Sequence[str], lambda1: float,
                   lambda2: float) -> np.ndarray:
    """Eq. 6: Delta_ij = ((O_ij + X_ij) > lambda1) or (V_ij > lambda2), with the cues switched off counting 0."""
    n = ("O" in cues) + ("X" in cues)
    edge = np.zeros(O.shape, bool)
    if n:
        total = (O if "O" in cues else 0.0) + (X if "X" in cues else 0.0)
        edge |= total > lambda1 * n / 2.0
    if "V" in cues:
        edge |= V > lambda2
    np.fill_diagonal(edge, False)
    return edge


def connected_instances(edge: np.ndarray, keep: np.ndarray):
    """Eq. 7: instances = connected components of the merge graph over the kept segments.

    Returns (label per segment, -1 for dropped; N_i per instance), instance ids in order of first segment.
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    S = len(keep)
    labels = np.full(S, -1, np.int32)
    idx = np.flatnonzero(keep)
    if len(idx) == 0:
        return labels, np.zeros(0, np.int32)
    sub = edge[np.ix_(idx, idx)]
    _, comp = connected_components(csr_matrix(sub), directed=False)
    # renumber by first appearance so ids are stable and deterministic
    _, first = np.unique(comp, return_index=True)
    rank = np.empty(len(first), np.int32)
    rank[np.argsort(first)] = np.arange(len(first), dtype=np.int32)
    labels[idx] = rank[comp]
    return labels, np.bincount(labels[idx], minlength=len(first)).astype(np.int32)


def cluster_window(obs: Sequence[KeyframeObservation], cfg: ClusteringConfig, voxel_size: float) -> LocalInstances:
    """Build the window's graph and cluster it (or, with clustering off, one instance per segment)."""
    t0 = time.perf_counter()
    segments = [s for o in obs for s in o.segments]
    S = len(segments)
    seg_kf = np.repeat(np.arange(len(obs)), [len(o.segments) for o in obs])
    if not cfg.enabled:
        labels = np.arange(S, dtype=np.int32)
        return LocalInstances(segments, labels, np.ones(S, np.int32), np.zeros(S, bool),
                              seconds={"cluster": time.perf_counter() - t0})
    overlap = count_overlaps(segments)
    t1 = time.perf_counter()
    vis, contain = segment_visibility(segments, obs, cfg, voxel_size)
    t2 = time.perf_counter()
    voxels = np.array([s.voxels for s in segments], np.float64)
    visible = (vis > 0) & (vis >= cfg.visibility.ratio * voxels[:, None])
    contain = np.where(visible, contain, -1)
    O = geometry_cue(overlap, vis, seg_kf, visible if cfg.overlap_visible_only else None)
    X = semantic_cue([s.feature for s in segments])
    V = view_consensus(visible, contain, cfg.min_views)
    dropped = undersegmented(visible, contain, cfg.undersegment_ratio)
    edge = merge_decision(O, X, V, cfg.cues, cfg.lambda1, cfg.lambda2)
    labels, n_obs = connected_instances(edge, ~dropped)
    t3 = time.perf_counter()
    return LocalInstances(segments, labels, n_obs, dropped, WindowCues(overlap, vis, visible, contain, O, X, V),
                          seconds={"overlap": t1 - t0, "visibility": t2 - t1, "graph": t3 - t2, "cluster": t3 - t0})
