"""Gaussian insertion: lift the part of a keyframe's depth that the current map does not explain.

Following SplaTAM (Keetha et al. 2024), which OnlinePG's mapper resembles: a depth pixel gets a new Gaussian
where the map's rendered silhouette is below 0.5, or where the observed surface lies in front of the
rendered one by more than ``depth_error_factor`` x the median depth error (new geometry in front of the
map). The issue's wording ("rendered depth in front of the observed depth") reads the other way round;
we keep SplaTAM's test, because a Gaussian inserted *behind* a rendered surface would never be seen.
New Gaussians get sigma = stride * depth / f (the footprint of the pixels they stand for; ``edge_aware``:
narrower next to depth edges), opacity 0.5 and the pixel's colour. ``shape``: "isotropic" (SplaTAM, and
the issue's wording) or "surface" (our default): laid flat on the plane fitted to the depth around the
pixel (``surface_frames``), SURFACE_THICKNESS thick, and stretched along the view's tilt so that the
keyframe sees the same footprint, but no further than its surface reaches there (``tilt_stretch``). A
sphere on a surface sticks out of it by its radius wherever that surface is seen at an angle, at every
silhouette and in every later view from the side; a flat one does not (docs/mapping.md has the measured
difference: on the real Redwood frames keyframe depth 1.89 -> 1.47 cm).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Optional, Tuple

import numpy as np

from ..raster.rasterizer import GaussianParams, RenderOutput, rendered_depth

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


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) proper rotations -> (N, 4) unit quaternions (w, x, y, z), w >= 0 (scipy's conversion)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, np.float64)
    if not len(R):
        return np.zeros((0, 4))
    xyzw = Rotation.from_matrix(R).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], 1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


INSERT_SHAPES = ("surface", "isotropic")  # gaussians_from_depth's shapes
INSERT_DEPTHS = ("pixel", "plane")  # ... and where along its ray a new Gaussian sits
SURFACE_THICKNESS = 0.3  # a surface Gaussian's normal axis, as a share of its in-plane sigma
MAX_TILT_STRETCH = 3.0  # its in-plane axis along the view's tilt is stretched by 1 / cos(tilt), at most this
MIN_PLANE_PIXELS = 6  # a surface_frames fit needs this many box pixels on the surface ...
MAX_PLANE_THICKNESS = 0.5  # ... and its thinnest variance below this share of the next


class PlaneFit(NamedTuple):
    """Per pixel, the least-squares plane through the back-projected pixels of its box on its own surface."""
    mean: np.ndarray  # (N, 3) camera-space centroid of those pixels
    evals: np.ndarray  # (N, 3) variances along the axes, ascending
    evecs: np.ndarray  # (N, 3, 3) the axes as columns; column 0 is the normal (either sign)
    count: np.ndarray  # (N,) how many box pixels are on the surface


def plane_fits(depth: np.ndarray, v: np.ndarray, u: np.ndarray, fx: float, fy: float, cx: float, cy: float,
               radius: int) -> PlaneFit:
    """Per pixel (v, u): PCA of the back-projected pixels of its (2 radius + 1)^2 box that lie on its own
    surface (depth within max(EDGE_ABS, EDGE_REL x depth) of the pixel's: ``depth_jumps``' test)."""
    d = np.asarray(depth, np.float32)
    n = len(v)
    r = np.arange(-radius, radius + 1)
    pad = np.pad(d, radius)  # 0 = invalid outside the image
    z = pad[(v + radius)[:, None, None] + r[None, :, None], (u + radius)[:, None, None] + r[None, None, :]]
    z = z.reshape(n, -1)
    z0 = d[v, u][:, None]
    w = ((z > 0) & (np.abs(z - z0) <= np.maximum(EDGE_ABS, EDGE_REL * z0))).astype(np.float32)
    # camera coordinates of the box pixels, relative to the centre pixel's ray offsets (float32: 81 x N)
    ox = np.broadcast_to(np.tile(r, len(r)).astype(np.float32) / fx, z.shape)
    oy = np.broadcast_to(np.repeat(r, len(r)).astype(np.float32) / fy, z.shape)
    x = (((u - cx) / fx).astype(np.float32)[:, None] + ox) * z
    y = (((v - cy) / fy).astype(np.float32)[:, None] + oy) * z
    cnt = w.sum(1)
    inv = 1.0 / np.maximum(cnt, 1.0)
    cols = (x, y, z)
    mean = [(c * w).sum(1) * inv for c in cols]
    dev = [(c - m[:, None]) * w for c, m in zip(cols, mean)]
    cov = np.empty((n, 3, 3), np.float64)
    for i in range(3):
        for j in range(i, 3):
            cov[:, i, j] = cov[:, j, i] = np.einsum("nk,nk->n", dev[i], dev[j]) * inv
    evals, evecs = np.linalg.eigh(cov)
    return PlaneFit(np.stack(mean, 1).astype(np.float64), evals, evecs, cnt)


def plane_ok(fit: PlaneFit) -> np.ndarray:
    """Where a fit resolves a plane: at least MIN_PLANE_PIXELS pixels on the surface, and thin (its thinnest
    spread below MAX_PLANE_THICKNESS of the next); at long range the sensor's noise swamps a small box."""
    return (fit.count >= MIN_PLANE_PIXELS) & (fit.evals[:, 0] < MAX_PLANE_THICKNESS * fit.evals[:, 1])


