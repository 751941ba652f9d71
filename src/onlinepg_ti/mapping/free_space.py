"""Free-space pruning (``mapping.prune.free_space``): Gaussians a keyframe's depth sees through.

The counterpart of ``depth_cull.py``. Where a keyframe's rays pass a Gaussian's centre and stop well behind
it, the Gaussian floats in space that keyframe saw empty. The apartment's worst depth ghosts are such
Gaussians: inserted beside a depth edge, their centres end 1-2 px past it in their own keyframe, metres in
front of the far surface seen there, and a later view from the side sees them against it
(``tools/depth_ghosts.py``, docs/mapping.md). Their own keyframe's loss barely notices: they overhang the
silhouette by a pixel or two. The test, on the keyframe's full-resolution depth (a reduced pixel averages
the two sides of an edge), is conservative, since a wrong prune removes a surface:

- the centre must project inside the image, in front of the camera;
- the observed depth is the *nearest* valid one of the 3 x 3 pixels around the centre's pixel, all 9 valid
  (a centre on the first pixel past an edge, or beside a hole, makes no claim);
- the Gaussian's far side (centre depth plus 3 sigma of its largest axis) must lie in front of that depth by
  more than max(``margin``, ``margin_rel`` x depth).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .depth_cull import centre_pixels
from ..raster.rasterizer import Camera, GaussianParams


@dataclass
class FreeSpaceConfig:
    margin: float = 0.10  # metres in front of the observed surface ...
    margin_rel: float = 0.05  # ... or this share of its depth, whichever is larger


def in_observed_free_space(g: GaussianParams, cam: Camera, depth: np.ndarray,
                           cfg: FreeSpaceConfig = FreeSpaceConfig()) -> np.ndarray:
    """Bool (N,): the Gaussians lying wholly in front of the surface ``depth`` (H, W, metres, 0 = invalid)
    shows around their centre's pixel at ``cam`` (the rules in the module docstring)."""
    import cv2

    n = len(g)
    if n == 0:
        return np.zeros(0, bool)
    d = np.asarray(depth, np.float32)
    valid = (d > 0) & np.isfinite(d)
    # nearest depth of the 3 x 3 box; an invalid pixel in it makes the box claim nothing (inf)
    near = cv2.erode(np.where(valid, d, 0).astype(np.float32), np.ones((3, 3), np.uint8),
                     borderType=cv2.BORDER_CONSTANT, borderValue=0)
    near = np.where(near > 0, near, np.inf)
    z, _, u, v, on = centre_pixels(g, cam)
    observed = np.full(n, np.inf)
    observed[on] = near[v[on].astype(np.int64), u[on].astype(np.int64)]
    reach = 3.0 * np.exp(g.log_scales.astype(np.float64).max(axis=1))
    claim = np.isfinite(observed)
    free = np.zeros(n, bool)
    d = observed[claim]
    free[claim] = z[claim] + reach[claim] < d - np.maximum(cfg.margin, cfg.margin_rel * d)
    return free
