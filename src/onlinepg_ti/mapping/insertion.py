"""Gaussian insertion: lift the part of a keyframe's depth that the current map does not explain.

Following SplaTAM (Keetha et al. 2024), which OnlinePG's mapper resembles: a depth pixel gets a new Gaussian
where the map's rendered silhouette is below 0.5, or where the observed surface lies in front of the
rendered one by more than ``depth_error_factor`` x the median depth error (new geometry in front of the
map). The issue's wording ("rendered depth in front of the observed depth") reads the other way round;
we keep SplaTAM's test, because a Gaussian inserted *behind* a rendered surface would never be seen.
New Gaussians are isotropic with sigma = stride * depth / f (the footprint of the pixels they stand for),
opacity 0.5 and the pixel's colour.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from .rasterizer import GaussianParams, RenderOutput

INIT_OPACITY = 0.5  # SplaTAM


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
    # expected depth normalised by the silhouette: the depth of the surface the map shows at this pixel
    rdepth = np.where(sil > 1e-6, rendered.depth / np.maximum(sil, 1e-6), 0.0)
    err = np.abs(rdepth - depth)
    covered = valid & (sil >= cfg.silhouette)
    med = float(np.median(err[covered])) if covered.any() else 0.0
    in_front = (rdepth > depth) & (err > cfg.depth_error_factor * med)
    return valid & ((sil < cfg.silhouette) | in_front)


def gaussians_from_depth(rgb: np.ndarray, depth: np.ndarray, pose: np.ndarray, fx: float, fy: float, cx: float,
                         cy: float, where: np.ndarray, stride: int,
                         masks: Optional[np.ndarray] = None) -> Tuple[GaussianParams, np.ndarray]:
    """New Gaussians at the stride-subsampled pixels of ``where``; returns (params, 2D mask id per Gaussian).

    rgb uint8 or float in [0, 1] (H, W, 3); depth metres; pose camera-to-world (OpenCV axes); ``masks`` the
    keyframe's instance mask (0 = none) at depth resolution, so each Gaussian remembers its 2D segment.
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
    sigma = stride * z / (0.5 * (fx + fy))
    n = len(z)
    log_scales = np.repeat(np.log(np.maximum(sigma, 1e-6))[:, None], 3, 1)
    quats = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (n, 1))
    logit = np.full(n, np.log(INIT_OPACITY / (1 - INIT_OPACITY)))
    mask_id = masks[v, u].astype(np.int32) if masks is not None else np.full(n, -1, np.int32)
    return GaussianParams.cast(world, log_scales, quats, logit, col), mask_id
