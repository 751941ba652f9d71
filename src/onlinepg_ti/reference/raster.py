"""Float64 numpy reference of the Gaussian splat rasterizer: the oracle for the Taichi kernels.

Brute force: every visible Gaussian is tested at every pixel of every tile its footprint touches (the same
tile rule as the kernels, so the two agree exactly, not only within 3 sigma), front to back in depth order.
Constants (``kernels/constants.py``) are the published ones (graphdeco / gsplat): eps2d 0.3, alpha in
[1/255, 0.99], stop when the transmittance would drop below 1e-4, radius ceil(3 sqrt(lambda_max)), 16x16 tiles,
x/z and y/z clamped to 1.3 tan(fov/2) inside the Jacobian. Pixel (u, v) sits at image coordinates (u, v): the OpenCV convention of
our intrinsics (cx = (W - 1) / 2 for a centred camera).

Parameters are stored raw: ``means`` (N, 3) world, ``log_scales`` (N, 3), ``quats`` (N, 4) as (w, x, y, z)
(normalised on use), ``opacity_logits`` (N,) (sigma = sigmoid), ``colors`` (N, 3) linear RGB.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from ..kernels.constants import (ALPHA_MAX, ALPHA_MIN, BIN, EPS2D, FOV_CLAMP, LAMBDA_FLOOR, MEDIAN_T,  # noqa: F401
                                 SPLAT_DEPTHS, SURFACE_BAND, SURFACE_BAND_REL, T_MIN, TILE)
from ..raster.camera import Camera  # the oracle renders through the rasterizer's camera


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions (w, x, y, z), any norm -> (N, 3, 3) rotation matrices."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def project_reference(means, log_scales, quats, cam: Camera) -> dict:
    """EWA projection: 2D means, conics (a, b, c), depths, radii, tile rectangles, visibility, and each
    Gaussian's depth slope (``depth_slope``, for splat_depth="affine")."""
    means = np.asarray(means, np.float64)
    R, t = cam.world_to_camera()
    p = means @ R.T + t
    x, y, z = p.T
    zs = np.where(z > 0, z, 1.0)
    lim_x = FOV_CLAMP * 0.5 * cam.width / cam.fx
    lim_y = FOV_CLAMP * 0.5 * cam.height / cam.fy
    tx = np.clip(x / zs, -lim_x, lim_x) * zs
    ty = np.clip(y / zs, -lim_y, lim_y) * zs
    N = len(means)
    J = np.zeros((N, 2, 3))
    J[:, 0, 0] = cam.fx / zs
    J[:, 0, 2] = -cam.fx * tx / zs ** 2
    J[:, 1, 1] = cam.fy / zs
    J[:, 1, 2] = -cam.fy * ty / zs ** 2
    Rq = quat_to_rotmat(np.asarray(quats, np.float64))
    S = np.exp(np.asarray(log_scales, np.float64))
    M = Rq * S[:, None, :]
    cov3 = M @ M.transpose(0, 2, 1)
    T = J @ R
    cov2 = T @ cov3 @ T.transpose(0, 2, 1)
    a = cov2[:, 0, 0] + EPS2D
    b = cov2[:, 0, 1]
    c = cov2[:, 1, 1] + EPS2D
    det = a * c - b * b
    dets = np.where(det > 0, det, 1.0)
    conic = np.stack([c / dets, -b / dets, a / dets], 1)
    mid = 0.5 * (a + c)
    lam = mid + np.sqrt(np.maximum(LAMBDA_FLOOR, mid * mid - det))
    radius = np.ceil(3.0 * np.sqrt(lam))
    mean2d = np.stack([cam.fx * x / zs + cam.cx, cam.fy * y / zs + cam.cy], 1)
    tiles_x = (cam.width + TILE - 1) // TILE
    tiles_y = (cam.height + TILE - 1) // TILE
    rect = np.stack([
        np.clip(np.floor((mean2d[:, 0] - radius) / TILE), 0, tiles_x),
        np.clip(np.floor((mean2d[:, 1] - radius) / TILE), 0, tiles_y),
        np.clip(np.floor((mean2d[:, 0] + radius) / TILE) + 1, 0, tiles_x),
        np.clip(np.floor((mean2d[:, 1] + radius) / TILE) + 1, 0, tiles_y),
    ], 1).astype(np.int64)
    visible = (z > cam.near) & (det > 0) & (rect[:, 2] > rect[:, 0]) & (rect[:, 3] > rect[:, 1])
    radius = np.where(visible, radius, 0)
    slope = depth_slope(conic, T, cov3, R[2])
    return dict(mean2d=mean2d, conic=conic, depth=z, radius=radius.astype(np.int64), rect=rect, visible=visible,
                slope=slope)


