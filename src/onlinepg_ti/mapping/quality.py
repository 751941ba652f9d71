"""Map quality on views: PSNR of the colour and L1 of the depth (cm), as 3DGS SLAM papers report them."""
from __future__ import annotations

from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from ..raster.rasterizer import DEPTH_READS, Camera, RenderOutput, rendered_depth

SEEN_TOLERANCE_M = 0.05  # a keyframe saw a point if its depth there agrees within max(5 cm, 3 % of the depth)
SEEN_TOLERANCE_REL = 0.03


def psnr(rendered: np.ndarray, target: np.ndarray) -> float:
    """PSNR in dB of colours in [0, 1] (the rendering clipped to [0, 1]), over all pixels and channels."""
    mse = float(np.mean((np.clip(rendered, 0, 1) - target) ** 2))
    return float("inf") if mse == 0 else -10.0 * np.log10(mse)


def psnr_depth_masked(rendered: np.ndarray, target: np.ndarray, depth: np.ndarray) -> float:
    """PSNR in dB as SplaTAM's evaluation computes it: both images multiplied by the valid-depth mask, the
    MSE then taken over all pixels and channels, so pixels without depth count as exact (and still count
    in the mean). The protocol of the 3DGS SLAM papers whose PSNRs OnlinePG's mapping is compared with;
    ``psnr`` (every pixel) is the stricter headline."""
    valid = (depth > 0)[..., None]
    return psnr(np.where(valid, np.clip(rendered, 0, 1), 0.0), np.where(valid, target, 0.0))


def depth_l1_cm(rendered_depth: np.ndarray, depth: np.ndarray) -> float:
    """Mean |rendered - observed| depth in centimetres over the pixels with valid observed depth."""
    valid = depth > 0
    return float(np.abs(rendered_depth[valid] - depth[valid]).mean() * 100.0) if valid.any() else float("nan")


def keyframe_seen(depth: np.ndarray, cam: Camera, keyframes: Sequence[Tuple[np.ndarray, Camera]]) -> np.ndarray:
    """Which valid-depth pixels of a view show a surface point that one of ``keyframes`` observed.

    A pixel's point (back-projected from its observed depth) counts as seen by a keyframe (depth image and
    camera, any resolution) when it projects inside that image, in front of the camera, onto a valid depth
    that agrees with the point's depth within max(SEEN_TOLERANCE_M, SEEN_TOLERANCE_REL x depth) (nearest
    pixel). A mapper that inserts Gaussians only at keyframes cannot cover the others: the share of seen
    pixels bounds ``coverage`` on frames between keyframes. Returns a bool image (False where depth is invalid).
    """
    vv, uu = np.nonzero(depth > 0)
    z = depth[vv, uu].astype(np.float64)
    pc = np.stack([(uu - cam.cx) / cam.fx * z, (vv - cam.cy) / cam.fy * z, z], 1)
    pw = pc @ cam.pose[:3, :3].T + cam.pose[:3, 3]
    seen = np.zeros(len(z), bool)
    for kd, kc in keyframes:
        idx = np.nonzero(~seen)[0]
        R, t = kc.world_to_camera()
        q = pw[idx] @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
        zk = q[:, 2]
        front = zk > 1e-6
        u = np.full(len(zk), -1, np.int64)
        v = np.full(len(zk), -1, np.int64)
        u[front] = np.round(q[front, 0] / zk[front] * kc.fx + kc.cx).astype(np.int64)
        v[front] = np.round(q[front, 1] / zk[front] * kc.fy + kc.cy).astype(np.int64)
        inside = front & (u >= 0) & (u < kc.width) & (v >= 0) & (v < kc.height)
        ok = np.zeros(len(zk), bool)
        dk = kd[v[inside], u[inside]]
        ok[inside] = (dk > 0) & (np.abs(dk - zk[inside]) <= np.maximum(SEEN_TOLERANCE_M, SEEN_TOLERANCE_REL * zk[inside]))
        seen[idx[ok]] = True
        if seen.all():
            break
    img = np.zeros(depth.shape, bool)
    img[vv, uu] = seen
    return img


