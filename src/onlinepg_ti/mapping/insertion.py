"""Gaussian insertion: lift the part of a keyframe's depth that the current map does not explain.

Following SplaTAM (Keetha et al. 2024), which OnlinePG's mapper resembles: a depth pixel gets a new Gaussian
where the map's rendered silhouette is below 0.5, or where the observed surface lies in front of the
rendered one by more than ``depth_error_factor`` x the median depth error (new geometry in front of the
map). The issue's wording ("rendered depth in front of the observed depth") reads the other way round;
we keep SplaTAM's test, because a Gaussian inserted *behind* a rendered surface would never be seen.
New Gaussians are isotropic with sigma = stride * depth / f (the footprint of the pixels they stand for;
``edge_aware``: narrower next to depth edges), opacity 0.5 and the pixel's colour.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from .rasterizer import GaussianParams, RenderOutput, rendered_depth

INIT_OPACITY = 0.5  # SplaTAM
EDGE_ABS = 0.05  # metres: neighbouring depths further apart than max(EDGE_ABS, EDGE_REL x depth) are an edge
EDGE_REL = 0.03


def depth_jumps(depth: np.ndarray) -> np.ndarray:
    """Bool (H, W): pixels with a 4-neighbour whose depth differs by more than max(EDGE_ABS, EDGE_REL x the
    nearer depth): the two sides of every depth discontinuity (a slope below that per pixel is not one).
    Both depths must be valid (> 0): the border of a hole is not an edge here."""
    d = np.asarray(depth, np.float64)
    jump = np.zeros(d.shape, bool)
    far = lambda a, b: (a > 0) & (b > 0) & (np.abs(a - b) > np.maximum(EDGE_ABS, EDGE_REL * np.minimum(a, b)))
    across = far(d[:, 1:], d[:, :-1])  # between columns j and j + 1
    jump[:, 1:] |= across
    jump[:, :-1] |= across
    down = far(d[1:], d[:-1])  # between rows i and i + 1
    jump[1:] |= down
    jump[:-1] |= down
    return jump


def hole_fill_depth(depth: np.ndarray, max_depth: float = np.inf) -> np.ndarray:
    """A depth for the pixels without one (0): each connected hole (8-connected) gets the farthest valid
    depth on its one-pixel border, since what a depth sensor misses mostly lies behind what surrounds it
    (a projector's shadow beside an object, the view out of a window past the sensor's range). Holes with no
    valid border, or whose border is farther than ``max_depth``, stay 0; valid pixels are returned unchanged.
    Only for placing Gaussians where the images show something the depth does not: the guessed depths never
    enter a loss (the depth L1 skips invalid pixels)."""
    from scipy import ndimage

    d = np.asarray(depth, np.float32)
    hole = ~(d > 0)
    out = np.where(hole, 0.0, d).astype(np.float32)
    if not hole.any() or hole.all():
        return out
    label, n = ndimage.label(hole, structure=np.ones((3, 3), bool))
    ring = ~hole & ndimage.binary_dilation(hole, structure=np.ones((3, 3), bool))
    near = ndimage.grey_dilation(label, size=(3, 3))[ring]  # a hole the ring pixel touches (the largest label)
    far = np.zeros(n + 1, np.float32)
    np.maximum.at(far, near, d[ring])
    far[far > max_depth] = 0.0
    out[hole] = far[label[hole]]
    return out


@dataclass
class InsertionConfig:
    stride: int = 4  # keep every n-th depth pixel (in x and y) as a candidate
    silhouette: float = 0.5  # below this the map does not cover the pixel
    depth_error_factor: float = 50.0  # x median |rendered - observed| (SplaTAM)
    max_depth: float = 6.0  # metres; farther depth is not inserted


def unexplained_pixels(depth: np.ndarray, rendered: Optional[RenderOutput], cfg: InsertionConfig) -> np.ndarray:
    """Bool mask (H, W) of valid depth pixels the rendered map does not explain (SplaTAM's rule, see module).

    ``rendered`` is the map rendered at the keyframe's pose and full resolution (None for an empty map).
    """
    valid = (depth > 0) & (depth <= cfg.max_depth) & np.isfinite(depth)
    if rendered is None:
        return valid
    sil = rendered.alpha
    # the expected depth normalised by the silhouette: the depth of the surface the map shows at this pixel
    # (only pixels with sil >= cfg.silhouette use it: the others are unexplained anyway)
    rdepth = rendered_depth(rendered, "normalized", 1e-6)
    err = np.abs(rdepth - depth)
    covered = valid & (sil >= cfg.silhouette)
    med = float(np.median(err[covered])) if covered.any() else 0.0
    in_front = (rdepth > depth) & (err > cfg.depth_error_factor * med)
    return valid & ((sil < cfg.silhouette) | in_front)


def gaussians_from_depth(rgb: np.ndarray, depth: np.ndarray, pose: np.ndarray, fx: float, fy: float, cx: float,
                         cy: float, where: np.ndarray, stride: int,
                         masks: Optional[np.ndarray] = None,
                         edge_aware: bool = False) -> Tuple[GaussianParams, np.ndarray]:
    """New Gaussians at the stride-subsampled pixels of ``where``; returns (params, 2D mask id per Gaussian).

    rgb uint8 or float in [0, 1] (H, W, 3); depth metres; pose camera-to-world (OpenCV axes); ``masks`` the
    keyframe's instance mask (0 = none) at depth resolution, so each Gaussian remembers its 2D segment.
    sigma = footprint x depth / f with a footprint of ``stride`` pixels (the pixels the Gaussian stands for);
    ``edge_aware``: no more than the pixel distance to the nearest depth edge (``depth_jumps``) or invalid
    pixel, and 1 at least, so that a Gaussian next to a depth discontinuity does not spill over onto the
    surface on its other side, where its depth is wrong by the jump.
    """
    sub = np.zeros_like(where)
    sub[stride // 2::stride, stride // 2::stride] = True
    v, u = np.nonzero(where & sub)
    z = depth[v, u].astype(np.float64)
    cam = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], 1)
    world = cam @ pose[:3, :3].T + pose[:3, 3]
    col = rgb[v, u].astype(np.float32)
    if rgb.dtype == np.uint8:
        col /= 255.0
    footprint = np.full(len(z), float(stride))
    if edge_aware:  # no wider than the distance to the nearest depth edge or hole, one pixel at least
        import cv2

        free = ~(depth_jumps(depth) | ~(depth > 0))
        dist = cv2.distanceTransform(free.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        footprint = np.clip(dist[v, u], 1.0, float(stride))
    sigma = footprint * z / (0.5 * (fx + fy))
    n = len(z)
    log_scales = np.repeat(np.log(np.maximum(sigma, 1e-6))[:, None], 3, 1)
    quats = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (n, 1))
    logit = np.full(n, np.log(INIT_OPACITY / (1 - INIT_OPACITY)))
    mask_id = masks[v, u].astype(np.int32) if masks is not None else np.full(n, -1, np.int32)
    return GaussianParams.cast(world, log_scales, quats, logit, col), mask_id
