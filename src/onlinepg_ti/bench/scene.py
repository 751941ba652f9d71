"""Benchmark inputs: Gaussians on the surfaces of a synthetic room, seen by a camera of its trajectory."""
from __future__ import annotations

from typing import Tuple

import numpy as np

from ..raster.rasterizer import Camera, GaussianParams


def room_gaussians(n: int, width: int = 640, height: int = 480, seed: int = 0) -> Tuple[GaussianParams, Camera]:
    """``n`` Gaussians as an online mapper would have inserted them in the benchmark room, and a camera.

    Candidates are the depth pixels of the 15 keyframes (every 20th of 300 frames, at 320x240), lifted to 3D
    with their rendered colour, as SplaTAM-style insertion does; ``n`` of them are kept, each isotropic with the
    pixel footprint depth / f scaled up so that ``n`` Gaussians still cover the surfaces. The camera is frame 30
    of the trajectory, looking across the room.
    """
    from ..synth.render import raycast, shade_points
    from ..synth.scene import build_scene
    from ..synth.trajectory import make_trajectory
    from ..synth.writer import SCANNET_K

    rng = np.random.default_rng(seed)
    sc = build_scene("room", seed)
    prims = sc.arrays()
    poses = make_trajectory(sc, 300, seed)
    K = SCANNET_K.scaled(320, 240)
    insts = {i.id: i for i in sc.instances}
    pts, nrm, alb, pat, foot = [], [], [], [], []
    for pose in poses[::20]:
        d, p, nr = raycast(pose, K, prims)
        vv, uu = np.nonzero(p >= 0)
        z = d[vv, uu]
        cam = np.stack([(uu - K.cx) / K.fx * z, (vv - K.cy) / K.fy * z, z], 1)
        pts.append(cam @ pose[:3, :3].T + pose[:3, 3])
        nrm.append(nr[vv, uu])
        ids = prims["instance"][p[vv, uu]]
        alb.append(np.array([insts[i].albedo for i in ids]))
        pat.append(np.array([insts[i].pattern for i in ids]))
        foot.append(z / K.fx)
    pts, nrm, alb, pat, foot = (np.concatenate(a) for a in (pts, nrm, alb, pat, foot))
    pick = rng.choice(len(pts), n, replace=len(pts) < n)
    means = pts[pick]
    colors = shade_points(means, nrm[pick], alb[pick], pat[pick])
    scale = foot[pick] * np.sqrt(len(pts) / n) * 0.8
    log_scales = np.log(np.repeat(scale[:, None], 3, 1))
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    g = GaussianParams.cast(means, log_scales, quats, np.full(n, 3.0), colors)  # sigma = 0.95
    return g, Camera.from_intrinsics(poses[30], SCANNET_K.scaled(width, height))
