"""Rendering the procedural scenes: Taichi ray casting (``kernels.raycast``), its numpy reference, shading.

The numpy reference below is the oracle the kernel is tested against: the same ray, the same intersection
formulas, vectorised over pixels and looped over primitives, in float64.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np

from ..io.frame import Intrinsics
from ..kernels.constants import HASH_ADD, HASH_MUL1, HASH_MUL2, HASH_SEED, HASH_X, HASH_Y, HASH_Z, LIGHT

BOX, CYLINDER, PLANE = 0, 1, 2
NO_HIT = 1e30
T_MIN = 1e-4


def camera_rays(pose: np.ndarray, K: Intrinsics) -> Tuple[np.ndarray, np.ndarray]:
    """World origin (3,) and per-pixel directions (H, W, 3) whose camera z component is 1."""
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    dc = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, dtype=np.float64)], -1)
    return pose[:3, 3].astype(np.float64), dc @ pose[:3, :3].T.astype(np.float64)


def raycast_reference(pose: np.ndarray, K: Intrinsics, prims: dict):
    """Brute-force float64 ray casting: returns depth (H, W) (NO_HIT if none), prim (H, W), normal (H, W, 3)."""
    o, d = camera_rays(pose, K)
    H, W = K.height, K.width
    best = np.full((H, W), NO_HIT)
    best_i = np.full((H, W), -1, np.int32)
    best_n = np.zeros((H, W, 3))
    for i, (pt, c, h, r) in enumerate(zip(prims["ptype"], prims["center"], prims["half"], prims["rot"])):
        c, h = c.astype(np.float64), h.astype(np.float64)
        if pt == PLANE:
            denom = d @ h
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(np.abs(denom) > 1e-12, ((c - o) @ h) / denom, NO_HIT)
            t = np.where(t > T_MIN, t, NO_HIT)
            n = np.where((denom > 0)[..., None], -h, h) * np.ones_like(d)
        else:
            cs, sn = float(r[0]), float(r[1])
            rotT = np.array([[cs, sn, 0], [-sn, cs, 0], [0, 0, 1]])
            p = rotT @ (o - c)
            q = d @ rotT.T
            if pt == BOX:
                with np.errstate(divide="ignore", invalid="ignore"):
                    inv = np.where(np.abs(q) > 1e-12, 1.0 / np.where(q == 0, 1, q), np.where(q < 0, -1e12, 1e12))
                t1 = (-h - p) * inv
                t2 = (h - p) * inv
                lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
                axis = np.argmax(lo, axis=-1)
                t_near = lo.max(-1)
                t_far = hi.min(-1)
                t = np.where((t_far >= t_near) & (t_near > T_MIN), t_near, NO_HIT)
                nl = np.zeros_like(q)
                qa = np.take_along_axis(q, axis[..., None], -1)[..., 0]
                np.put_along_axis(nl, axis[..., None], np.where(qa > 0, -1.0, 1.0)[..., None], -1)
            else:
                rad, hz = h[0], h[2]
                t = np.full((H, W), NO_HIT)
                nl = np.zeros_like(q)
                a = q[..., 0] ** 2 + q[..., 1] ** 2
                b = p[0] * q[..., 0] + p[1] * q[..., 1]
                cc = p[0] ** 2 + p[1] ** 2 - rad * rad
                disc = b * b - a * cc
                with np.errstate(divide="ignore", invalid="ignore"):
                    ts = (-b - np.sqrt(np.maximum(disc, 0))) / a
                z = p[2] + ts * q[..., 2]
                side = (a > 1e-12) & (disc >= 0) & (ts > T_MIN) & (np.abs(z) <= hz)
                t = np.where(side, ts, t)
                nl[side] = np.stack([(p[0] + ts * q[..., 0]) / rad, (p[1] + ts * q[..., 1]) / rad,
                                     np.zeros_like(ts)], -1)[side]
                for s in (-1.0, 1.0):
                    with np.errstate(divide="ignore", invalid="ignore"):
                        tc = (s * hz - p[2]) / q[..., 2]
                    x = p[0] + tc * q[..., 0]
                    y = p[1] + tc * q[..., 1]
                    cap = (np.abs(q[..., 2]) > 1e-12) & (tc > T_MIN) & (tc < t) & (x * x + y * y <= rad * rad)
                    t = np.where(cap, tc, t)
                    nl[cap] = np.array([0.0, 0.0, s])
            n = nl @ rotT  # local -> world (inverse rotation)
        closer = t < best
        best = np.where(closer, t, best)
        best_i[closer] = i
        best_n[closer] = n[closer]
    return best, best_i, best_n


def raycast(pose: np.ndarray, K: Intrinsics, prims: dict):
    """Taichi ray casting on the current arch; same outputs as :func:`raycast_reference` (float32)."""
    from onlinepg_ti.kernels.raycast import raycast_kernel

    depth = np.empty((K.height, K.width), np.float32)
    prim = np.empty((K.height, K.width), np.int32)
    normal = np.empty((K.height, K.width, 3), np.float32)
    raycast_kernel(np.ascontiguousarray(pose, dtype=np.float32), float(K.fx), float(K.fy), float(K.cx),
                   float(K.cy), prims["ptype"], prims["center"], prims["half"], prims["rot"], depth, prim, normal)
    return depth, prim, normal


def shade_points(points: np.ndarray, normals: np.ndarray, albedo: np.ndarray, pattern: np.ndarray) -> np.ndarray:
    """Taichi shading on the current arch; same output as :func:`shade` (float32)."""
    from onlinepg_ti.kernels.shade import shade_kernel

    n = len(points)
    rgb = np.empty((n, 3), np.float32)
    if n:
        shade_kernel(np.ascontiguousarray(points, np.float32), np.ascontiguousarray(normals, np.float32),
                     np.ascontiguousarray(albedo, np.float32), np.ascontiguousarray(pattern, np.int32), rgb)
    return rgb


# -- shading ------------------------------------------------------------------------------------------
# Constants shared with kernels/shade.py; every multiplier < 2^31 so the uint32 hash is the same in numpy,
# on the CPU and on Vulkan (no 64-bit integers needed).


def _hash3(ix, iy, iz, seed: int) -> np.ndarray:
    """Deterministic lattice hash of int32 coordinates -> [0, 1), in wrapping uint32 arithmetic."""
    u = lambda a: np.asarray(a).astype(np.int64).astype(np.uint32)
    with np.errstate(over="ignore"):
        h = (u(ix) * np.uint32(HASH_X)) ^ (u(iy) * np.uint32(HASH_Y)) ^ (u(iz) * np.uint32(HASH_Z)) \
            ^ np.uint32((seed * HASH_SEED) & 0xFFFFFFFF)
        h = h * np.uint32(HASH_MUL1) + np.uint32(HASH_ADD)
        h ^= h >> np.uint32(13)
        h = h * np.uint32(HASH_MUL2)
        h ^= h >> np.uint32(16)
    return (h & np.uint32(0xFFFF)).astype(np.float64) / 65536.0


def value_noise(p: np.ndarray, freq: float, seed: int) -> np.ndarray:
    """Trilinear value noise in [0, 1) at world points ``p`` (N, 3), smoothstep-interpolated."""
    q = p * freq
    i = np.floor(q).astype(np.int64)
    f = q - i
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(p))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1]) * (f[:, 2] if dz else 1 - f[:, 2])
                out += w * _hash3(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed)
    return out


LIGHT_DIR = np.array(LIGHT) / np.linalg.norm(LIGHT)


def shade(points: np.ndarray, normals: np.ndarray, albedo: np.ndarray, pattern: np.ndarray) -> np.ndarray:
    """View-independent colour (N, 3) in [0, 1]: textured albedo x (ambient + Lambert). The numpy oracle of
    ``kernels.shade``.

    ``pattern`` per point: 0 paint (soft noise), 1 wood grain, 2 tiles/checker, 3 fabric (fine noise).
    View independence matters: the 3DGS map stores one colour per Gaussian, no view-dependent terms.
    """
    n = len(points)
    if n == 0:
        return np.zeros((0, 3))
    tex = np.ones(n)
    base = value_noise(points, 9.0, 11)
    for pat in np.unique(pattern):
        m = pattern == pat
        p = points[m]
        if pat == 0:
            tex[m] = 0.88 + 0.12 * base[m]
        elif pat == 1:
            g = np.sin(p[:, 0] * 9.0 + p[:, 1] * 3.0 + 6.0 * value_noise(p, 2.0, 21)) * 0.5 + 0.5
            tex[m] = 0.72 + 0.28 * g
        elif pat == 2:
            chk = (np.floor(p[:, 0] * 2.0) + np.floor(p[:, 1] * 2.0)) % 2
            tex[m] = 0.75 + 0.2 * chk + 0.05 * base[m]
        else:
            tex[m] = 0.8 + 0.2 * value_noise(p, 40.0, 31)
    lam = np.clip(np.abs(normals @ LIGHT_DIR), 0, 1)
    light = 0.55 + 0.45 * lam
    return np.clip(albedo * (tex * light)[:, None], 0, 1)
