"""Sensor-depth culling of a view's Gaussians before it is optimised (``mapping.cull.depth``).

A keyframe's depth says where its rays stop. A Gaussian lying wholly behind the observed surface, with room
to spare, is one the sensor could not see from there: it belongs to another room or the far side of an
object. Rendered anyway, it costs compositing work wherever the surface in front is not yet opaque (in a
1000-frame apartment most of what a late view touches sits behind walls, and nearly all of it is reached by
the walk through not-quite-saturated walls), and it lets the loss explain a view's colour with what is
behind its surfaces. Leaving it out of that view's renders makes the per-view load follow what the view
observes instead of how much map lies behind it, and the see-through shows up in the loss, which then asks
for more opaque surfaces. The test is conservative, since a wrong cull hides a visible Gaussian:

- the Gaussian's centre must project inside the image, in front of the camera;
- its footprint (3 sigma of its largest axis, in pixels) must fit in a test box: the smallest of the boxes
  ``window``, then half-widths doubling (9, 17, 33), up to ``max_window`` pixels wide, whose half-width covers
  it (a fixed box would leave out every Gaussian a little wider than it, and those are most of what a late
  view walks through behind its walls); larger ones are kept;
- the observed depth is the *largest* valid one over that box around that pixel; the
  centre pixel and at least ``min_valid`` of the box must have valid depth, or the box makes no claim (a hole
  in the depth may be a surface too far or too dark for the sensor, behind which nothing is known; isolated
  dropouts, 1-3 % of the pixels of our synthetic and Redwood frames at half resolution, must not veto every
  box, which they would if any invalid pixel did);
- its near side (centre depth minus 3 sigma) must lie behind that depth by more than
  max(``margin``, ``margin_rel`` x depth).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..raster.rasterizer import Camera, GaussianParams


@dataclass
class DepthCullConfig:
    margin: float = 0.10  # metres behind the observed surface ...
    margin_rel: float = 0.05  # ... or this share of its depth, whichever is larger
    window: int = 9  # pixels (at the optimisation resolution): the smallest box whose farthest depth is tested
    min_valid: float = 0.5  # share of the box that must have valid depth for it to make a claim
    max_window: int = 33  # the widest box (the boxes double from ``window``); = window: one fixed box


def box_sizes(window: int, max_window: int) -> list:
    """The test boxes, narrowest first: half-widths doubling from window's (9, 17, 33, ...; 1, 3, 5, 9, ...)
    while the box is no wider than max_window."""
    half = int(window) // 2
    sizes = [2 * half + 1]
    while 2 * max(2 * half, half + 1) + 1 <= max_window:
        half = max(2 * half, half + 1)
        sizes.append(2 * half + 1)
    return sizes


def centre_pixels(g: GaussianParams, cam: Camera) -> tuple:
    """Per Gaussian centre at ``cam``: its depth z, that depth with 1 where it is not in front (safe to divide
    by), its pixel (u, v) rounded, and whether it lands in the image in front of the camera (the culls test
    a Gaussian at its centre's pixel)."""
    R, t = cam.world_to_camera()
    pc = g.means.astype(np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
    z = pc[:, 2]
    front = z > cam.near
    zs = np.where(front, z, 1.0)
    u = np.round(pc[:, 0] / zs * cam.fx + cam.cx)
    v = np.round(pc[:, 1] / zs * cam.fy + cam.cy)
    on = front & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    return z, zs, u, v, on


def behind_observed_depth(g: GaussianParams, cam: Camera, depth: np.ndarray,
                          cfg: DepthCullConfig = DepthCullConfig()) -> np.ndarray:
    """Bool (N,): the Gaussians lying wholly behind the surface ``depth`` (H, W, metres, 0 = invalid) shows at
    ``cam`` (the rules in the module docstring)."""
    import cv2

    n = len(g)
    if n == 0:
        return np.zeros(0, bool)
    valid = (depth > 0) & np.isfinite(depth)
    observed = np.where(valid, depth, 0).astype(np.float32)
    valid_f = valid.astype(np.float32)
    z, zs, u, v, on = centre_pixels(g, cam)
    ext = 3.0 * np.exp(g.log_scales.astype(np.float64).max(axis=1))
    ext_px = ext * 0.5 * (cam.fx + cam.fy) / zs
    d = np.full(n, np.inf)
    todo = on.copy()
    for w in box_sizes(cfg.window, cfg.max_window):  # each Gaussian tested once, in the narrowest box it fits
        sel = todo & (ext_px <= w // 2)
        if not sel.any():
            continue
        todo &= ~sel
        far = cv2.dilate(observed, np.ones((w, w), np.uint8), borderType=cv2.BORDER_REPLICATE)
        share = cv2.blur(valid_f, (w, w), borderType=cv2.BORDER_REPLICATE)
        far = np.where(valid & (share >= cfg.min_valid - 1e-6), far, np.inf)
        d[sel] = far[v[sel].astype(np.int64), u[sel].astype(np.int64)]
    return np.isfinite(d) & (z - ext > d + np.maximum(cfg.margin, cfg.margin_rel * d))


def behind_centre_depth(g: GaussianParams, cam: Camera, depth: np.ndarray,
                        cfg: DepthCullConfig = DepthCullConfig()) -> np.ndarray:
    """Bool (N,): the Gaussians whose near side (centre depth minus 3 sigma of the largest axis) lies behind
    the observed depth at their centre's pixel by more than max(``margin``, ``margin_rel`` x depth).

    A diagnostic, not a cull: it tests one pixel where ``behind_observed_depth`` tests the farthest depth of
    a box around the whole footprint, so a Gaussian beside a depth edge (a doorway, an object's outline) can
    pass it and still show through the edge. It tells how much of what a view composites sits behind the
    surface the sensor sees there (``bench keyframe``'s view loads)."""
    z, zs, u, v, on = centre_pixels(g, cam)
    out = np.zeros(len(g), bool)
    if not on.any():
        return out
    ui, vi = u[on].astype(np.int64), v[on].astype(np.int64)
    d = np.asarray(depth, np.float64)[vi, ui]
    ext = 3.0 * np.exp(g.log_scales[on].astype(np.float64).max(axis=1))
    ok = (d > 0) & np.isfinite(d)
    out[np.nonzero(on)[0]] = ok & (z[on] - ext > np.where(ok, d, 0) + np.maximum(cfg.margin, cfg.margin_rel * d))
    return out
