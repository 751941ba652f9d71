"""A vectorised numpy tile rasterizer, forward and backward: the baseline of ``onlinepg-ti bench raster``.

The same algorithm as the Taichi kernels (same constants, tiles, depth order, stopping rule), written the
way one would in numpy: per tile, a (Gaussians x 256 pixels) alpha matrix, transmittance by cumulative
product, the stop rule as a mask, and the backward with reverse cumulative sums instead of a replay.
float32 like the kernels, so the benchmark compares like with like.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from .raster import ALPHA_MAX, ALPHA_MIN, FOV_CLAMP, T_MIN, TILE, Camera, project_reference, quat_to_rotmat

F = np.float32


def _bin(pr: dict, tiles_x: int):
    vis = np.nonzero(pr["visible"])[0]
    r = pr["rect"][vis]
    w = r[:, 2] - r[:, 0]
    h = r[:, 3] - r[:, 1]
    cnt = w * h
    g = np.repeat(vis, cnt)
    local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    ww = np.repeat(w, cnt)
    tile = (np.repeat(r[:, 1], cnt) + local // ww) * tiles_x + np.repeat(r[:, 0], cnt) + local % ww
    order = np.lexsort((g, pr["depth"][g], tile))
    return tile[order], g[order]


class NumpyTileRasterizer:
    """``render`` / ``backward`` with the interface of ``onlinepg_ti.raster.rasterizer.Rasterizer``."""

    def __init__(self, background=(0.0, 0.0, 0.0)):
        self.bg = np.asarray(background, F)

    def render(self, g, cam: Camera):
        pr = project_reference(g.means, g.log_scales, g.quats, cam)
        H, W = cam.height, cam.width
        tx_n, ty_n = (W + TILE - 1) // TILE, (H + TILE - 1) // TILE
        tile, gid = _bin(pr, tx_n)
        bounds = np.searchsorted(tile, np.arange(tx_n * ty_n + 1))
        op = (1 / (1 + np.exp(-g.opacity_logits.astype(F)))).astype(F)
        m2d, con, z = pr["mean2d"].astype(F), pr["conic"].astype(F), pr["depth"].astype(F)
        color = np.zeros((H, W, 3), F)
        depth = np.zeros((H, W), F)
        T_img = np.ones((H, W), F)
        ly, lx = np.divmod(np.arange(TILE * TILE), TILE)
        saved = []
        for t in range(tx_n * ty_n):
            ids = gid[bounds[t]:bounds[t + 1]]
            u = (t % tx_n) * TILE + lx
            v = (t // tx_n) * TILE + ly
            inside = (u < W) & (v < H)
            if not len(ids):
                saved.append(None)
                continue
            dx = u[None, :] - m2d[ids, 0:1]
            dy = v[None, :] - m2d[ids, 1:2]
            a, b, c = con[ids, 0:1], con[ids, 1:2], con[ids, 2:3]
            power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
            G = np.exp(np.minimum(power, 0))
            alpha = np.minimum(ALPHA_MAX, op[ids, None] * G)
            ok = (power <= 0) & (alpha >= ALPHA_MIN)
            alpha = np.where(ok, alpha, 0).astype(F)
            T_after = np.cumprod(1 - alpha, axis=0)
            T_before = np.vstack([np.ones((1, T_after.shape[1]), F), T_after[:-1]])
            stop = ok & (T_after < T_MIN)
            first = np.where(stop.any(0), stop.argmax(0), len(ids))
            valid = (np.arange(len(ids))[:, None] < first[None, :]) & ok
            w = np.where(valid, alpha * T_before, 0)
            Tf = np.where(first < len(ids), np.take_along_axis(T_before, np.minimum(first, len(ids) - 1)[None], 0)[0],
                          T_after[-1])
            cvals = g.colors[ids].astype(F)
            C = w.T @ cvals + Tf[:, None] * self.bg
            D = w.T @ z[ids]
            uu, vv = u[inside], v[inside]
            color[vv, uu] = C[inside]
            depth[vv, uu] = D[inside]
            T_img[vv, uu] = Tf[inside]
            saved.append((ids, u, v, inside, dx, dy, G, alpha, valid, w, T_before, Tf))
        return dict(color=color, depth=depth, alpha=1 - T_img, ctx=(g, cam, pr, op, saved))

    def backward(self, out: dict, grad_color: np.ndarray, grad_depth: np.ndarray,
                 grad_alpha: Optional[np.ndarray] = None) -> dict:
        g, cam, pr, op, saved = out["ctx"]
        if grad_alpha is None:
            grad_alpha = np.zeros(grad_depth.shape, F)
        n = len(g.means)
        g2 = np.zeros((n, 2), F)
        gcon = np.zeros((n, 3), F)
        gop = np.zeros(n, F)
        gcol = np.zeros((n, 3), F)
        gz = np.zeros(n, F)
        z = pr["depth"].astype(F)
        con = pr["conic"].astype(F)
        for s in saved:
            if s is None:
                continue
            ids, u, v, inside, dx, dy, G, alpha, valid, w, T_before, Tf = s
            vv, uu = np.minimum(v, cam.height - 1), np.minimum(u, cam.width - 1)
            gC = np.where(inside[:, None], grad_color[vv, uu], 0).astype(F)  # (256, 3)
            gD = np.where(inside, grad_depth[vv, uu], 0).astype(F)
            gA = np.where(inside, grad_alpha[vv, uu], 0).astype(F)
            cvals = g.colors[ids].astype(F)
            np.add.at(gcol, ids, w @ gC)
            np.add.at(gz, ids, w @ gD)
            # colour (and depth) behind each Gaussian: reverse exclusive cumulative sums, plus T_final * bg
            wc = w[:, :, None] * cvals[:, None, :]
            behind = np.cumsum(wc[::-1], 0)[::-1] - wc + (Tf[:, None] * self.bg)[None]
            wz = w * z[ids, None]
            behind_z = np.cumsum(wz[::-1], 0)[::-1] - wz
            inv = 1 / (1 - alpha)
            d_alpha = (gC[None] * (T_before[..., None] * cvals[:, None, :] - behind * inv[..., None])).sum(-1) \
                + gD[None] * (T_before * z[ids, None] - behind_z * inv) + (gA * Tf)[None] * inv  # A = 1 - T_final
            live = valid & (op[ids, None] * G < ALPHA_MAX)
            d_alpha = np.where(live, d_alpha, 0)
            d_power = d_alpha * alpha
            a, b, c = con[ids, 0:1], con[ids, 1:2], con[ids, 2:3]
            np.add.at(gop, ids, (d_alpha * G).sum(1) * op[ids] * (1 - op[ids]))
            np.add.at(g2, ids, np.stack([(d_power * (a * dx + b * dy)).sum(1), (d_power * (c * dy + b * dx)).sum(1)], 1))
            np.add.at(gcon, ids, np.stack([(-0.5 * d_power * dx * dx).sum(1), (-d_power * dx * dy).sum(1),
                                           (-0.5 * d_power * dy * dy).sum(1)], 1))
        gm, gs, gq = project_backward_numpy(g, cam, pr, g2, gcon, gz)
        return dict(means=gm, log_scales=gs, quats=gq, opacity_logits=gop, colors=gcol, mean2d=g2)


def project_backward_numpy(g, cam: Camera, pr: dict, g2: np.ndarray, gcon: np.ndarray, gz: np.ndarray):
    """The projection's chain rule, vectorised over Gaussians (see kernels/project_backward.py)."""
    R, t = cam.world_to_camera()
    p = g.means.astype(np.float64) @ R.T + t
    x, y, z = p.T
    vis = pr["visible"]
    z = np.where(vis, z, 1.0)
    lim_x = FOV_CLAMP * 0.5 * cam.width / cam.fx
    lim_y = FOV_CLAMP * 0.5 * cam.height / cam.fy
    rx, ry = x / z, y / z
    cx_, cy_ = np.abs(rx) > lim_x, np.abs(ry) > lim_y
    tx, ty = np.clip(rx, -lim_x, lim_x) * z, np.clip(ry, -lim_y, lim_y) * z
    n = len(z)
    J = np.zeros((n, 2, 3))
    J[:, 0, 0], J[:, 0, 2] = cam.fx / z, -cam.fx * tx / z ** 2
    J[:, 1, 1], J[:, 1, 2] = cam.fy / z, -cam.fy * ty / z ** 2
    q = g.quats.astype(np.float64)
    qn = np.linalg.norm(q, axis=1)
    qh = q / qn[:, None]
    Rq = quat_to_rotmat(qh)
    s = np.exp(g.log_scales.astype(np.float64))
    M = Rq * s[:, None, :]
    Sigma = M @ M.transpose(0, 2, 1)
    T = J @ R
    a, b, c = pr["conic"].T
    Q = np.stack([np.stack([a, b], -1), np.stack([b, c], -1)], 1)
    GQ = np.stack([np.stack([gcon[:, 0], 0.5 * gcon[:, 1]], -1), np.stack([0.5 * gcon[:, 1], gcon[:, 2]], -1)], 1)
    G2 = -(Q @ GQ @ Q)
    G3 = T.transpose(0, 2, 1) @ G2 @ T
    GJ = 2 * (G2 @ T @ Sigma) @ R.T
    gp = np.zeros((n, 3))
    gp[:, 0] = g2[:, 0] * cam.fx / z
    gp[:, 1] = g2[:, 1] * cam.fy / z
    gp[:, 2] = -(g2[:, 0] * cam.fx * x + g2[:, 1] * cam.fy * y) / z ** 2 + gz
    gp[:, 2] += GJ[:, 0, 0] * (-cam.fx / z ** 2) + GJ[:, 1, 1] * (-cam.fy / z ** 2)
    gp[:, 2] += np.where(cx_, GJ[:, 0, 2] * cam.fx * tx / z ** 3, GJ[:, 0, 2] * 2 * cam.fx * x / z ** 3)
    gp[:, 0] += np.where(cx_, 0, GJ[:, 0, 2] * (-cam.fx / z ** 2))
    gp[:, 2] += np.where(cy_, GJ[:, 1, 2] * cam.fy * ty / z ** 3, GJ[:, 1, 2] * 2 * cam.fy * y / z ** 3)
    gp[:, 1] += np.where(cy_, 0, GJ[:, 1, 2] * (-cam.fy / z ** 2))
    gm = gp @ R
    GM = 2 * (G3 @ M)
    gs = (GM * Rq).sum(1) * s
    GR = GM * s[:, None, :]
    w_, x_, y_, z_ = qh.T
    G = GR
    gw = 2 * (-z_ * G[:, 0, 1] + y_ * G[:, 0, 2] + z_ * G[:, 1, 0] - x_ * G[:, 1, 2] - y_ * G[:, 2, 0] + x_ * G[:, 2, 1])
    gx = 2 * (y_ * G[:, 0, 1] + z_ * G[:, 0, 2] + y_ * G[:, 1, 0] - 2 * x_ * G[:, 1, 1] - w_ * G[:, 1, 2]
              + z_ * G[:, 2, 0] + w_ * G[:, 2, 1] - 2 * x_ * G[:, 2, 2])
    gy = 2 * (-2 * y_ * G[:, 0, 0] + x_ * G[:, 0, 1] + w_ * G[:, 0, 2] + x_ * G[:, 1, 0] + z_ * G[:, 1, 2]
              - w_ * G[:, 2, 0] + z_ * G[:, 2, 1] - 2 * y_ * G[:, 2, 2])
    gzq = 2 * (-2 * z_ * G[:, 0, 0] - w_ * G[:, 0, 1] + x_ * G[:, 0, 2] + w_ * G[:, 1, 0] - 2 * z_ * G[:, 1, 1]
               + y_ * G[:, 1, 2] + x_ * G[:, 2, 0] + y_ * G[:, 2, 1])
    gq = np.stack([gw, gx, gy, gzq], 1)
    gq = (gq - (gq * qh).sum(1, keepdims=True) * qh) / qn[:, None]
    keep = vis[:, None]
    return (np.where(keep, gm, 0).astype(F), np.where(keep, gs, 0).astype(F), np.where(keep, gq, 0).astype(F))