def surface_frames(depth: np.ndarray, v: np.ndarray, u: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                   radius: int, fit: Optional[PlaneFit] = None) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel (v, u): a plane fitted by least squares (PCA) to the back-projected pixels of its
    (2 radius + 1)^2 box that lie on its own surface (``plane_fits``; pass ``fit`` to reuse one). Returns
    (frames (N, 3, 3): camera-space columns [the ray's direction within the plane, across it, the normal
    towards the camera]; cos (N,) of the angle between the normal and the pixel's ray; ok (N,): ``plane_ok``,
    where the normal is not noise)."""
    if fit is None:
        fit = plane_fits(depth, v, u, fx, fy, cx, cy, radius)
    n = len(v)
    normal = fit.evecs[:, :, 0]
    ray = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones(n)], 1)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    normal *= np.where((normal * ray).sum(1) > 0, -1.0, 1.0)[:, None]  # towards the camera
    cos = np.clip(-(normal * ray).sum(1), 0.0, 1.0)
    ok = plane_ok(fit)
    along = ray - (ray * normal).sum(1, keepdims=True) * normal  # the ray's component within the plane
    norm = np.linalg.norm(along, axis=1, keepdims=True)
    other = np.cross(normal, np.where(np.abs(normal[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]]))
    other /= np.linalg.norm(other, axis=1, keepdims=True)
    along = np.where(norm > 1e-6, along / np.maximum(norm, 1e-12), other)  # facing the ray: any in-plane axis
    across = np.cross(normal, along)
    return np.stack([along, across, normal], 2), cos, ok


def plane_depth(depth: np.ndarray, v: np.ndarray, u: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                fit: PlaneFit) -> np.ndarray:
    """Per pixel, the depth at which its ray meets the plane fitted around it: its sensor noise averaged over
    the box (``insert_depth="plane"``; our choice, not SplaTAM's, which places a Gaussian at its pixel's own
    depth). Where the fit resolves no plane (``plane_ok`` False, but MIN_PLANE_PIXELS on the surface) the
    plane through the centroid facing the ray. Why: a Gaussian stands for stride^2 pixels; at its pixel's
    depth one pixel's noise is baked into all of them (the room's noise is 1.4 cm at 3 m), and the few
    iterations per keyframe do not average it out. A planar surface's depth is unchanged. The result stays
    within the same-surface band max(EDGE_ABS, EDGE_REL x depth) of the pixel's own depth; pixels with fewer
    than MIN_PLANE_PIXELS on their surface keep it."""
    z = np.asarray(depth, np.float64)[v, u]
    n = len(z)
    ray = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones(n)], 1)
    normal = fit.evecs[:, :, 0].copy()
    flat = plane_ok(fit)
    normal[~flat] = ray[~flat] / np.linalg.norm(ray[~flat], axis=1, keepdims=True)
    along = (normal * ray).sum(1)
    t = (normal * fit.mean).sum(1) / np.where(np.abs(along) > 1e-9, along, 1e-9)
    band = np.maximum(EDGE_ABS, EDGE_REL * z)
    out = np.clip(t, z - band, z + band)
    return np.where((fit.count >= MIN_PLANE_PIXELS) & np.isfinite(out), out, z)


def edge_distance(depth: np.ndarray) -> np.ndarray:
    """Per pixel, its distance in pixels to the nearest depth edge (``depth_jumps``) or pixel without depth."""
    import cv2

    free = ~(depth_jumps(depth) | ~(depth > 0))
    return cv2.distanceTransform(free.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def tilt_stretch(cos: np.ndarray, sigma: np.ndarray, cam: np.ndarray, along: np.ndarray, fx: float, fy: float,
                 edge_dist: Optional[np.ndarray], clearance: float) -> np.ndarray:
    """How much a surface Gaussian's in-plane axis along the view's tilt is stretched: 1 / cos(tilt), so that
    its keyframe sees the isotropic footprint, at most MAX_TILT_STRETCH.

    ``clearance`` > 0: also no more than keeps the points ``clearance`` sigmas out along that axis (``along``,
    camera frame, from the mean ``cam``) within ``edge_dist`` pixels of the Gaussian's own pixel in the
    keyframe, its distance to the nearest depth edge or hole; 1 at least. Exact under perspective: the point
    t out towards the camera projects B t / (z (z - t |a_z|)) pixels away, B = |(fx (a_x z - a_z x),
    fy (a_y z - a_z y))|, which is edge_dist at t = edge_dist z^2 / (B + edge_dist z |a_z|). Why: a wall seen
    at a grazing angle ends at a depth edge; past it, a stretched Gaussian lies on the wall's plane extended,
    far behind in depth, where every later view through the opening sees it (docs/mapping.md, the apartment).
    """
    stretch = np.minimum(1.0 / np.maximum(cos, 1e-6), MAX_TILT_STRETCH)
    if clearance > 0 and edge_dist is not None:
        x, y, z = cam[:, 0], cam[:, 1], cam[:, 2]
        ax, ay, az = along[:, 0], along[:, 1], along[:, 2]
        b = np.hypot(fx * (ax * z - az * x), fy * (ay * z - az * y))
        t = edge_dist * z ** 2 / np.maximum(b + edge_dist * z * np.abs(az), 1e-12)
        stretch = np.minimum(stretch, np.maximum(t / (clearance * np.maximum(sigma, 1e-12)), 1.0))
    return stretch


def gaussians_from_depth(rgb: np.ndarray, depth: np.ndarray, pose: np.ndarray, fx: float, fy: float, cx: float,
                         cy: float, where: np.ndarray, stride: int,
                         masks: Optional[np.ndarray] = None, *, edge_aware: bool, shape: str,
                         stretch_clearance: float, depth_at: str) -> Tuple[GaussianParams, np.ndarray]:
    """New Gaussians at the stride-subsampled pixels of ``where``; returns (params, 2D mask id per Gaussian).

    rgb uint8 or float in [0, 1] (H, W, 3); depth metres; pose camera-to-world (OpenCV axes); ``masks`` the
    keyframe's instance mask (0 = none) at depth resolution, so each Gaussian remembers its 2D segment. The
    shape settings have no defaults here: they are ``mapping.insert_*`` (config.py), passed by the mapper.
    sigma = footprint x depth / f with a footprint of ``stride`` pixels (the pixels the Gaussian stands for);
    ``edge_aware``: no more than the pixel distance to the nearest depth edge (``depth_jumps``) or invalid
    pixel, and 1 at least, so that a Gaussian next to a depth discontinuity does not spill over onto the
    surface on its other side, where its depth is wrong by the jump. ``shape``: see the module; a "surface"
    Gaussian whose pixel has no plane (``surface_frames``' ok) stays isotropic. Its frame is fitted in a box
    of radius max(stride, 2) px (9 x 9 at the default stride). ``stretch_clearance`` > 0: see
    ``tilt_stretch``. ``depth_at``: "pixel", the pixel's own depth (SplaTAM), or "plane", where its ray meets
    the plane fitted in that box (``plane_depth``).
    """
    if shape not in INSERT_SHAPES:
        raise ValueError(f"insertion shape must be one of {', '.join(INSERT_SHAPES)}, got {shape!r}")
    if depth_at not in INSERT_DEPTHS:
        raise ValueError(f"insertion depth must be one of {', '.join(INSERT_DEPTHS)}, got {depth_at!r}")
    sub = np.zeros_like(where)
    sub[stride // 2::stride, stride // 2::stride] = True
    v, u = np.nonzero(where & sub)
    radius = max(stride, 2)
    fit = None
    if len(v) and (shape == "surface" or depth_at == "plane"):
        fit = plane_fits(depth, v, u, fx, fy, cx, cy, radius)
    z = depth[v, u].astype(np.float64)
    if depth_at == "plane" and fit is not None:
        z = plane_depth(depth, v, u, fx, fy, cx, cy, fit)
    cam = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], 1)
    world = cam @ pose[:3, :3].T + pose[:3, 3]
    col = rgb[v, u].astype(np.float32)
    if rgb.dtype == np.uint8:
        col /= 255.0
    footprint = np.full(len(z), float(stride))
    edge_dist = None
    if edge_aware or (shape == "surface" and stretch_clearance > 0):
        edge_dist = edge_distance(depth)[v, u]
    if edge_aware:  # no wider than the distance to the nearest depth edge or hole, one pixel at least
        footprint = np.clip(edge_dist, 1.0, float(stride))
    sigma = footprint * z / (0.5 * (fx + fy))
    n = len(z)
    log_scales = np.repeat(np.log(np.maximum(sigma, 1e-6))[:, None], 3, 1)
    quats = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (n, 1))
    if shape == "surface" and n:
        frames, cos, ok = surface_frames(depth, v, u, fx, fy, cx, cy, radius, fit)
        stretch = tilt_stretch(cos, sigma, cam, frames[:, :, 0], fx, fy, edge_dist, stretch_clearance)
        world_frames = np.einsum("ij,njk->nik", pose[:3, :3], frames)
        quats[ok] = rotmat_to_quat(world_frames[ok])
        ls = np.log(np.maximum(sigma, 1e-6))
        log_scales[ok, 0] = ls[ok] + np.log(stretch[ok])
        log_scales[ok, 2] = ls[ok] + np.log(SURFACE_THICKNESS)
    logit = np.full(n, np.log(INIT_OPACITY / (1 - INIT_OPACITY)))
    mask_id = masks[v, u].astype(np.int32) if masks is not None else np.full(n, -1, np.int32)
    return GaussianParams.cast(world, log_scales, quats, logit, col), mask_id
