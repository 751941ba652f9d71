"""Shading of ray-cast pixels: procedural texture x (ambient + Lambert), one thread per pixel.

Same formulas as the numpy oracle ``onlinepg_ti.synth.render.shade`` (uint32 value-noise hash, four texture
patterns, fixed light direction); float32 here, float64 there.
"""
import taichi as ti

import numpy as np

from .constants import HASH_ADD, HASH_MUL1, HASH_MUL2, HASH_SEED, HASH_X, HASH_Y, HASH_Z, LIGHT

_LX, _LY, _LZ = (float(v) for v in np.array(LIGHT) / np.linalg.norm(LIGHT))  # as synth.render.LIGHT_DIR


@ti.func
def _hash3(ix: ti.i32, iy: ti.i32, iz: ti.i32, seed: ti.i32) -> ti.f32:
    h = (ti.cast(ix, ti.u32) * ti.u32(HASH_X)) ^ (ti.cast(iy, ti.u32) * ti.u32(HASH_Y)) \
        ^ (ti.cast(iz, ti.u32) * ti.u32(HASH_Z)) ^ (ti.cast(seed, ti.u32) * ti.u32(HASH_SEED))
    h = h * ti.u32(HASH_MUL1) + ti.u32(HASH_ADD)
    h = h ^ (h >> ti.u32(13))
    h = h * ti.u32(HASH_MUL2)
    h = h ^ (h >> ti.u32(16))
    return ti.cast(h & ti.u32(0xFFFF), ti.f32) / 65536.0


@ti.func
def value_noise(p, freq: ti.f32, seed: ti.i32) -> ti.f32:
    q = p * freq
    i = ti.floor(q)
    f = q - i
    f = f * f * (3.0 - 2.0 * f)
    ix = ti.cast(i[0], ti.i32)
    iy = ti.cast(i[1], ti.i32)
    iz = ti.cast(i[2], ti.i32)
    out = 0.0
    for dx, dy, dz in ti.static(ti.ndrange(2, 2, 2)):
        w = (f[0] if dx else 1.0 - f[0]) * (f[1] if dy else 1.0 - f[1]) * (f[2] if dz else 1.0 - f[2])
        out += w * _hash3(ix + dx, iy + dy, iz + dz, seed)
    return out


@ti.kernel
def shade_kernel(
    points: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (N, 3) world positions
    normals: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (N, 3)
    albedo: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (N, 3)
    pattern: ti.types.ndarray(dtype=ti.i32, ndim=1),  # (N,)
    rgb: ti.types.ndarray(dtype=ti.f32, ndim=2),  # out (N, 3) in [0, 1]
):
    for k in range(points.shape[0]):
        p = ti.Vector([points[k, 0], points[k, 1], points[k, 2]])
        base = value_noise(p, 9.0, 11)
        tex = 1.0
        pat = pattern[k]
        if pat == 0:
            tex = 0.88 + 0.12 * base
        elif pat == 1:
            g = ti.sin(p[0] * 9.0 + p[1] * 3.0 + 6.0 * value_noise(p, 2.0, 21)) * 0.5 + 0.5
            tex = 0.72 + 0.28 * g
        elif pat == 2:
            chk = (ti.floor(p[0] * 2.0) + ti.floor(p[1] * 2.0)) % 2.0
            tex = 0.75 + 0.2 * chk + 0.05 * base
        else:
            tex = 0.8 + 0.2 * value_noise(p, 40.0, 31)
        lam = ti.min(ti.abs(normals[k, 0] * _LX + normals[k, 1] * _LY + normals[k, 2] * _LZ), 1.0)
        light = 0.55 + 0.45 * lam
        for c in ti.static(range(3)):
            rgb[k, c] = ti.min(ti.max(albedo[k, c] * tex * light, 0.0), 1.0)
