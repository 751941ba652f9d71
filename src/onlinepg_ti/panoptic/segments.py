"""3D segments: a keyframe's 2D masks lifted with its depth (paper §3.2, "3D Gaussian Segments Initialization").

For keyframe i and mask id m, the pixels of m with valid depth, lifted to the world and voxelised (3 cm),
are segment S: we keep its sorted voxel keys, how many pixels fell in each voxel, its keyframe and its
pooled language feature z = the mean of the feature map over the mask (eq. 5's Phi, average pooling: every
pixel of the mask, depth or not, with equal weight; confidences do not enter z). Segments with fewer than
``min_pixels`` pixels or ``min_voxels`` voxels are dropped (boundary slivers and specks carry no evidence).
The Gaussians of a segment are those the mapper tagged with the same (keyframe, mask id).

``observe_keyframe`` also keeps what the window needs later, so a keyframe is read once: the depth and a
compact mask image at ``vis_stride`` (for visibility and containment tests), and the keyframe's share of the
local feature grid (eq. 9): per voxel the summed confidence and the mean feature (float16), computed once by
``kernels/grid_fuse.py`` and reused by every window that holds the keyframe.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np

from ..config import ClusteringConfig, GridConfig
from ..io.frame import Frame, Intrinsics
from ..io.priors import Priors
from .voxels import backproject, pack_keys


@dataclass
class Segment:
    keyframe: int  # keyframe number in the run (0, 1, ...)
    mask_id: int  # the 2D mask id in the keyframe's mask image
    compact_id: int  # 1..n: the mask's id in the observation's compact mask image
    keys: np.ndarray  # int64 sorted unique voxel keys
    counts: np.ndarray  # int32 pixels per voxel
    pixels: int  # pixels of the mask (all, with or without depth)
    feature: Optional[np.ndarray]  # float32 (D,) pooled language feature z, or None without features
    gaussians: Optional[np.ndarray] = None  # int64 indices into the Gaussian store (set when the window is built)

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
    # the keyframe's share of eq. 9, per voxel: sum of c and the mean feature sum(c f) / sum(c)
    vox_keys: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # sorted
    vox_conf: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    vox_mean: Optional[np.ndarray] = None  # float16 (voxels, Dp): D padded with zeros to the kernel block
    dim: int = 0  # D, the feature dimension (0 = no features)


def pool_keyframe_features(keys: np.ndarray, cells: np.ndarray, conf: np.ndarray, table: np.ndarray):
    """Eq. 9 for one keyframe: per voxel, C = sum c and F = sum c f / C over its pixels (Taichi kernel).

    Pixels are pooled per (voxel, feature cell) first, so the D-wide work is per pair, not per pixel.
    Returns (sorted voxel keys, C float32, F float16 (voxels, D)).
    """
    from onlinepg_ti.kernels.grid_fuse import BLOCK, pool_keyframe_kernel

    if len(keys) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros((0, table.shape[1]), np.float16)
    n_cells = len(table)
    order = np.lexsort((cells, keys))  # by voxel, then cell
    ks, cs = keys[order], cells[order]
    new = np.concatenate([[True], (ks[1:] != ks[:-1]) | (cs[1:] != cs[:-1])])
    pid = np.cumsum(new) - 1
    pconf = np.bincount(pid, weights=conf[order]).astype(np.float32)
    pkeys, pcells = keys[order][new], cells[order][new].astype(np.int32)
    vnew = np.concatenate([[True], pkeys[1:] != pkeys[:-1]])
    group_start = np.concatenate([np.flatnonzero(vnew), [len(pkeys)]]).astype(np.int32)
    vkeys = pkeys[vnew]
    D = table.shape[1]
    Dp = -(-D // BLOCK) * BLOCK
    if Dp == D and table.dtype == np.float32 and table.flags.c_contiguous:
        tab = table.reshape(-1)
    else:
        tab = np.zeros((n_cells, Dp), np.float32)
        tab[:, :D] = table
        tab = tab.reshape(-1)
    mean = np.empty(len(vkeys) * Dp, np.float16)
    pool_keyframe_kernel(group_start, pcells, pconf, tab, Dp, mean)
    vconf = np.add.reduceat(pconf, group_start[:-1]).astype(np.float32)
    return vkeys, vconf, mean.reshape(-1, Dp)  # D padded to a multiple of BLOCK with zeros (dropped later)


def observe_keyframe(keyframe: int, frame: Frame, priors: Optional[Priors], cfg: ClusteringConfig,
                     grid: GridConfig) -> KeyframeObservation:
    """Lift a keyframe's masks to 3D segments and pool its pixels for the local grids (see module): the masks'
    sizes and the visibility stride from ``cfg``, the voxels and the depth range from ``grid``."""
    H, W = frame.depth.shape
    s = cfg.visibility.stride
    masks = priors.masks if priors is not None and priors.masks is not None else np.zeros((H, W), np.int32)
    ids, compact = np.unique(masks, return_inverse=True)
    compact = compact.reshape(H, W).astype(np.int32)
    if ids[0] != 0:  # compact 0 must mean "no mask"
        compact += 1
        ids = np.concatenate([[0], ids])
    obs = KeyframeObservation(keyframe, frame.index, frame.stem, frame.pose.copy(), frame.intrinsics, s,
                              np.ascontiguousarray(frame.depth[::s, ::s], np.float32),
                              np.ascontiguousarray(compact[::s, ::s]))
    world, v, u = backproject(frame, grid.max_depth, grid.pixel_stride)
    if len(world) == 0:
        return obs
    keys = pack_keys(np.floor(world / grid.voxel_size).astype(np.int64))
    has_feat = priors is not None and priors.dim is not None
    table = conf = cell = None
    if has_feat:
        table, conf, cell = priors.pixel_lookup(v, u, H, W)
        keep = conf > 0
        # pool equal (voxel, cell) pairs: the D-wide work later is per pair, not per pixel
        obs.vox_keys, obs.vox_conf, obs.vox_mean = pool_keyframe_features(keys[keep], cell[keep], conf[keep], table)
        obs.dim = int(table.shape[1])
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
        if pixels_per_id[c] < cfg.segments.min_pixels or len(uk) < cfg.segments.min_voxels:
            continue
        z = None
        if feat_sum is not None and feat_n[c] > 0:
            z = feat_sum[c] / feat_n[c]
        obs.segments.append(Segment(keyframe, int(ids[c]), c, uk, cnt.astype(np.int32), int(pixels_per_id[c]), z))
    return obs