def depth_slope(conic: np.ndarray, T: np.ndarray, cov3: np.ndarray, w_z: np.ndarray) -> np.ndarray:
    """(N, 2) screen-space depth slopes g: E[z | pixel] = z + g . (pixel - mean2d) under the EWA linearisation.

    The camera-space Gaussian pushed through the local affine projection u = J p is jointly Gaussian in (u, z)
    with Cov(u) = Sigma' (the 2D covariance) and Cov(u, z) = J Sigma_c e_z = T Sigma w_z (T = J W, w_z the
    world-to-camera rotation's last row), so the conditional mean's slope is g = Sigma'^-1 T Sigma w_z (the
    conic times that). Our choice: Sigma' includes eps2d, as the conic the pixels are weighted with does, which
    flattens the slope of a splat thinner than a pixel and bounds it for one seen edge-on: at a pixel where
    the conic's power is P, |g . d| <= sqrt(-2 P) sigma_z (Cauchy-Schwarz and the Schur complement), so at most
    3.33 sigma_z wherever alpha >= 1/255. For a flat Gaussian on a plane this is
    the plane's depth to first order (exact at the centre, a ray-plane intersection in the linearised camera).
    """
    s = np.einsum("nij,njk,k->ni", T, cov3, w_z)
    a, b, c = conic[:, 0], conic[:, 1], conic[:, 2]
    return np.stack([a * s[:, 0] + b * s[:, 1], b * s[:, 0] + c * s[:, 1]], 1)


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def bins_meeting_ellipse(mean2d: np.ndarray, conic: np.ndarray, lim: np.ndarray, bins: np.ndarray) -> np.ndarray:
    """For pairs (Gaussian i, bin bx, by) as rows of ``bins`` (K, 3), whether some pixel centre (u, v) of the
    bin has d^T Q d <= lim[i], d = (u, v) - mean2d[i], Q = [[a, b], [b, c]] its conic: brute force over the
    bin's BIN x BIN pixels, float64. The kernels' box minimum (``kernels/binning.py``) keeps a superset."""
    i, bx, by = bins[:, 0], bins[:, 1], bins[:, 2]
    off = np.arange(BIN, dtype=np.float64)
    dx = (bx[:, None] * BIN + off[None] - mean2d[i, 0:1].astype(np.float64))[:, None, :]  # (K, 1, BIN)
    dy = (by[:, None] * BIN + off[None] - mean2d[i, 1:2].astype(np.float64))[:, :, None]  # (K, BIN, 1)
    a, b, c = (conic[i, k].astype(np.float64)[:, None, None] for k in range(3))
    q = a * dx * dx + 2.0 * b * dx * dy + c * dy * dy
    return q.reshape(len(bins), -1).min(1) <= lim[i].astype(np.float64)


def surface_depth_band(w: np.ndarray, z: np.ndarray, median: np.ndarray, band: float = SURFACE_BAND,
                       band_rel: float = SURFACE_BAND_REL) -> np.ndarray:
    """The depth of the surface a pixel's median depth lies on: sum w_i z_i / sum w_i over the Gaussians i it
    composites with |z_i - median| <= max(band, band_rel median); 0 where the pixel has no median (0).

    ``w`` (K, P) and ``z`` (K, P): the compositing weights alpha_i T_i and depths of K Gaussians at P pixels (0
    weight where one is not composited), ``median`` (P,). Not an equation of the paper (it says nothing of
    how depth is read): our reading. The median picks one surface where a pixel blends two at a depth edge;
    averaging that surface's Gaussians, not one of them, also averages the noise each carries, as the
    normalized reading does away from edges, without its blend across them."""
    lim = np.maximum(band, band_rel * median)[None]
    on = (w > 0) & (np.abs(z - median[None]) <= lim)
    sw = np.where(on, w, 0.0).sum(0)
    sz = np.where(on, w * z, 0.0).sum(0)
    return np.where((median > 0) & (sw > 0), sz / np.where(sw > 0, sw, 1.0), 0.0)


