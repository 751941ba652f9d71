"""Map quality on views: PSNR of the colour and L1 of the depth (cm), as 3DGS SLAM papers report them."""
from __future__ import annotations

from typing import Dict, Iterable, List

import numpy as np

from .rasterizer import RenderOutput


def psnr(rendered: np.ndarray, target: np.ndarray) -> float:
    """PSNR in dB of colours in [0, 1] (the rendering clipped to [0, 1]), over all pixels and channels."""
    mse = float(np.mean((np.clip(rendered, 0, 1) - target) ** 2))
    return float("inf") if mse == 0 else -10.0 * np.log10(mse)


def depth_l1_cm(rendered_depth: np.ndarray, depth: np.ndarray) -> float:
    """Mean |rendered - observed| depth in centimetres over the pixels with valid observed depth."""
    valid = depth > 0
    return float(np.abs(rendered_depth[valid] - depth[valid]).mean() * 100.0) if valid.any() else float("nan")


def view_quality(out: RenderOutput, rgb: np.ndarray, depth: np.ndarray) -> Dict[str, float]:
    """PSNR and depth L1 over the whole view (the headline numbers), plus two diagnostics that separate
    "the map is wrong" from "the map never saw it": ``coverage``, the fraction of valid-depth pixels whose
    silhouette is >= 0.5, and ``psnr_covered``, the PSNR over the pixels with silhouette >= 0.5."""
    col = rgb.astype(np.float32) / (255.0 if rgb.dtype == np.uint8 else 1.0)
    cov = out.alpha >= 0.5
    valid = depth > 0
    return {"psnr": psnr(out.color, col), "depth_l1_cm": depth_l1_cm(out.depth, depth),
            "coverage": float(cov[valid].mean()) if valid.any() else float("nan"),
            "psnr_covered": psnr(out.color[cov], col[cov]) if cov.any() else float("nan")}


def summarize_views(rows: Iterable[Dict[str, float]]) -> Dict[str, float]:
    rows: List[Dict[str, float]] = list(rows)
    if not rows:
        return {"views": 0}
    keys = [k for k in ("psnr", "depth_l1_cm", "coverage", "psnr_covered") if k in rows[0]]
    return {"views": len(rows), **{k: float(np.nanmean([r[k] for r in rows])) for k in keys}}