def view_quality(out: RenderOutput, rgb: np.ndarray, depth: np.ndarray, seen: Optional[np.ndarray] = None,
                 depth_read: str = "expected", alpha_floor: float = 0.5) -> Dict[str, float]:
    """PSNR and depth L1 over the whole view (the headline numbers), plus diagnostics that separate
    "the map is wrong" from "the map never saw it": ``coverage``, the fraction of valid-depth pixels whose
    silhouette is >= 0.5, ``psnr_covered``, the PSNR over the pixels with silhouette >= 0.5,
    ``psnr_depth_masked``, the PSNR by SplaTAM's protocol (``psnr_depth_masked``), and, given ``seen``
    (``keyframe_seen``), ``kf_seen``, the fraction of valid-depth pixels some keyframe observed, and
    ``psnr_seen_exact``, the PSNR of the rendering with every seen pixel replaced by the truth: what a map
    perfect wherever a keyframe looked would score, its other pixels as they are (a map can cover a few
    unseen pixels, from neighbouring surfaces, so it estimates the ceiling rather than bounds it).
    ``depth_l1_cm`` reads the depth the map outputs (``rendered_depth(out, depth_read, alpha_floor)``, the
    run's ``mapping.depth.eval``); ``depth_l1_cm_expected``, ``_normalized``, ``_median`` and ``_surface``
    give each reading (the last two where the render has them)."""
    col = rgb.astype(np.float32) / (255.0 if rgb.dtype == np.uint8 else 1.0)
    cov = out.alpha >= 0.5
    valid = depth > 0
    rendered = {"median": out.median, "surface": out.surface}  # the readings a render has only when asked
    modes = [m for m in DEPTH_READS if rendered.get(m, True) is not None]
    l1 = {mode: depth_l1_cm(rendered_depth(out, mode, alpha_floor), depth) for mode in modes}
    if depth_read not in l1:
        rendered_depth(out, depth_read)  # names the valid choices, or says the render has no median
    q = {"psnr": psnr(out.color, col), "depth_l1_cm": l1[depth_read],
         **{f"depth_l1_cm_{mode}": l1[mode] for mode in modes},
         "coverage": float(cov[valid].mean()) if valid.any() else float("nan"),
         "psnr_covered": psnr(out.color[cov], col[cov]) if cov.any() else float("nan"),
         "psnr_depth_masked": psnr_depth_masked(out.color, col, depth)}
    if seen is not None:
        q["kf_seen"], q["psnr_seen_exact"] = seen_bound(out, rgb, depth, seen)
    return q


def seen_bound(out: RenderOutput, rgb: np.ndarray, depth: np.ndarray, seen: np.ndarray) -> Tuple[float, float]:
    """The share of valid-depth pixels ``seen`` marks (``keyframe_seen``) and the PSNR of the rendering with
    those pixels replaced by the truth (``view_quality``'s ``kf_seen`` and ``psnr_seen_exact``)."""
    col = rgb.astype(np.float32) / (255.0 if rgb.dtype == np.uint8 else 1.0)
    valid = depth > 0
    share = float(seen[valid].mean()) if valid.any() else float("nan")
    return share, psnr(np.where(seen[..., None], col, np.clip(out.color, 0, 1)), col)


def summarize_views(rows: Iterable[Dict[str, float]]) -> Dict[str, float]:
    rows: List[Dict[str, float]] = list(rows)
    if not rows:
        return {"views": 0}
    keys = [k for k in ("psnr", "depth_l1_cm", "depth_l1_cm_expected", "depth_l1_cm_normalized",
                        "depth_l1_cm_median", "depth_l1_cm_surface", "coverage",
                        "psnr_covered", "psnr_depth_masked", "kf_seen", "psnr_seen_exact", "read_seen",
                        "psnr_read_seen_exact") if k in rows[0]]

    def mean(values: List[float]) -> float:  # NaN (not a warning) when no view defines it, e.g. nothing covered
        v = np.asarray(values, np.float64)
        return float(v[~np.isnan(v)].mean()) if (~np.isnan(v)).any() else float("nan")

    return {"views": len(rows), **{k: mean([r[k] for r in rows]) for k in keys}}