def render_reference(means, log_scales, quats, opacity_logits, colors, cam: Camera,
                     features: Optional[np.ndarray] = None, background: Optional[np.ndarray] = None,
                     splat_depth: str = "centre", surface_band: Optional[tuple] = None) -> dict:
    """Brute-force front-to-back compositing. Returns ``color`` (H, W, 3), ``depth`` (H, W) = sum w_i z_i
    (z_i the Gaussian's depth at the pixel: its centre's, or with ``splat_depth="affine"`` z + g . d),
    ``alpha`` (H, W), ``T`` (final transmittance), ``n_contrib`` (H, W), ``median`` (H, W), the depth of
    the Gaussian that takes T across MEDIAN_T (0 where T stays above it), ``median_id`` (H, W) that
    Gaussian's index (-1), ``features`` (H, W, F) if given, and with ``surface_band`` = (band, band_rel)
    ``surface`` (H, W), ``surface_depth_band`` of each pixel's composited Gaussians."""
    if splat_depth not in SPLAT_DEPTHS:
        raise ValueError(f"splat_depth must be one of {SPLAT_DEPTHS}, got {splat_depth!r}")
    pr = project_reference(means, log_scales, quats, cam)
    slope = pr["slope"] if splat_depth == "affine" else np.zeros((len(pr["depth"]), 2))
    H, W = cam.height, cam.width
    vv, uu = np.mgrid[0:H, 0:W]
    tile_x, tile_y = uu // TILE, vv // TILE
    op = sigmoid(np.asarray(opacity_logits, np.float64))
    vals = [np.asarray(colors, np.float64), pr["depth"][:, None]]
    if features is not None:
        vals.append(np.asarray(features, np.float64))
    vals = np.concatenate(vals, 1)
    K = vals.shape[1]
    out = np.zeros((H, W, K))
    T = np.ones((H, W))
    done = np.zeros((H, W), bool)
    n_contrib = np.zeros((H, W), np.int64)
    median = np.zeros((H, W))
    median_id = np.full((H, W), -1, np.int64)
    order = np.nonzero(pr["visible"])[0]
    order = order[np.argsort(pr["depth"][order], kind="stable")]
    layers = []  # (pixels, w, z) per composited Gaussian, for the surface depth
    for g in order:
        x0, y0, x1, y1 = pr["rect"][g]
        m = (tile_x >= x0) & (tile_x < x1) & (tile_y >= y0) & (tile_y < y1) & ~done
        if not m.any():
            continue
        a, b, c = pr["conic"][g]
        dx = uu[m] - pr["mean2d"][g, 0]
        dy = vv[m] - pr["mean2d"][g, 1]
        power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
        alpha = np.minimum(ALPHA_MAX, op[g] * np.exp(power))
        ok = (power <= 0) & (alpha >= ALPHA_MIN)
        Tm = T[m]
        test_T = Tm * (1 - alpha)
        stop = ok & (test_T < T_MIN)
        add = ok & ~stop
        idx = np.nonzero(m)
        d = done[idx]
        d[stop] = True
        done[idx] = d
        w = np.where(add, alpha * Tm, 0.0)
        cross = add & (Tm > MEDIAN_T) & (test_T <= MEDIAN_T)
        z_px = pr["depth"][g] + slope[g, 0] * dx + slope[g, 1] * dy
        median[idx[0][cross], idx[1][cross]] = z_px[cross]
        median_id[idx[0][cross], idx[1][cross]] = g
        vals_px = np.repeat(vals[g][None], len(dx), 0)
        vals_px[:, 3] = z_px
        out[idx] += w[:, None] * vals_px
        if surface_band is not None:
            layers.append((np.ravel_multi_index(idx, (H, W)), w, z_px))
        T[idx] = np.where(add, test_T, Tm)
        n_contrib[idx] += add
    color = out[..., :3]
    if background is not None:
        color = color + T[..., None] * np.asarray(background, np.float64)
    res = dict(color=color, depth=out[..., 3], alpha=1 - T, T=T, n_contrib=n_contrib, median=median,
               median_id=median_id)
    if features is not None:
        res["features"] = out[..., 4:]
    if surface_band is not None:
        wk = np.zeros((max(len(layers), 1), H * W))
        zk = np.zeros_like(wk)
        for k, (pix, w, z) in enumerate(layers):
            wk[k, pix], zk[k, pix] = w, z
        res["surface"] = surface_depth_band(wk, zk, median.ravel(), *surface_band).reshape(H, W)
    return res
