"""Benchmark inputs: Gaussians on the surfaces of a synthetic room, seen by a camera of its trajectory."""
from __future__ import annotations

from typing import Tuple

import numpy as np

from .mapping.rasterizer import Camera, GaussianParams


def room_gaussians(n: int, width: int = 640, height: int = 480, seed: int = 0) -> Tuple[GaussianParams, Camera]:
    """``n`` Gaussians sampled on the room's visible surfaces (flat discs, scene colours) and the camera."""
    from .io.frame import Intrinsics
    from .synth.render import raycast, shade_points
    from .synth.scene import build_scene
    from .synth.trajectory import make_trajectory
    from .synth.writer import SCANNET_K

    rng = np.random.default_rng(seed)
    sc = build_scene("room", seed)
    prims = sc.arrays()
    poses = make_trajectory(sc, 300, seed)
    K = SCANNET_K.scaled(160, 120)
    pts, nrm, alb, pat = [], [], [], []
    insts = {i.id: i for i in sc.instances}
    for pose in poses[::10]:  # the surfaces seen along the whole trajectory
        d, p, nr = raycast(pose, K, prims)
        vv, uu = np.nonzero(p >= 0)
        z = d[vv, uu]
        cam = np.stack([(uu - K.cx) / K.fx * z, (vv - K.cy) / K.fy * z, z], 1)
        pts.append(cam @ pose[:3, :3].T + pose[:3, 3])
        nrm.append(nr[vv, uu])
        ids = prims["instance"][p[vv, uu]]
        alb.append(np.array([insts[i].albedo for i in ids]))
        pat.append(np.array([insts[i].pattern for i in ids]))
    pts, nrm, alb, pat = (np.concatenate(a) for a in (pts, nrm, alb, pat))
    pick = rng.choice(len(pts), n, replace=len(pts) < n)
    means = pts[pick] + rng.normal(0, 0.003, (n, 3))
    normals = nrm[pick]
    colors = shade_points(means, normals, alb[pick], pat[pick])
    # flat discs: the smallest axis along the surface normal
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, normals)
    s = np.linalg.norm(axis, axis=1, keepdims=True)
    c = normals @ z
    ang = np.arctan2(s[:, 0], c)
    axis = np.where(s > 1e-6, axis / np.maximum(s, 1e-9), [1.0, 0.0, 0.0])
    quats = np.concatenate([np.cos(ang / 2)[:, None], axis * np.sin(ang / 2)[:, None]], 1)
    area = 110.0  # m^2 of surface, roughly, for the room: disc radius so that n discs cover it about twice
    r = np.sqrt(2 * area / (np.pi * n))
    log_scales = np.log(np.stack([np.full(n, r), np.full(n, r), np.full(n, r * 0.1)], 1) * rng.uniform(0.7, 1.3, (n, 1)))
    g = GaussianParams.cast(means, log_scales, quats, np.full(n, 2.0), colors)
    pose = poses[37]
    Kc = SCANNET_K.scaled(width, height)
    return g, Camera(pose, Kc.fx, Kc.fy, Kc.cx, Kc.cy, width, height)
