"""3D segments: a keyframe's 2D masks lifted with its depth (paper §3.2, "3D Gaussian Segments Initialization").

For keyframe i and mask id m, the pixels of m with valid depth, lifted to the world and voxelised (3 cm),
are segment S: we keep its sorted voxel keys, how many pixels fell in each voxel, its keyframe and its
pooled language feature z = the mean of the feature map over the mask (eq. 5's Phi, average pooling: every
pixel of the mask, depth or not, with equal weight; confidences do not enter z). Segments with fewer than
``min_pixels`` pixels or ``min_voxels`` voxels are dropped (boundary slivers and specks carry no evidence).
The Gaussians of a segment are those the mapper tagged with the same (keyframe, mask id).

``observe_keyframe`` also keeps what the window needs later, so a keyframe is read once: the depth and a
compact mask image at ``vis_stride`` (for visibility and containment tests), and the keyframe's pixels
pooled per (voxel, feature cell) with their summed confidence, plus its feature table in float16 (for the
local feature grid, eq. 9).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np

from ..io.frame import Frame, Intrinsics
from ..io.priors import Priors
from ..reference.fusion import backproject, pack_keys


@dataclass
class Segment:
    keyframe: int  # keyframe number in the run (0, 1, ...)
    mask_id: int  # the 2D mask id in the keyframe's mask image
    compact_id: int  # 1..n: the mask's id in the observation's compact mask image
    keys: np.ndarray  # int64 sorted unique voxel keys
    counts: np.ndarray  # int32 pixels per voxel
    pixels: int  # pixels of the mask (all, with or without depth)
    feature: Optional[np.ndarray]  # float32 (D,) pooled language feature z, or None without features

    @property
    def voxels(self) -> int:
        return len(self.keys)


@dataclass
class KeyframeObservation:
    """Everything the sliding window needs from one keyframe."""

    keyframe: int
    frame_index: int
    stem: str
    pose: np.ndarray  # camera-to-world
    intrinsics: Intrinsics  # of the full image
    vis_stride: int
    depth_small: np.ndarray  # float32 (H / s, W / s), nearest subsample
    mask_small: np.ndarray  # int32 compact mask ids (0 = none), same size
    segments: List[Segment] = field(default_factory=list)
    # pooled pixels for the feature grid: per (voxel, cell) pair, the voxel key, the cell and the summed conf
    pair_keys: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    pair_cells: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    pair_conf: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    table: Optional[np.ndarray] = None  # float16 (cells, D)


@dataclass
class SegmentConfig:
    voxel_size: float = 0.03
    max_depth: float = 6.0
    pixel_stride: int = 1
    min_pixels: int = 100
    min_voxels: int = 5
    vis_stride: int = 4


def observe_keyframe(keyframe: int, frame: Frame, priors: Optional[Priors], cfg: SegmentConfig) -> KeyframeObservation:
    """Lift a keyframe's masks to 3D segments and pool its pixels for the local grids (see module)."""
    H, W = frame.depth.shape
    s = cfg.vis_stride
    masks = priors.masks if priors is not None and priors.masks is not None else np.zeros((H, W), np.int32)
    ids, compact = np.unique(masks, return_inverse=True)
    compact = compact.reshape(H, W).astype(np.int32)
    if ids[0] != 0:  # compact 0 must mean "no mask"
        compact += 1
        ids = np.concatenate([[0], ids])
    obs = KeyframeObservation(keyframe, frame.index, frame.stem, frame.pose.copy(), frame.intrinsics, s,
                              np.ascontiguousarray(frame.depth[::s, ::s], np.float32),
                              np.ascontiguousarray(compact[::s, ::s]))
    world, v, u = backproject(frame, cfg.max_depth, cfg.pixel_stride)
    if len(world) == 0:
        return obs
    keys = pack_keys(np.floor(world / cfg.voxel_size).astype(np.int64))
    has_feat = priors is not None and priors.dim is not None
    table = conf = cell = None
    if has_feat:
        table, conf, cell = priors.pixel_lookup(v, u, H, W)
        keep = conf > 0
        # pool equal (voxel, cell) pairs: the D-wide work later is per pair, not per pixel
        pk = np.stack([keys[keep], cell[keep]], 1)
        uniq, inv = np.unique(pk, axis=0, return_inverse=True)
        obs.pair_keys, obs.pair_cells = uniq[:, 0].copy(), uniq[:, 1].copy()
        obs.pair_conf = np.bincount(inv.ravel(), weights=conf[keep], minlength=len(uniq)).astype(np.float32)
        obs.table = table.astype(np.float16)
    # segments: group the lifted pixels by compact mask id
    cid = compact[v, u]
    m = cid > 0
    if not m.any():
        return obs
    order = np.lexsort((keys[m], cid[m]))
    c_sorted, k_sorted = cid[m][order], keys[m][order]
    pixels_per_id = np.bincount(compact.ravel(), minlength=len(ids))
    feat_sum = feat_n = None
    if has_feat:
        # z: mean feature over all pixels of the mask (every pixel, depth or not)
        vv, uu = np.nonzero(compact > 0)
        t_all, c_all, cell_all = priors.pixel_lookup(vv, uu, H, W)
        ok = c_all > 0
        from scipy.sparse import coo_matrix

        A = coo_matrix((np.ones(ok.sum(), np.float32), (compact[vv, uu][ok], cell_all[ok])),
                       shape=(len(ids), len(t_all))).tocsr()
        feat_sum = np.asarray(A @ t_all, dtype=np.float32)
        feat_n = np.asarray(A.sum(axis=1)).ravel()
    bounds = np.flatnonzero(np.diff(c_sorted)) + 1
    for a, b in zip(np.concatenate([[0], bounds]), np.concatenate([bounds, [len(c_sorted)]])):
        c = int(c_sorted[a])
        uk, cnt = np.unique(k_sorted[a:b], return_counts=True)
        if pixels_per_id[c] < cfg.min_pixels or len(uk) < cfg.min_voxels:
            continue
        z = None
        if feat_sum is not None and feat_n[c] > 0:
            z = feat_sum[c] / feat_n[c]
        obs.segments.append(Segment(keyframe, int(ids[c]), c, uk, cnt.astype(np.int32), int(pixels_per_id[c]), z))
    return obs
