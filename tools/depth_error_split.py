#!/usr/bin/env python3
"""Where a map's depth error sits on a synthetic scene: by distance and by surface tilt.

    python tools/depth_error_split.py RUN SCENE [--views keyframes|non_keyframes]

On the quality views of RUN (quality.json), away from depth edges of the noise-free depth (ray cast again
from the scene's generator; ``depth_edges`` of tools/make_results.py), the map's depth as it outputs it
(``mapping.depth.eval``, median) against the noise-free depth and against the observed one, with the
sensor's own noise (observed - noise-free) beside it, binned by the noise-free depth (0.5 m bins) and by
the cosine between the surface normal and the ray (fitted to the noise-free depth, ``surface_frames``).
*share of L1* = that bin's part of the view's depth L1 against the observed depth (cm).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def binned(key: np.ndarray, edges: np.ndarray, min_count: int, **columns: np.ndarray) -> list:
    """Rows (lo, hi, share of all entries, {name: mean of that column over the entries with lo <= key < hi})
    for each bin of ``edges`` holding at least ``min_count`` entries."""
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (key >= lo) & (key < hi)
        if m.sum() >= min_count:
            rows.append((float(lo), float(hi), float(m.mean()), {k: float(c[m].mean()) for k, c in columns.items()}))
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("scene", type=Path, help="the synthetic scene RUN mapped (with scene.json)")
    ap.add_argument("--views", default="keyframes", choices=("keyframes", "non_keyframes"))
    ap.add_argument("--samples", type=int, default=20000, help="pixels per view for the tilt fit")
    args = ap.parse_args()

    from make_results import depth_edges

    from onlinepg_ti import backend
    from onlinepg_ti.config import load_run_config
    from onlinepg_ti.io.detect import open_sequence
    from onlinepg_ti.io.gaussian_ply import read_gaussian_ply
    from onlinepg_ti.mapping.insertion import surface_frames
    from onlinepg_ti.raster.rasterizer import Camera, RasterConfig, Rasterizer, rendered_depth
    from onlinepg_ti.synth.render import raycast
    from onlinepg_ti.synth.scene import build_scene

    meta = args.scene / "scene.json"
    if not meta.exists():
        raise SystemExit(f"{meta}: not found (a synthetic scene written by `onlinepg-ti synth` is needed)")
    for f in ("quality.json", "map.ply", "config.yaml"):
        if not (args.run / f).exists():
            raise SystemExit(f"{args.run / f}: not found (run `onlinepg-ti run` with quality views first)")
    backend.init("cpu")
    opts = json.loads(meta.read_text())["summary"]["options"]
    prims = build_scene(opts["scene"], opts["seed"]).arrays()
    seq = open_sequence(args.scene)
    run_cfg = load_run_config(args.run / "config.yaml")[0]
    mcfg = run_cfg.mapping
    g = read_gaussian_ply(args.run / "map.ply")
    ras = Rasterizer(RasterConfig.from_settings(run_cfg.raster))  # the run's splat depth
    rng = np.random.default_rng(0)
    z_all, map_err, obs_err, noise, cos_all, cos_err, cos_obs = [], [], [], [], [], [], []
    pixels = 0
    frames = json.loads((args.run / "quality.json").read_text())[args.views]["frames"]
    for r in frames:
        f = seq.load(r["frame"])
        clean = raycast(f.pose, f.intrinsics, prims)[0]
        valid = f.depth > 0
        out = ras.render(g, Camera.from_intrinsics(f.pose, f.intrinsics), median=True,
                         surface=(mcfg.depth.surface_band, mcfg.depth.surface_band_rel))
        d = rendered_depth(out, mcfg.depth.eval, mcfg.depth.alpha_floor)
        flat = valid & ~depth_edges(clean)
        pixels += valid.sum()
        z_all.append(clean[flat])
        map_err.append((d - clean)[flat])
        obs_err.append((d - f.depth)[flat])
        noise.append((f.depth - clean)[flat])
        v, u = np.nonzero(flat)
        pick = rng.choice(len(v), min(args.samples, len(v)), replace=False)
        v, u = v[pick], u[pick]
        k = f.intrinsics
        _, cos, _ = surface_frames(clean, v, u, k.fx, k.fy, k.cx, k.cy, 2)
        cos_all.append(cos)
        cos_err.append((d - clean)[v, u])
        cos_obs.append((d - f.depth)[v, u])
    z, e, o, n = map(np.concatenate, (z_all, map_err, obs_err, noise))
    c, ce, co = map(np.concatenate, (cos_all, cos_err, cos_obs))
    print(f"{args.run}: {len(frames)} {args.views}, away from depth edges "
          f"({100 * len(z) / pixels:.1f}% of the valid pixels)")
    print("| depth (m) | share | sensor noise (cm) | map vs noise-free (cm) | signed (cm) | map vs observed (cm) "
          "| share of L1 (cm) |")
    print("|---|---|---|---|---|---|---|")
    for lo, hi, share, m in binned(z, np.arange(0.0, 8.01, 0.5), 100, noise=100 * np.abs(n), err=100 * np.abs(e),
                                   signed=100 * e, obs=100 * np.abs(o)):
        print(f"| {lo:.1f}-{hi:.1f} | {share:.3f} | {m['noise']:.2f} | {m['err']:.2f} | {m['signed']:+.2f} | "
              f"{m['obs']:.2f} | {m['obs'] * share * len(z) / pixels:.3f} |")
    print()
    print("| cos(normal, ray) | share | map vs noise-free (cm) | map vs observed (cm) |")
    print("|---|---|---|---|")
    for lo, hi, share, m in binned(c, np.linspace(0.0, 1.0, 11), 50, err=100 * np.abs(ce), obs=100 * np.abs(co)):
        print(f"| {lo:.1f}-{hi:.1f} | {share:.3f} | {m['err']:.2f} | {m['obs']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
