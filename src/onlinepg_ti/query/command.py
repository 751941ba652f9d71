"""``onlinepg-ti query RUN "text"``: relevance, ranked instances, a highlighted PLY and a render, from the
saved run alone (grid.npz, text_embeddings.npz, instances.json; map.ply and the dataset for the picture)."""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import DataError
from ..io.outputs import read_grid, write_json
from ..io.ply import write_vertex_ply
from ..io.priors import read_text_embeddings
from .relevance import highlighted, instance_relevance, rank_instances, voxel_relevance
from .text import TextEncoder, query_embedding

HIGHLIGHT = np.array([255, 225, 0], np.uint8)  # yellow: the synthetic rooms have red and blue furniture


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_") or "query"


def _relevance_colours(rel: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    g = (60 + 140 * np.clip(rel, 0, 1)).astype(np.uint8)  # brighter = more relevant
    col = np.stack([g, g, g], 1)
    col[chosen] = HIGHLIGHT
    return col


def _best_frame(seq, centers: np.ndarray, step: int, voxel_size: float) -> int:
    """The keyframe (every ``step``-th frame) that sees most of ``centers``: in its image, in front of the
    camera and not behind its observed depth (by more than 2 voxels)."""
    best, best_n = 0, -1
    for i in range(0, len(seq), max(step, 1)):
        try:
            f = seq.load(i)
        except DataError:
            continue
        n = int(_visible(centers, f.pose, f.intrinsics, f.depth, voxel_size)[0].sum())
        if n > best_n:
            best, best_n = i, n
    return best


def _visible(centers: np.ndarray, pose: np.ndarray, K, depth: np.ndarray, voxel_size: float):
    """(visible mask over ``centers``, pixel u, v, depth z of the visible ones)."""
    H, W = depth.shape
    cam = (centers - pose[:3, 3]) @ pose[:3, :3]
    z = cam[:, 2]
    ok = z > 0.05
    zs = np.where(ok, z, 1.0)
    u = np.round(K.fx * cam[:, 0] / zs + K.cx).astype(np.int64)
    v = np.round(K.fy * cam[:, 1] / zs + K.cy).astype(np.int64)
    ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
    d = np.zeros(len(z))
    d[ok] = depth[v[ok], u[ok]]
    ok &= (d <= 0) | (z < d + 2 * voxel_size)
    return ok, u[ok], v[ok], z[ok]


def render_highlight(run: Path, cfg, dataset: str, frame: Optional[int], centers: np.ndarray, voxel_size: float,
                     out_png: Path, ids=()) -> dict:
    """The map rendered at ``frame`` with the instances ``ids`` painted yellow where they hold the pixel: the
    Gaussians carry their voxel's instance (``render.run_gaussian_labels``) and the indicator of ``ids`` is
    composited through the rasterizer's feature path. Without map.ply, the frame itself with the highlighted
    voxels that are visible there (not behind its depth by more than 2 voxels) painted."""
    import cv2

    from ..io.detect import open_sequence

    seq = open_sequence(dataset, cfg.input.format, cfg.input.stride, cfg.input.max_frames, cfg.input.intrinsics)
    if frame is None:
        frame = _best_frame(seq, centers, cfg.mapping.keyframe_every, voxel_size) if len(centers) else 0
    if not 0 <= frame < len(seq):
        raise DataError(dataset, f"frame {frame} out of range: the sequence has {len(seq)} frames")
    f = seq.load(frame)
    base = "frame"
    rgb, depth = f.rgb.astype(np.float32) / 255.0, f.depth
    if (run / "map.ply").exists():
        from ..io.gaussian_ply import read_gaussian_ply
        from ..raster.rasterizer import Camera, RasterConfig, Rasterizer
        from ..render import run_gaussian_labels

        ras = Rasterizer(RasterConfig.from_settings(cfg.raster))  # the run's splat depth
        g = read_gaussian_ply(run / "map.ply")
        inst = run_gaussian_labels(run, g)[0]
        chosen = np.isin(inst, np.asarray(list(ids), np.int64)) & (inst >= 0)
        o = ras.render(g, Camera.from_intrinsics(f.pose, f.intrinsics), features=chosen[:, None].astype(np.float32))
        rgb, base = np.clip(o.color, 0, 1), "map"
        m = (o.alpha > 0.5) & (o.features[..., 0] >= 0.5 * o.alpha)  # the chosen instances hold the pixel
    else:
        H, W = depth.shape
        _, u, v, z = _visible(centers, f.pose, f.intrinsics, depth, voxel_size)
        mask = np.zeros((H, W), np.uint8)
        radius = np.maximum(1, np.round(0.75 * f.intrinsics.fx * voxel_size / z)).astype(int)  # cover the voxel
        for uu, vv, rr in zip(u, v, radius):
            cv2.circle(mask, (int(uu), int(vv)), int(rr), 1, -1)
        m = mask.astype(bool)
    img = (rgb * 255).astype(np.uint8)
    img[m] = (0.45 * img[m] + 0.55 * HIGHLIGHT).astype(np.uint8)
    from ..render import write_png

    write_png(out_png, img)
    return {"frame": int(frame), "stem": f.stem, "base": base, "highlighted_pixels": int(m.sum()),
            "file": str(out_png)}


def run_query(run_dir: str, text: str, top: int = 3, frame: Optional[int] = None,
              encoder: Optional[TextEncoder] = None, out: Optional[str] = None, tau: float = 0.01,
              dataset: Optional[str] = None, render: bool = True) -> dict:
    """Answer ``text`` on a saved run; writes ``OUT/<query>.json``, ``.ply`` and ``.png`` (OUT = RUN/query)."""
    from ..config import load_run_config

    run = Path(run_dir)
    grid = read_grid(run / "grid.npz")
    tpath = run / "text_embeddings.npz"
    if not tpath.exists():
        raise DataError(tpath, "not found: the run had no vocabulary (priors/text_embeddings.npz)")
    vocab = read_text_embeddings(tpath)
    if grid["F"].shape[1] != vocab.embeddings.shape[1]:
        raise DataError(run / "grid.npz", f"features are {grid['F'].shape[1]}-d, the vocabulary "
                                          f"{vocab.embeddings.shape[1]}-d")
    q = query_embedding(text, vocab, str(tpath), encoder)
    own = vocab.index(text)
    neg = np.delete(vocab.embeddings, own, axis=0) if own is not None else vocab.embeddings
    cos, rel = voxel_relevance(grid["F"], grid["C"], q, neg, tau)
    table = []
    if (run / "instances.json").exists():
        table = json.loads((run / "instances.json").read_text()).get("instances", [])
    ids, icos, irel = instance_relevance(grid["F"], grid["C"], grid["T"], np.vstack([q[None, :], neg]), tau)
    ranked = rank_instances(grid["T"], ids, icos[:, 0], irel[:, 0], rel, table)
    chosen_ids = highlighted(ranked, top)
    chosen = np.isin(grid["T"], chosen_ids) & (grid["T"] >= 0)
    centers = (grid["coords"].astype(np.float64) + 0.5) * grid["voxel_size"]
    out_dir = Path(out) if out else run / "query"
    out_dir.mkdir(parents=True, exist_ok=True)
    slug = _slug(text)
    col = _relevance_colours(rel, chosen)
    write_vertex_ply(out_dir / f"{slug}.ply", [
        ("x", centers[:, 0].astype(np.float32)), ("y", centers[:, 1].astype(np.float32)),
        ("z", centers[:, 2].astype(np.float32)), ("cosine", cos), ("relevance", rel),
        ("instance", grid["T"].astype(np.int32)), ("red", col[:, 0]), ("green", col[:, 1]), ("blue", col[:, 2])])
    result = {"query": text, "in_vocabulary": own is not None, "tau": tau, "top": ranked[:top],
              "highlighted": chosen_ids,
              "instances_ranked": len(ranked), "voxels_relevant": int(np.sum(rel > 0.5)),
              "files": {"ply": str(out_dir / f"{slug}.ply")}}
    if render:
        cfg, extra = load_run_config(run / "config.yaml")
        data = dataset or extra.get("dataset")
        if data and Path(data).exists():
            result["render"] = render_highlight(run, cfg, data, frame, centers[chosen], grid["voxel_size"],
                                                out_dir / f"{slug}.png", chosen_ids)
            result["files"]["png"] = result["render"]["file"]
        else:
            result["render"] = None
            result["render_skipped"] = f"dataset {data!r} not found: pass --dataset to render"
    write_json(out_dir / f"{slug}.json", result)
    return result
