#!/usr/bin/env python3
"""Regenerate docs/RESULTS.md: every figure in it comes from this script.

    python tools/make_results.py [--work runs/results] [--dim 512] [--seeds 0 1 2] [--fresh]

It synthesises the benchmark scenes (reusing ones already rendered with the same options unless --fresh),
runs ``onlinepg-ti run`` on each, evaluates, and writes the tables with the machine and date. About 6 hours
on 2 CPU cores with the defaults (the stamps of the 2026-12 results, 2-core Xeon and EPYC VMs): the mapping
section about 70 min, most of it the 1000-frame apartment; the frames-between-keyframes section about 45; the
keyframe-cost benchmark on that apartment about 18 (with the apartment's synthesis); the insertion-density
runs about 14-21; the stretch-clearance runs about 42; the free-space-pruning runs about 37; the panoptic
section (128 runs: the defaults, the paper-exact mode, the reference and the ablations on 10 seeds of two
presets, with the scenes' synthesis about 70 more) about 36; the speed section (the default room against the previous default, 3 rounds, and the apartment) about 25; the archs section
35-50, its Vulkan runs going through Mesa's software driver where no GPU is present; the fuzzed reader suite's
long run (``--sections fuzz``) about 15-25; the rest about 15 together.

Each section is a ``Section``: ``NAME_run`` does its experiments and returns a record (docs/results/NAME.json),
``NAME_render`` writes its markdown from that record alone, the prose from tools/results_prose/NAME.md (a
``str.format`` template). ``--render`` rewrites sections' text from their records without running anything.
"""
from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import os
import platform
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Optional, Sequence

ROOT = Path(__file__).resolve().parents[1]
PROSE = ROOT / "tools" / "results_prose"  # each section's text, its figures as {fields}


def prose(name: str, **fields) -> str:
    """Section ``name``'s markdown: its template, tools/results_prose/NAME.md, with ``fields`` filled in
    (``str.format``: a table goes in whole, a number with its format spec in the template)."""
    return (PROSE / f"{name}.md").read_text().format(**fields)


def table(header: Sequence[str], rows: Iterable[Sequence]) -> str:
    """A markdown table: the header cells, then a line per row of already formatted cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


@dataclass(frozen=True)
class Section:
    """One section of RESULTS.md. ``run(opts)`` does its experiments and returns the record kept in
    docs/results/NAME.json; ``render(record, opts)`` writes the section's markdown from that record alone (its
    prose from ``prose``), so a change of wording re-renders from the record without rerunning anything
    (``--render``), and tests/test_results_tools.py checks every stored section renders back to itself."""

    run: Callable[[argparse.Namespace], Any]
    render: Callable[[Any, argparse.Namespace], str]


def machine() -> str:
    cpu = "unknown CPU"
    with contextlib.suppress(OSError):  # not Linux: no /proc
        cpu = next(l for l in open("/proc/cpuinfo") if l.startswith("model name")).split(":", 1)[1].strip()
    import cv2
    import numpy
    import scipy
    import taichi

    mem = ""
    with contextlib.suppress(OSError, StopIteration):
        kb = int(next(l for l in open("/proc/meminfo") if l.startswith("MemTotal")).split()[1])
        mem = f", {kb / 2**20:.0f} GiB RAM"
    tv = ".".join(map(str, taichi.__version__)) if isinstance(taichi.__version__, tuple) else taichi.__version__
    return (f"{cpu}, {os.cpu_count()} cores{mem}; {platform.system()} {platform.release()}; Python "
            f"{platform.python_version()}, numpy {numpy.__version__}, scipy {scipy.__version__}, OpenCV "
            f"{cv2.__version__}, Taichi {tv}")


def cli(*args) -> None:
    # a section regenerates its runs: a folder holding one made with an older default is replaced
    cmd = [sys.executable, "-m", "onlinepg_ti.cli", *map(str, args), *(["--overwrite"] if args[0] == "run" else [])]
    print("$", "onlinepg-ti", *map(str, args), flush=True)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def ensure_scene(work: Path, scene: str, noise: str, seed: int, dim: int, fresh: bool) -> tuple:
    out = work / "scenes" / f"{scene}_{noise}_s{seed}_d{dim}"
    meta = out / "scene.json"
    if not fresh and meta.exists():
        s = json.loads(meta.read_text())["summary"]
        if s["options"]["dim"] == dim and s["options"]["noise"] == noise:
            return out, s["seconds"]
    t0 = time.time()
    cli("synth", out, "--scene", scene, "--noise", noise, "--seed", seed, "--dim", dim)
    return out, round(time.time() - t0, 1)


def reference_run(opts) -> list:
    """The numpy reference fusion on the room, per prior-noise preset and seed."""
    work = Path(opts.work)
    rows = []
    for noise in ("clean", "realistic", "harsh"):
        for seed in opts.seeds:
            scene, synth_s = ensure_scene(work, "room", noise, seed, opts.dim, opts.fresh)
            run = work / "runs" / f"reference_{scene.name}"
            cli("run", scene, "--out", run, "--set", "mapping.enabled=false",  # the grids do not use the Gaussians
                "--set", "fusion.method=reference")
            m = json.loads((run / "metrics.json").read_text())
            t = json.loads((run / "timings.json").read_text())
            s = next(iter(m["scenes"].values()))
            rows.append(dict(noise=noise, seed=seed, **{k: s[k] for k in ("mIoU", "mAcc", "PRQ_T", "PRQ_S", "coverage")},
                             fps=t["fps"], wall_s=t["wall_s"], keyframes=t["keyframes"], synth_s=synth_s,
                             rss=t["peak_rss_mb"]))
    return rows


def reference_render(rows: list, opts) -> str:
    runs = table(["noise", "seed", "mIoU", "mAcc", "PRQ(T)", "PRQ(S)", "coverage", "run wall (s)", "FPS",
                  "peak RSS (MB)"],
                 [[r["noise"], r["seed"], f"{r['mIoU']:.2f}", f"{r['mAcc']:.2f}", f"{r['PRQ_T']:.2f}",
                   f"{r['PRQ_S']:.2f}", f"{r['coverage']:.1f}", f"{r['wall_s']:.1f}", f"{r['fps']:.1f}",
                   f"{r['rss']:.0f}"] for r in rows])
    means = []
    for noise in ("clean", "realistic", "harsh"):
        rs = [r for r in rows if r["noise"] == noise]
        means.append([noise] + [f"{sum(r[k] for r in rs) / len(rs):.2f}" for k in ("mIoU", "mAcc", "PRQ_T", "PRQ_S")])
    synth = [r["synth_s"] for r in rows]
    return prose("reference", dim=opts.dim, table=runs, means=table(["noise", "mIoU", "mAcc", "PRQ(T)", "PRQ(S)"],
                                                                     means),
                 synth_min=min(synth), synth_max=max(synth))


REAL_SCENES = ("redwood-livingroom1-micro", "redwood-rgbd-5")  # the real frames in ../shared/data


def real_run(opts) -> list:
    """The reference fusion's geometry on the real frames (no priors there)."""
    import numpy as np

    rows = []
    for name in REAL_SCENES:
        src = ROOT.parent / "shared" / "data" / name
        if not src.is_dir():
            continue
        run = Path(opts.work) / "runs" / f"reference_{name}"
        cli("run", src, "--out", run, "--set", "mapping.enabled=false", "--set", "fusion.method=reference")
        t = json.loads((run / "timings.json").read_text())
        with np.load(run / "grid.npz") as g:
            vox = len(g["coords"])
        rows.append(dict(name=name, frames=t["frames"], keyframes=t["keyframes"], voxels=vox, wall_s=t["wall_s"],
                         fps=t["fps"]))
    return rows


def real_render(rows: list, opts) -> str:
    got = {r["name"]: r for r in rows}
    items = [f"- `{n}`: {got[n]['frames']} frames, {got[n]['keyframes']} keyframes, {got[n]['voxels']} occupied "
             f"3 cm voxels, {got[n]['wall_s']:.1f} s ({got[n]['fps']:.1f} FPS). No priors there, so no classes or "
             "instances." if n in got else f"- {n}: not present at {ROOT.parent / 'shared' / 'data' / n}, skipped."
             for n in REAL_SCENES]
    return prose("real", items="\n".join(items))


def raster_run(opts) -> dict:
    """The rasterizer benchmark of issue 3: the same command a user runs, ``onlinepg-ti bench raster``: every
    arch against numpy, every CPU schedule pair on one case, and the two bin culls, each in one run."""
    from onlinepg_ti import backend
    from onlinepg_ti.bench.raster import bench_raster

    archs = [a for a in backend.available() if a in ("cpu", "vulkan", "cuda")]
    return {"archs": bench_raster(archs, [(640, 480), (320, 240)], [10000, 100000, 300000], repeat=3,
                                  numpy_repeat=1),
            # what `bench raster --forward rows pixels --backward rows tiles pixels --archs cpu` prints
            "schedules": bench_raster(["cpu"], [(320, 240)], [100000], repeat=5, with_numpy=False,
                                      forwards=("rows", "pixels"), backwards=("rows", "tiles", "pixels")),
            # `bench raster --bin-cull ellipse box`
            "culls": bench_raster(["cpu"], [(640, 480), (320, 240)], [100000, 300000], repeat=5, with_numpy=False,
                                  bin_culls=("ellipse", "box"))}


def raster_render(record: dict, opts) -> str:
    archs = table(["arch", "schedules (fwd/bwd)", "image", "Gaussians", "pairs", "contrib/px", "fwd (ms)",
                   "fwd+bwd (ms)", "numpy fwd (ms)", "numpy fwd+bwd (ms)", "x fwd", "x fwd+bwd"],
                  [[r["arch"], f"{r['forward']}/{r['backward']}", f"{r['width']}x{r['height']}", r["gaussians"],
                    r["pairs"], f"{r['mean_last']:.0f}", f"{r['fwd_ms']:.1f}", f"{r['fwdbwd_ms']:.1f}",
                    f"{r['numpy_fwd_ms']:.0f}", f"{r['numpy_fwdbwd_ms']:.0f}", f"{r['speedup_fwd']:.1f}",
                    f"{r['speedup_fwdbwd']:.1f}"] for r in record["archs"]])
    schedules = table(["forward", "backward", "fwd (ms)", "fwd+bwd (ms)"],
                      [[r["forward"], r["backward"], f"{r['fwd_ms']:.1f}", f"{r['fwdbwd_ms']:.1f}"]
                       for r in record["schedules"]])
    c = record["culls"]
    culls = table(["image", "Gaussians", "pairs, ellipse", "pairs, box", "fwd ellipse / box (ms)",
                   "fwd+bwd ellipse / box (ms)", "box / ellipse, fwd+bwd"],
                  [[f"{e['width']}x{e['height']}", e["gaussians"], e["pairs"], b["pairs"],
                    f"{e['fwd_ms']:.1f} / {b['fwd_ms']:.1f}", f"{e['fwdbwd_ms']:.1f} / {b['fwdbwd_ms']:.1f}",
                    f"{b['fwdbwd_ms'] / e['fwdbwd_ms']:.2f}"] for e, b in zip(c[0::2], c[1::2])])
    return prose("raster", archs=archs, schedules=schedules, culls=culls)


MAPPING_SPEED = ["--set", "mapping.render_scale=0.5"]  # the speed setting; the rest is the paper's


def _mapping_run(src: Path, run: Path, *extra) -> dict:
    cli("run", src, "--out", run, "--no-eval", *MAPPING_SPEED, *extra)
    t = json.loads((run / "timings.json").read_text())
    q = json.loads((run / "quality.json").read_text()) if (run / "quality.json").exists() else None
    return {"timings": t, "quality": q}


SETTINGS_DEPTH = "depth_l1_cm_median"  # the reading the settings sections compare (the default output until
#                                       the surface depth became it; the mapping section has every reading)


QUALITY_HEADER = ["keyframes PSNR (dB)", "keyframes depth L1 (cm)", "non-keyframes PSNR (dB)",
                  "non-keyframes depth L1 (cm)", "FPS"]  # quality_cells' columns


def setting_rows(rows: dict, setting: Callable[[str], str], before=lambda r: [], after=lambda r: []) -> list:
    """A settings table's rows from a record of runs keyed "scene/value": the scene's name, ``setting(value)``,
    ``before(run)``, its Gaussians, its ``quality_cells``, ``after(run)``."""
    return [[LONG_SCENE_NAMES[name.split("/")[0]], setting(name.split("/")[1])] + before(r)
            + [r["timings"]["gaussians"], quality_cells(r)] + after(r) for name, r in rows.items()]


def quality_cells(run: dict) -> str:
    """A run's keyframes PSNR | depth L1 | non-keyframes PSNR | depth L1 | FPS, as the settings tables print them
    (depth L1: the median reading, ``SETTINGS_DEPTH``)."""
    t, q = run["timings"], run["quality"]
    kf, nk = q["keyframes"], q["non_keyframes"]
    return (f"{kf['psnr']:.2f} | {kf[SETTINGS_DEPTH]:.2f} | {nk['psnr']:.2f} | {nk[SETTINGS_DEPTH]:.2f} | "
            f"{t['fps']:.2f}")


def depth_edges(depth, margin: int = 2):
    """Pixels within ``margin`` pixels of a depth discontinuity (a 4-neighbour farther than max(5 cm, 3 %):
    ``insertion.depth_jumps``, the test edge-aware insertion uses)."""
    from scipy.ndimage import binary_dilation

    from onlinepg_ti.mapping.insertion import depth_jumps

    return binary_dilation(depth_jumps(depth), iterations=margin)


def keyframe_cost_fit(per: list) -> dict:
    """How a keyframe's optimisation time depends on its views' load and on the map's size, over the keyframes
    with a full history (the most renders): least squares ms per render = a + b pairs/1e5 + c Gaussians/1e5,
    and the straight-line slopes of optimise s per keyframe and pairs per render against the map size."""
    import numpy as np

    full = max(r["renders"] for r in per)
    rs = [r for r in per if r["renders"] == full and r["pairs_per_render"] >= 0]
    G = np.array([r["gaussians"] for r in rs], np.float64) / 1e5
    P = np.array([r["pairs_per_render"] for r in rs], np.float64) / 1e5
    ms = np.array([1000 * r["optimize_s"] / r["renders"] for r in rs])
    X = np.stack([np.ones_like(G), P, G], 1)
    coef, *_ = np.linalg.lstsq(X, ms, rcond=None)
    opt = np.array([r["optimize_s"] for r in rs])
    slope = lambda y: float(np.polyfit(G, y, 1)[0])
    return {"keyframes": len(rs), "renders": full, "a_ms": float(coef[0]), "ms_per_1e5_pairs": float(coef[1]),
            "ms_per_1e5_gaussians": float(coef[2]), "residual_ms": float(np.std(ms - X @ coef)),
            "ms_min": float(ms.min()), "ms_max": float(ms.max()), "gaussians_min": float(G.min() * 1e5),
            "gaussians_max": float(G.max() * 1e5), "opt_s_per_1e5_gaussians": slope(opt),
            "pairs_per_1e5_gaussians": slope(P * 1e5), "pairs_corr": float(np.corrcoef(G, P)[0, 1])}


def clean_depth_check(scene: Path, run: Path, quality: dict, readings=("median", "normalized"),
                      splat_depth: Optional[str] = None) -> dict:
    """Synthetic scenes: on the quality views, the sensor's noise floor (mean |observed - noise-free depth|)
    and the map's depth L1 against the observed and the noise-free depth, over the pixels with valid observed
    depth (those the headline depth L1 averages), also split into pixels near a depth edge of the noise-free
    depth (``depth_edges``) and the rest, for each of ``readings`` of the map's depth (``rendered_depth``).
    The noise-free depth is ray cast again from the scene's generator. The map is rendered with the run's
    ``raster`` settings, or with ``splat_depth`` in place of the run's where given."""
    import numpy as np

    from onlinepg_ti import backend
    from onlinepg_ti.config import load_run_config
    from onlinepg_ti.io.detect import open_sequence
    from onlinepg_ti.io.gaussian_ply import read_gaussian_ply
    from onlinepg_ti.raster.rasterizer import Camera, RasterConfig, Rasterizer, rendered_depth
    from onlinepg_ti.synth.render import raycast
    from onlinepg_ti.synth.scene import build_scene

    backend.init("cpu")
    opts = json.loads((scene / "scene.json").read_text())["summary"]["options"]
    prims = build_scene(opts["scene"], opts["seed"]).arrays()
    seq = open_sequence(scene)
    g = read_gaussian_ply(run / "map.ply")
    run_cfg = load_run_config(run / "config.yaml")[0]
    if splat_depth is not None:
        run_cfg.raster.splat_depth = splat_depth
    ras = Rasterizer(RasterConfig.from_settings(run_cfg.raster))  # the run's splat depth (or the one asked)
    floor_of = run_cfg.mapping.depth.alpha_floor
    band = (run_cfg.mapping.depth.surface_band, run_cfg.mapping.depth.surface_band_rel)
    out = {}
    for view in ("keyframes", "non_keyframes"):
        acc = {mode: {k: [] for k in ("obs", "err", "edge", "flat", "signed", "tz")} for mode in readings}
        floor, edge_share = [], []
        for r in quality[view]["frames"]:
            f = seq.load(r["frame"])
            clean = raycast(f.pose, f.intrinsics, prims)[0]
            valid = f.depth > 0
            out_r = ras.render(g, Camera.from_intrinsics(f.pose, f.intrinsics), median=True, surface=band)
            edge = depth_edges(clean)
            flat = valid & ~edge
            floor.append(np.abs(f.depth[valid] - clean[valid]).mean() * 100)
            edge_share.append((valid & edge).sum() / valid.sum())
            for mode in readings:
                rendered = rendered_depth(out_r, mode, floor_of)
                e = np.abs(rendered - clean) * 100
                a = acc[mode]
                a["obs"].append(np.abs(rendered - f.depth)[valid].mean() * 100)
                a["err"].append(e[valid].mean())
                a["edge"].append(e[valid & edge].mean() if (valid & edge).any() else np.nan)
                a["flat"].append(e[flat].mean())
                a["signed"].append((rendered - clean)[flat].mean() * 100)
                # the expected depth sum w_i z_i falls short of the surface by about T z where T is left over
                a["tz"].append(((1.0 - out_r.alpha) * clean)[flat].mean() * 100)
        out[view] = {"noise_floor_cm": float(np.mean(floor)), "edge_share": float(np.mean(edge_share)),
                     "readings": {mode: {"depth_l1_cm": float(np.mean(a["obs"])),
                                         "depth_l1_clean_cm": float(np.mean(a["err"])),
                                         "depth_l1_clean_edge_cm": float(np.nanmean(a["edge"])),
                                         "depth_l1_clean_off_edge_cm": float(np.mean(a["flat"])),
                                         "signed_clean_off_edge_cm": float(np.mean(a["signed"])),
                                         "residual_Tz_off_edge_cm": float(np.mean(a["tz"]))}
                                  for mode, a in acc.items()}}
    return out


# the two scenes issue 4's quality targets name, as the mapping and archs tables label them
SCENE_NAMES = {"room": "room (synthetic, realistic priors, seed 0)", "redwood": "redwood-livingroom1-micro (real)"}
LONG_SCENE_NAMES = dict(SCENE_NAMES, apartment="apartment (synthetic, realistic priors, seed 0, 1000 frames)")


def ensure_apartment(work: Path, dim: int, fresh: bool) -> Path:
    """The 1000-frame apartment (50 keyframes) the per-keyframe cost is measured on."""
    apt = work / "scenes" / f"apartment_realistic_s0_d{dim}_f1000"
    if fresh or not (apt / "scene.json").exists():
        cli("synth", apt, "--scene", "apartment", "--noise", "realistic", "--seed", 0, "--dim", dim, "--frames", 1000)
    return apt


def ensure_slow_room(work: Path, dim: int, fresh: bool) -> Path:
    """The room's camera path sampled at 1500 frames instead of 300: the same views, a fifth of the motion per
    frame (about Redwood's), for the frames-between-keyframes section."""
    slow = work / "scenes" / f"room_realistic_s0_d{dim}_f1500"
    if fresh or not (slow / "scene.json").exists():
        cli("synth", slow, "--scene", "room", "--noise", "realistic", "--seed", 0, "--dim", dim, "--frames", 1500)
    return slow


REDWOOD = ROOT.parent / "shared" / "data" / "redwood-livingroom1-micro"  # the real frames issue 4 names


def room_and_redwood(work: Path, dim: int, fresh: bool) -> list:
    """[("room", its scene), ("redwood", the real frames)], the second only where ../shared has them: the two
    scenes the settings sections run each setting on."""
    room, _ = ensure_scene(work, "room", "realistic", 0, dim, fresh)
    return [("room", room)] + ([("redwood", REDWOOD)] if REDWOOD.is_dir() else [])


# The mapping section's runs, in order, the default room first: (record key, scene, run folder, --set
# settings, its row in the quality table (None: none), its row in the speed table)
MAPPING_EXPERIMENTS = (
    ("room", "room", "mapping_room", (),
     SCENE_NAMES["room"],
     "room, batch all (paper)"),
    ("room_batch_one", "room", "mapping_room_one", ("mapping.batch=one",),
     None,
     "room, batch one (1 view per iteration)"),
    # every bin of a Gaussian's box listed (the earlier default): the same images, longer lists
    ("room_box_cull", "room", "mapping_room_box_cull", ("raster.bin_cull=box",),
     "room, every bin of a Gaussian's box listed (`raster.bin_cull=box`)",
     "room, `raster.bin_cull=box`"),
    # the depth the loss reads, the other way (SplaTAM's): what the default's choice changes
    ("room_expected", "room", "mapping_room_expected", ("mapping.depth.render=expected",),
     "room, trained on the expected depth (`mapping.depth.render=expected`)",
     "room, `mapping.depth.render=expected`"),
    # and the median depth the map outputs, as the loss's depth too
    ("room_median_loss", "room", "mapping_room_median_loss", ("mapping.depth.render=median",),
     "room, trained on the median depth (`mapping.depth.render=median`)",
     "room, `mapping.depth.render=median`"),
    ("room_edge_aware", "room", "mapping_room_edge_aware", ("mapping.insert.edge_aware=true",),
     "room, `mapping.insert.edge_aware=true`",
     "room, `mapping.insert.edge_aware=true`"),
    # the (and SplaTAM's) isotropic new Gaussians, against the default's surface-aligned ones
    ("room_isotropic", "room", "mapping_room_isotropic", ("mapping.insert.shape=isotropic",),
     "room, isotropic new Gaussians (`mapping.insert.shape=isotropic`)",
     "room, `mapping.insert.shape=isotropic`"),
    # new Gaussians where their ray meets the plane fitted around their pixel, not at its own noisy depth
    ("room_plane_depth", "room", "mapping_room_plane_depth", ("mapping.insert.depth=plane",),
     "room, new Gaussians on their fitted plane (`mapping.insert.depth=plane`)",
     "room, `mapping.insert.depth=plane`"),
    # optimised at the full 640x480 (the later --set wins): what the half-resolution speed setting costs
    ("room_full_res", "room", "mapping_room_full_res", ("mapping.render_scale=1.0",),
     "room, optimised at 640x480 (`mapping.render_scale=1.0`)",
     "room, optimised at 640x480 (`mapping.render_scale=1.0`)"),
    ("redwood", "redwood", "mapping_redwood", (),
     SCENE_NAMES["redwood"],
     "redwood-livingroom1-micro"),
    ("redwood_box_cull", "redwood", "mapping_redwood_box_cull", ("raster.bin_cull=box",),
     "redwood-livingroom1-micro, every bin of a Gaussian's box listed (`raster.bin_cull=box`)",
     "redwood-livingroom1-micro, `raster.bin_cull=box`"),
    ("redwood_no_fill", "redwood", "mapping_redwood_no_fill", ("mapping.insert.fill_holes=false",),
     "redwood-livingroom1-micro, `mapping.insert.fill_holes=false`",
     "redwood-livingroom1-micro, `mapping.insert.fill_holes=false`"),
    ("redwood_isotropic", "redwood", "mapping_redwood_isotropic", ("mapping.insert.shape=isotropic",),
     "redwood-livingroom1-micro, isotropic new Gaussians (`mapping.insert.shape=isotropic`)",
     "redwood-livingroom1-micro, `mapping.insert.shape=isotropic`"),
    ("redwood_plane_depth", "redwood", "mapping_redwood_plane_depth", ("mapping.insert.depth=plane",),
     "redwood-livingroom1-micro, new Gaussians on their fitted plane (`mapping.insert.depth=plane`)",
     "redwood-livingroom1-micro, `mapping.insert.depth=plane`"),
    ("redwood_full_res", "redwood", "mapping_redwood_full_res", ("mapping.render_scale=1.0",),
     "redwood-livingroom1-micro, optimised at 640x480 (`mapping.render_scale=1.0`)",
     "redwood-livingroom1-micro, optimised at 640x480 (`mapping.render_scale=1.0`)"),
    ("apartment", "apartment", "mapping_apartment", (),
     "apartment (synthetic, 1000 frames)",
     "apartment (1000 frames)"),
    # the depth cull with one fixed 9-px box (the default before the growing boxes): what they change
    ("apartment_fixed_box", "apartment", "mapping_apartment_fixed_box", ("mapping.cull.depth_max_window=9",),
     "apartment, one fixed 9-px depth-cull box (`mapping.cull.depth_max_window=9`)",
     "apartment, one fixed 9-px depth-cull box (`mapping.cull.depth_max_window=9`)"),
    ("apartment_no_depth_cull", "apartment", "mapping_apartment_no_depth_cull", ("mapping.cull.depth=false",),
     "apartment, `mapping.cull.depth=false`",
     "apartment, `mapping.cull.depth=false`"),
)
MAPPING_COST_RUNS = (("apartment", "depth cull (default)"), ("apartment_fixed_box", "depth cull, one 9-px box"),
                     ("apartment_no_depth_cull", "no depth cull"))
COMPOSITING_KERNELS = ("raster_forward_kernel", "raster_forward_rows_kernel", "backward_rows_kernel",
                       "backward_tiles_kernel", "backward_pixels_kernel")


def mapping_run(opts) -> dict:
    """Issue 4: map quality at 640x480 on the room and the real Redwood frames, FPS, and per-keyframe cost."""
    work, dim, fresh = Path(opts.work), opts.dim, opts.fresh
    rows = {}
    room, _ = ensure_scene(work, "room", "realistic", 0, dim, fresh)
    rows["room"] = _mapping_run(room, work / "runs" / MAPPING_EXPERIMENTS[0][2])
    rows["room"]["clean"] = clean_depth_check(room, work / "runs" / "mapping_room", rows["room"]["quality"],
                                              ("surface", "median", "normalized"))
    prof_json = work / "runs" / "profile_room.json"
    print("$ python tools/profile_kernels.py --json", prof_json, "-- run", room, "...", flush=True)
    subprocess.run([sys.executable, str(ROOT / "tools" / "profile_kernels.py"), "--json", str(prof_json), "--", "run",
                    str(room), "--out", str(work / "runs" / "profile_room"), "--no-eval", "--overwrite",
                    *MAPPING_SPEED, "--set",
                    "mapping.quality_views=0"], check=True, stdout=subprocess.DEVNULL)
    rows["profile"] = json.loads(prof_json.read_text())
    sources = {"room": room, "redwood": REDWOOD, "apartment": None}
    for key, scene, folder, settings, _, _ in MAPPING_EXPERIMENTS[1:]:
        if scene == "apartment" and sources["apartment"] is None:
            sources["apartment"] = ensure_apartment(work, dim, fresh)
        if sources[scene].is_dir():
            rows[key] = _mapping_run(sources[scene], work / "runs" / folder,
                                     *[x for kv in settings for x in ("--set", kv)])
    for key in ("apartment", "apartment_fixed_box", "apartment_no_depth_cull"):
        rows[key]["cost_fit"] = keyframe_cost_fit(rows[key]["timings"]["per_keyframe"])
    return rows


def mapping_render(rows: dict, opts) -> str:
    quality = []
    for key, _, _, _, name, _ in MAPPING_EXPERIMENTS:
        for view in ("keyframes", "non_keyframes") if key in rows and name else ():
            q = rows[key]["quality"][view]
            quality.append([name, f"{q['views']} {view.replace('_', '-')}", f"{q['psnr']:.2f}"]
                           + [f"{q[k]:.2f}" for k in ("depth_l1_cm", "depth_l1_cm_median", "depth_l1_cm_normalized",
                                                      "depth_l1_cm_expected")]
                           + [f"{100 * q['coverage']:.1f}%", f"{100 * q['kf_seen']:.1f}%"]
                           + [f"{q[k]:.2f}" for k in ("psnr_covered", "psnr_depth_masked", "psnr_seen_exact")])
    c = rows["room"]["clean"]
    clean = [[view.replace("_", "-"), mode, f"{c[view]['noise_floor_cm']:.2f}", f"{r['depth_l1_cm']:.2f}",
              f"{r['depth_l1_clean_cm']:.2f}", f"{100 * c[view]['edge_share']:.1f}%", f"{r['depth_l1_clean_edge_cm']:.2f}",
              f"{r['depth_l1_clean_off_edge_cm']:.2f}", f"{r['signed_clean_off_edge_cm']:.2f}",
              f"{r['residual_Tz_off_edge_cm']:.2f}"]
             for view in ("keyframes", "non_keyframes") for mode, r in c[view]["readings"].items()]
    speed = []
    for key, _, _, _, _, label in MAPPING_EXPERIMENTS:
        if key in rows:
            t = rows[key]["timings"]
            st = t["stages_s"]
            speed.append([label, t["frames"], t["keyframes"], t["gaussians"], f"{t['wall_s']:.1f}", f"{t['fps']:.2f}"]
                         + [f"{st[k]:.1f}" for k in ("preprocess", "optimize", "cluster", "fuse")]
                         + [f"{st['optimize'] / max(t['keyframes'], 1):.2f}", f"{t['peak_rss_mb']:.0f}"])
    prof = rows["profile"]
    kern = {r["kernel"]: r for r in prof["kernels"]}
    raster_s = sum(kern[k]["seconds"] for k in COMPOSITING_KERNELS if k in kern)
    profile = [[f"`{r['kernel']}`", r["calls"], f"{r['first_ms']:.0f}", f"{r['ms_per_call']:.2f}", f"{r['seconds']:.1f}"]
               for r in prof["kernels"][:8]]
    cost, fits = [], []
    for key, label in MAPPING_COST_RUNS:
        per = rows[key]["timings"]["per_keyframe"]
        for a in range(0, len(per), 10):
            blk = per[a:a + 10]
            m = lambda k: sum(r[k] for r in blk) / len(blk)
            ns = sum(r["optimize_s"] for r in blk) / sum(r["renders"] * r["pairs_per_render"] for r in blk) * 1e9
            cost.append([label, f"{a + 1}-{a + len(blk)}", blk[-1]["gaussians"], f"{m('touching'):.0f}",
                         f"{m('behind'):.0f}", f"{m('optimised'):.0f}", f"{m('pairs_per_render'):.0f}",
                         f"{m('optimize_s'):.2f}", f"{ns:.0f}", f"{m('insert_s'):.3f}"])
        f = rows[key]["cost_fit"]
        fits.append([label, f"{f['gaussians_min']:.0f} - {f['gaussians_max']:.0f}", f"{f['a_ms']:.1f}",
                     f"{f['ms_per_1e5_pairs']:.1f}", f"{f['ms_per_1e5_gaussians']:.1f}", f"{f['residual_ms']:.1f}",
                     f"{f['ms_min']:.0f} - {f['ms_max']:.0f}", f"{f['pairs_per_1e5_gaussians']:.0f} ({f['pairs_corr']:.2f})",
                     f"{f['opt_s_per_1e5_gaussians']:.2f}"])
    return prose(
        "mapping", prof=prof, raster_s=raster_s, fps_bound=rows["room"]["timings"]["frames"] / raster_s,
        f0=rows[MAPPING_COST_RUNS[0][0]]["cost_fit"],
        quality=table(["scene", "views", "PSNR (dB)", "depth L1 (cm)", "depth L1, median read (cm)",
                       "depth L1, normalized read (cm)", "depth L1, expected read (cm)", "coverage",
                       "seen by a keyframe", "PSNR covered (dB)", "PSNR, SplaTAM protocol (dB)",
                       "PSNR if seen exact (dB)"], quality),
        clean=table(["room views", "depth read", "sensor noise floor: mean abs(observed - noise-free) (cm)",
                     "map depth L1 vs observed (cm)", "map depth L1 vs noise-free (cm)", "pixels near a depth edge",
                     "vs noise-free near edges (cm)", "vs noise-free elsewhere (cm)", "elsewhere, signed (cm)",
                     "elsewhere, T x depth (cm)"], clean),
        speed=table(["run", "frames", "keyframes", "Gaussians", "wall (s)", "FPS", "#1 preprocess + insert (s)",
                     "#2 optimise (s)", "#3 cluster (s)", "#4 fuse (s)", "s per keyframe (optimise)",
                     "peak RSS (MB)"], speed),
        profile=table(["kernel", "calls", "first call (ms; compiles)", "ms per later call", "total (s)"], profile),
        cost=table(["run", "keyframes", "Gaussians at the end of the block", "touching / keyframe", "behind / view",
                    "optimised / keyframe", "pairs per render", "optimise s / keyframe", "ns per pair",
                    "insert s / keyframe"], cost),
        fits=table(["run", "map (Gaussians)", "a (ms)", "b: ms per 100k pairs", "c: ms per 100k Gaussians",
                    "residual std (ms)", "ms per render (min - max)",
                    "pairs per render per 100k Gaussians (correlation)",
                    "optimise s per keyframe per 100k Gaussians"], fits))


KEYFRAME_PROBES, KEYFRAME_ROUNDS = 5, 5


def keyframe_run(opts) -> list:
    """Issue 4's flat cost per keyframe, as a benchmark: ``onlinepg-ti bench keyframe`` on the apartment."""
    work = Path(opts.work)
    apt = ensure_apartment(work, opts.dim, opts.fresh)
    out = work / "runs" / "bench_keyframe.json"
    cli("bench", "keyframe", "--scene", apt, *MAPPING_SPEED, "--probes", KEYFRAME_PROBES, "--repeat",
        KEYFRAME_ROUNDS, "--json", out)
    return json.loads(out.read_text())


def keyframe_render(rows: list, opts) -> str:
    first, last = rows[0], rows[-1]
    rng = lambda v: f"{min(v):.2f} - {max(v):.2f}"
    cells = [[r["keyframe"], r["map_gaussians"], r["touching"], r["optimised"], f"{r['pairs_per_render']:.0f}",
              f"{r['insert_s']:.3f}", f"{r['optimize_full_s']:.2f} ({rng(r['optimize_full_all_s'])})",
              f"{r['optimize_cut_s']:.2f} ({rng(r['optimize_cut_all_s'])})", f"{r['map_overhead_s']:.2f}",
              f"{r['map_wide_full_s']:.3f} / {r['map_wide_cut_s']:.3f}", f"{r['ns_per_pair']:.0f}",
              f"{r['full_vs_first']:.2f}", "yes" if r["same_loss"] else "no"] for r in rows]
    grow = lambda k: last[k] / first[k]
    return prose("keyframe", probes=len(rows), rounds=len(first["optimize_full_all_s"]), spread=replay_spread(rows),
                 table=table(["keyframe", "map Gaussians", "touching", "stepped", "pairs per render", "insert (s)",
                              "optimise, full (s)", "optimise, cut (s)", "full - cut (s)",
                              "map-wide steps, full / cut (s)", "ns per pair", "full / first probe", "same loss"],
                             cells),
                 first=first, last=last, g_map=grow("map_gaussians"), g_full=grow("optimize_full_s"),
                 g_cut=grow("optimize_cut_s"), g_pairs=grow("pairs_per_render"), g_stepped=grow("optimised"),
                 wide_pct=100 * last["map_wide_full_s"] / last["optimize_full_s"],
                 wide=last["map_wide_full_s"] - last["map_wide_cut_s"],
                 last_spread=max(last["optimize_full_all_s"]) - min(last["optimize_full_all_s"]),
                 views=view_load_text(rows))


def replay_spread(rows: list) -> str:
    """How much the rounds of one probe's replays differ, over the probes and both variants: "a-b %"."""
    spread = [100 * (max(v) / min(v) - 1) for r in rows for v in (r["optimize_full_all_s"], r["optimize_cut_all_s"])]
    return f"{min(spread):.0f}-{max(spread):.0f} %"


def view_load_text(rows: list) -> str:
    """The keyframe section's tables of what a probe's views composite at its first render against the draw's
    expectation, and of each probe view's load after it and after each later probe
    (``bench.keyframe.view_load``), and what grew; "" where the record has no view loads."""
    loads = [(r["keyframe"], v) for r in rows for v in r.get("view_loads", [])]
    if not loads:
        return ""
    text = ""
    mean = lambda v: sum(v) / len(v)
    if all(r.get("views_first_pairs") and r.get("pool_first_pairs") for r in rows):
        spread = lambda v: f"{mean(v):.0f}; {min(v)} - {max(v)}" if v else "-"
        cells = []
        for r in rows:
            own, hist, pool = r["views_first_pairs"][0], r["views_first_pairs"][1:], r.get("pool_first_pairs", [])
            cells.append([r["keyframe"], r["map_gaussians"], own, spread(hist), f"{len(pool)}; {spread(pool)}",
                          f"{r['drawn_pairs_per_view']:.0f} / {r['expected_pairs_per_view']:.0f}",
                          f"{r['pairs_per_render']:.0f}", f"{r['optimize_full_s']:.2f}"])
        a, b = rows[0], rows[-1]
        ratio = [r["drawn_pairs_per_view"] / r["expected_pairs_per_view"] for r in rows]
        text += prose("keyframe_draw", a=a, b=b, table=table(
            ["keyframe", "map Gaussians", "own view, first render (pairs)",
             "history views, first render (pairs: mean; min - max)", "pool (views; pairs: mean; min - max)",
             "per view: drawn / expected (pairs)", "all renders (pairs per render)", "optimise, full (s)"], cells),
            x_expected=b["expected_pairs_per_view"] / a["expected_pairs_per_view"],
            x_pool=mean(b["pool_first_pairs"]) / mean(a["pool_first_pairs"]),
            x_drawn=b["drawn_pairs_per_view"] / a["drawn_pairs_per_view"], x_min=min(ratio), x_max=max(ratio))
    pct = lambda a, b: f"{100 * a / max(b, 1):.0f} %"
    cells = []
    for kf, v in loads:
        off = f"{v['off_image']}; {v['off_image_pairs']} ({pct(v['off_image_pairs'], v['pairs'])})" if "off_image" in v else "-"
        cells.append([kf, v["after"], v["map"], v["kept"], v["pairs"], v["hidden"], v["hidden_walked"],
                      f"{v['hidden_pairs']} ({pct(v['hidden_pairs'], v['pairs'])})", off])
    text += prose("keyframe_views", table=table(
        ["view (keyframe)", "after keyframe", "map Gaussians", "touching, kept after the depth cull", "pairs",
         "hidden", "reached", "hidden pairs", "centre off the image (Gaussians; pairs)"], cells))
    grown = [(r["keyframe"], r["view_loads"][0], r["view_loads"][-1]) for r in rows if len(r.get("view_loads", [])) > 1]
    if grown:
        parts = [prose("keyframe_grown_view", kf=kf, x=b["pairs"] / max(a["pairs"], 1),
                       h0=100 * a["hidden_pairs"] / max(a["pairs"], 1), h1=100 * b["hidden_pairs"] / max(b["pairs"], 1),
                       x_shown=(b["pairs"] - b["hidden_pairs"]) / max(a["pairs"] - a["hidden_pairs"], 1),
                       off=prose("keyframe_grown_off", o0=pct(a["off_image_pairs"], a["pairs"]),
                                 o1=pct(b["off_image_pairs"], b["pairs"])) if "off_image" in a else "")
                 for kf, a, b in grown]
        text += prose("keyframe_grown", after=grown[0][2]["after"], parts="; ".join(parts))
    return text


STRIDES = (4, 3, 2)  # mapping.insert.stride: the default, then denser


def stride_run(opts) -> dict:
    """Issue 4's depth targets against the insertion density: room and Redwood at each ``STRIDES``, in one run."""
    work = Path(opts.work)
    rows = {}
    for key, src in room_and_redwood(work, opts.dim, opts.fresh):
        for k in STRIDES:
            rows[f"{key}/{k}"] = _mapping_run(src, work / "runs" / f"stride_{key}_{k}", "--set",
                                              f"mapping.insert.stride={k}")
    return rows


def stride_render(rows: dict, opts) -> str:
    cells = setting_rows(rows, lambda k: k + (" (default)" if int(k) == STRIDES[0] else ""), after=lambda r: [
        f"{r['timings']['stages_s']['optimize'] / max(r['timings']['keyframes'], 1):.2f}"])
    return prose("stride", default=STRIDES[0], table=table(
        ["scene", "insert.stride", "Gaussians"] + QUALITY_HEADER + ["optimise s per keyframe"], cells))


ARCH_SCENES = tuple(SCENE_NAMES.items())


CLEARANCES = (2.0, 0.0, 1.0, 3.0)  # mapping.insert.stretch_clearance: the default first, 0 = unbounded stretch


def stretch_run(opts) -> dict:
    """Issue 4's open choices in one run: the stretch bound's clearance (``CLEARANCES``) on the room, Redwood
    and the apartment (where the bound was found), and the loss's depth reading ``expected`` on Redwood."""
    work = Path(opts.work)
    room, _ = ensure_scene(work, "room", "realistic", 0, opts.dim, opts.fresh)
    red = REDWOOD
    apt = ensure_apartment(work, opts.dim, opts.fresh)
    sources = [("room", room, CLEARANCES)] + ([("redwood", red, CLEARANCES)] if red.is_dir() else [])
    # the apartment's 1000 frames take ~10 min a run: the default and its two neighbours only (0 = the unbounded
    # stretch is in docs/mapping.md's history)
    sources.append(("apartment", apt, (2.0, 1.0, 3.0)))
    rows = {}
    for key, src, values in sources:
        for c in values:
            rows[f"{key}/{c:g}"] = _mapping_run(src, work / "runs" / f"stretch_{key}_{c:g}", "--set",
                                                f"mapping.insert.stretch_clearance={c:g}")
        if key == "redwood":  # the room's expected-depth run is in the mapping section
            rows["redwood/expected"] = _mapping_run(red, work / "runs" / "stretch_redwood_expected", "--set",
                                                    "mapping.depth.render=expected")
    return rows


def stretch_render(rows: dict, opts) -> str:
    def setting(value):
        if value == "expected":
            return "depth.render=expected"
        return f"clearance {value}" + (" (default)" if float(value) == CLEARANCES[0] else
                                       " (unbounded)" if float(value) == 0 else "")
    return prose("stretch", table=table(["scene", "setting", "Gaussians"] + QUALITY_HEADER,
                                        setting_rows(rows, setting)))


SPEED_ROUNDS = 3  # rounds per side; one slow stretch of this VM then cannot decide the speed figure alone
FPS_TARGET = 4.0  # issue 31: the default run of the 300-frame room at >= 4 FPS on 2 CPU cores
PREVIOUS_DEFAULT = ["mapping.render_scale=1.0"]  # the default before render_scale auto (the same code otherwise)
MEMORY_TARGETS_MB = {"room": 2048, "apartment": 3072}  # issue 31: peak RSS on the room / the 1000-frame apartment
CLUSTER_FUSE_SHARE_BAR = 15.0  # issue 29: clustering + fusion under this % of a default run's wall time


def speed_run(opts) -> dict:
    """Issue 31: the default run of the room against the previous default (`bench run`, sides in turn), and the
    default run of the 1000-frame apartment once, for its memory; issue 29's bar on the share of clustering +
    fusion, on the room and on the hard preset's scene."""
    from onlinepg_ti.bench.run import bench_run

    work = Path(opts.work)
    room, _ = ensure_scene(work, "room", "realistic", 0, opts.dim, opts.fresh)
    apt = ensure_apartment(work, opts.dim, opts.fresh)
    hard = ensure_camera_scene(work, *PANOPTIC_PRESETS["hard"][:2], PANOPTIC_HELD_OUT[0], opts.dim,
                               PANOPTIC_PRESETS["hard"][2], opts.fresh)
    return {"room": bench_run(str(room), str(work / "runs" / "speed_room"), against=[PREVIOUS_DEFAULT],
                              rounds=SPEED_ROUNDS),
            "apartment": bench_run(str(apt), str(work / "runs" / "speed_apartment"), rounds=1,
                                   evaluate=False)["defaults"],
            "hard": bench_run(str(hard), str(work / "runs" / "speed_hard"), rounds=SPEED_ROUNDS)["defaults"]}


def speed_render(rows: dict, opts) -> str:
    from onlinepg_ti.bench.run import format_bench_run

    sides = rows["room"]
    against = next(k for k in sides if k != "defaults")
    d, prev, apt, hard = sides["defaults"], sides[against], rows["apartment"], rows["hard"]
    reach = sum(f >= FPS_TARGET for f in d["fps"])

    def mem_row(name, s, target):
        m = s["memory_mb"]
        return [name, s["frames"], s["keyframes"], f"{s['fps_median']:.2f}", f"{s['peak_rss_mb_max']:.0f}", target] + [
            f"{m.get(k, 0):.0f}" for k in ("global_map", "gaussians", "keyframe_views", "window_observations",
                                            "window_local_grid")]

    def stage_row(name, s):
        st, w = s["stages_s_median"], s.get("per_window_s_median", {})
        share = 100 * (st["cluster"] + st["fuse"]) / s["wall_s_median"]
        return ([name, s["rounds"], f"{s['wall_s_median']:.1f}"] + [f"{st[k]:.1f}" for k in
                                                                   ("preprocess", "optimize", "cluster", "fuse")]
                + [f"{share:.1f} %"] + [f"{w[k]:.2f}" if k in w else "-" for k in
                                        ("cluster_s_per_window", "local_grid_s_per_window", "fuse_s_per_window")])

    return prose(
        "speed", against=against, d=d, prev=prev, bench=format_bench_run(sides), speedup=d["fps_median"] / prev["fps_median"],
        target=FPS_TARGET, reach=reach, short=prose("speed_short", d=d) if reach < d["rounds"] else "",
        dpsnr_kf=prev["quality"]["keyframes"]["psnr"] - d["quality"]["keyframes"]["psnr"],
        dpsnr_nk=prev["quality"]["non_keyframes"]["psnr"] - d["quality"]["non_keyframes"]["psnr"],
        metrics=prose("speed_same" if d["metrics"] == prev["metrics"] else "speed_differ"),
        memory=table(["scene", "frames", "keyframes", "FPS", "peak RSS (MB)", "target (MB)", "global map", "Gaussians",
                      "keyframe views", "window observations", "window local grids"],
                     [mem_row("room (max over the rounds)", d, MEMORY_TARGETS_MB["room"]),
                      mem_row("apartment (one run)", apt, MEMORY_TARGETS_MB["apartment"])]),
        bar=CLUSTER_FUSE_SHARE_BAR, hard_seed=PANOPTIC_HELD_OUT[0],
        stages=table(["scene", "rounds", "wall (s)", "preprocess (s)", "optimise (s)", "cluster (s)", "fuse (s)",
                      "cluster + fuse share", "clustering per window (s)", "local grids per window (s)",
                      "fuse per window (s)"], [stage_row("room (realistic)", d), stage_row("cluttered (hard)", hard)]))


ARCHS = ("cpu", "vulkan", "cuda")


def archs_run(opts) -> dict:
    """Issue 4's first criterion: the same ``onlinepg-ti run`` on every Taichi arch this machine has, room and
    Redwood, each arch's map measured as the mapping section measures it."""
    from onlinepg_ti import backend

    work = Path(opts.work)
    room, _ = ensure_scene(work, "room", "realistic", 0, opts.dim, opts.fresh)
    sources = {"room": room, "redwood": REDWOOD}
    rows = {}
    for arch in [a for a in ARCHS if a in backend.available()]:  # the cpu runs first: their times are not
        for key, _ in ARCH_SCENES:  # shared with a slow software-Vulkan run
            if sources[key].is_dir():
                rows[f"{key}/{arch}"] = _mapping_run(sources[key], work / "runs" / f"archs_{key}_{arch}", "--arch",
                                                     arch)
    return rows


def archs_render(rows: dict, opts) -> str:
    archs = [a for a in ARCHS if any(name.endswith("/" + a) for name in rows)]
    cells = []
    for key, label in ARCH_SCENES:
        for arch in archs:
            r = rows.get(f"{key}/{arch}")
            if r is None:
                continue
            t, q = r["timings"], r["quality"]
            k, n = q["keyframes"], q["non_keyframes"]
            cells.append([label, arch, t["keyframes"], t["gaussians"], f"{k['psnr']:.2f}", f"{k[SETTINGS_DEPTH]:.2f}",
                          f"{n['psnr']:.2f}", f"{n[SETTINGS_DEPTH]:.2f}", f"{t['wall_s']:.1f}", f"{t['fps']:.2f}",
                          f"{t['stages_s']['optimize']:.1f}"])
    gaps = "; ".join(f"{ARCH_LABELS.get(key, key)} on {arch}: {g['psnr_db']:.3f} dB, {g['depth_cm']:.3f} cm, "
                     f"{g['gaussians']} Gaussians" for (key, arch), g in arch_gaps(rows).items())
    return prose("archs", archs=", ".join(archs), table=table(
        ["scene", "arch", "keyframes", "Gaussians", "keyframe PSNR (dB)", "keyframe depth L1 (cm)",
         "non-keyframe PSNR (dB)", "non-keyframe depth L1 (cm)", "wall (s)", "FPS", "#2 optimise (s)"], cells),
        gaps=prose("archs_gaps", gaps=gaps) if gaps else "",
        no_cuda=prose("archs_no_cuda") if "cuda" not in archs else "")


ARCH_LABELS = {"room": "room", "redwood": "Redwood"}


def arch_gaps(rows: dict) -> dict:
    """Per (scene, arch other than cpu) with a cpu run of the same scene: the largest |arch - cpu| PSNR (dB) and
    depth L1 (cm) over keyframes and non-keyframes, and the difference in map size (Gaussians)."""
    gaps = {}
    for name, r in rows.items():
        key, arch = name.split("/")
        ref = rows.get(f"{key}/cpu")
        if arch == "cpu" or ref is None:
            continue
        d = lambda view, m: abs(r["quality"][view][m] - ref["quality"][view][m])
        views = ("keyframes", "non_keyframes")
        gaps[(key, arch)] = {"psnr_db": max(d(v, "psnr") for v in views),
                             "depth_cm": max(d(v, SETTINGS_DEPTH) for v in views),
                             "gaussians": r["timings"]["gaussians"] - ref["timings"]["gaussians"]}
    return gaps


def _window_means(run: Path) -> dict:
    w = json.loads((run / "windows.json").read_text())
    mean = lambda key, f: sum(r[key][f] for r in w) / len(w)
    return {"windows": len(w), "segments": sum(r["segments"] for r in w) / len(w),
            "instances": sum(r["instances"] for r in w) / len(w), "dropped": sum(r["dropped"] for r in w) / len(w),
            "raw_purity": mean("raw_segments", "purity"), "raw_coverage": mean("raw_segments", "coverage"),
            "purity": mean("instances_score", "purity"), "coverage": mean("instances_score", "coverage"),
            "cluster_ms": 1000 * sum(r["cluster_s"] for r in w[1:]) / max(len(w) - 1, 1)}


def clustering_run(opts) -> dict:
    """Issue 5: local instances against the GT per window (raw segments vs clustered), cue ablations, timing."""
    from onlinepg_ti.bench.panoptic import bench_cluster

    work, seeds = Path(opts.work), opts.seeds
    rows = []
    fast = ["--set", "mapping.enabled=false"]  # the windows do not use the Gaussians
    for noise, seed in [("realistic", s) for s in seeds] + [("clean", seeds[0]), ("harsh", seeds[0])]:
        scene, _ = ensure_scene(work, "room", noise, seed, opts.dim, opts.fresh)
        run = work / "runs" / f"cluster_{scene.name}"
        cli("run", scene, "--out", run, *fast, "--gt", scene)
        rows.append(dict(kind="noise", noise=noise, seed=seed, cues="O X V", **_window_means(run)))
    scene, _ = ensure_scene(work, "room", "realistic", seeds[0], opts.dim, opts.fresh)
    for cues in (["O"], ["X"], ["V"], ["O", "X"], ["O", "X", "V"]):
        run = work / "runs" / f"cluster_cues_{''.join(cues)}"
        cli("run", scene, "--out", run, *fast, "--gt", scene, "--set",
            f"clustering.cues=[{', '.join(cues)}]")
        rows.append(dict(kind="cues", noise="realistic", seed=seeds[0], cues=" ".join(cues), **_window_means(run)))
    bench = bench_cluster(str(scene), ["cpu"], repeat=5, log=lambda s: None)[0]
    return {"runs": rows, "bench": bench}


def clustering_render(record: dict, opts) -> str:
    b = record["bench"]
    cells = [[r["noise"], r["seed"], r["cues"], f"{r['segments']:.0f}", f"{r['instances']:.0f}", f"{r['dropped']:.1f}",
              f"{r['raw_purity']:.3f}", f"{r['raw_coverage']:.3f}", f"{r['purity']:.3f}", f"{r['coverage']:.3f}"]
             for r in record["runs"]]
    return prose("clustering", seed=opts.seeds[0], dim=opts.dim, b=b,
                 pairwise_x=b["overlap_numpy_pairwise_ms"] / b["overlap_kernel_ms"],
                 sparse_x=b["overlap_numpy_sparse_ms"] / b["overlap_kernel_ms"],
                 table=table(["priors", "seed", "cues", "segments / window", "instances / window",
                              "dropped (under-segmented)", "raw purity", "raw coverage", "clustered purity",
                              "clustered coverage"], cells))


PANOPTIC_PRESETS = {  # preset -> (scene, noise, camera): docs/benchmark.md
    "realistic": ("room", "realistic", "scannet"),
    "hard": ("cluttered", "hard", "replica"),
}
PANOPTIC_DEV_SEEDS = (0, 1, 2, 3, 4)  # the instance layer was developed on these ...
PANOPTIC_HELD_OUT = (5, 6, 7, 8, 9)  # ... and is reported on these too
PANOPTIC_VARIANTS = [  # (name, what it is, run options, on the dev seeds too)
    ("default", "**onlinepg-ti defaults** (completed instances, `panoptic/output.py`)", [], True),
    ("paper", "paper-exact (`--config paper.yaml`: the fused instances, one class each)", ["--config", "paper.yaml"], True),
    ("reference", "reference fusion (no masks: same-class components)", ["--set", "fusion.method=reference"], True),
    ("nn", "Table 2 #1: NN matching on M_l->g", ["--set", "matching.mode=nn"], False),
    ("forward", "Table 2 #2: forward matching only", ["--set", "matching.mode=forward"], False),
    ("backward", "Table 2 #3: backward matching only", ["--set", "matching.mode=backward"], False),
    ("no_clustering", "Table 3 #1: w/o segment clustering", ["--set", "clustering.enabled=false"], False),
    ("no_feature_grid", "Table 3 #2: w/o feature grid (one feature per instance)", ["--set", "fusion.feature_grid=false"], False),
    ("no_consensus", "defaults w/o the view-consensus merge (`fusion.consensus=0`)", ["--set", "fusion.consensus=0"], False),
    ("no_split", "defaults w/o the view-consensus split (`fusion.split_consensus=0`)", ["--set", "fusion.split_consensus=0"],
     False),
    ("no_new_floor", "defaults w/o step 4's floor (`fusion.min_new_instance_voxels=0`)",
     ["--set", "fusion.min_new_instance_voxels=0"], False),
    ("no_cross", "defaults w/o the cross-class merge (`fusion.cross_consensus=0`)",
     ["--set", "fusion.cross_consensus=0"], False),
    ("no_single_class", "defaults w/o one class per instance (`fusion.single_class=false`)",
     ["--set", "fusion.single_class=false"], False),
    ("window_features", "defaults with eq. 12's per-window features (`fusion.feature_keyframes=window`)",
     ["--set", "fusion.feature_keyframes=window"], False),
]
DIAG_KEYS = ("labelled_share", "split", "merged", "merges", "unlabelled", "matched", "gt_instances")


def scene_path(work: Path, scene: str, noise: str, seed: int, dim: int, camera: str = "scannet") -> Path:
    cam = "" if camera == "scannet" else f"_{camera}"
    return work / "scenes" / f"{scene}_{noise}{cam}_s{seed}_d{dim}"


def ensure_camera_scene(work: Path, scene: str, noise: str, seed: int, dim: int, camera: str, fresh: bool) -> Path:
    out = scene_path(work, scene, noise, seed, dim, camera)
    meta = out / "scene.json"
    if not fresh and meta.exists():
        o = json.loads(meta.read_text())["summary"]["options"]
        if (o["dim"], o["noise"], o["scene"], o.get("camera", "scannet")) == (dim, noise, scene, camera):
            return out
    cli("synth", out, "--scene", scene, "--noise", noise, "--seed", seed, "--dim", dim, "--camera", camera)
    return out


def _panoptic_run(scene: Path, run: Path, opts, mapping: bool = False) -> dict:
    args = ["run", scene, "--out", run, *([] if mapping else ["--set", "mapping.enabled=false"]), *opts]
    cli(*args)
    m = next(iter(json.loads((run / "metrics.json").read_text())["scenes"].values()))
    t = json.loads((run / "timings.json").read_text())
    row = {k: m[k] for k in ("mIoU", "mAcc", "PRQ_T", "PRQ_S")}
    row["instances"] = {k: m["instances"]["totals"].get(k) for k in DIAG_KEYS}
    q = m.get("queries") or {}
    row["queries"] = {**{k: q.get(k) for k in ("precision", "recall")}, "ceiling": q.get("ceiling")}
    row.update(wall_s=t["wall_s"], stages=t["stages_s"], windows=t.get("windows"),
               cluster_s_per_window=t.get("cluster_s_per_window"), fuse_s_per_window=t.get("fuse_s_per_window"))
    (run / "grid.npz").unlink(missing_ok=True)  # hundreds of MB per run; the metrics are kept
    return row


def _parallel(jobs, fn):
    """Run ``fn(*job)`` over ``jobs`` on as many workers as cores (each is a CLI subprocess)."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1))) as pool:
        return list(pool.map(lambda j: fn(*j), jobs))


def panoptic_run(opts) -> list:
    """Issue 29: the default instance layer against the paper-exact mode, the reference fusion and the paper's
    ablations, on the realistic and hard presets, dev and held-out seeds; per-instance diagnostics; clean
    priors (the stage shares of a default run with mapping are the speed section's)."""
    work, dim, fresh = Path(opts.work), opts.dim, opts.fresh
    seeds = PANOPTIC_DEV_SEEDS + PANOPTIC_HELD_OUT
    scenes = {(p, sd): (p, *PANOPTIC_PRESETS[p], sd) for p in PANOPTIC_PRESETS for sd in seeds}
    clean = [("clean", "room", "clean", "scannet", sd) for sd in PANOPTIC_HELD_OUT[:2]]
    paths = dict(zip(list(scenes) + [("clean", c[4]) for c in clean],
                     _parallel([(work, sc, nz, sd, dim, cam, fresh) for _, sc, nz, cam, sd in list(scenes.values()) + clean],
                               ensure_camera_scene)))
    jobs = []
    for (preset, sd), scene in paths.items():
        for name, _, opts, dev in PANOPTIC_VARIANTS:
            if preset == "clean" and name not in ("default", "paper", "reference"):
                continue
            if preset != "clean" and sd in PANOPTIC_DEV_SEEDS and not dev:
                continue
            jobs.append((name, preset, sd, scene, opts, False))

    def one(name, preset, sd, scene, opts, mapping):
        run = work / "runs" / f"panoptic_{name}_{scene.name}"
        return dict(variant=name, preset=preset, seed=sd, **_panoptic_run(scene, run, opts, mapping))

    return _parallel(jobs, one)


def panoptic_render(rows: list, opts) -> str:
    import statistics

    def pick(variant, preset, seed_set):
        return [r for r in rows if r["variant"] == variant and r["preset"] == preset and r["seed"] in seed_set]

    def ms(variant, preset, key, seed_set=PANOPTIC_HELD_OUT):
        v = [r[key] for r in pick(variant, preset, seed_set)]
        if not v:
            return "-"
        return f"{statistics.mean(v):.1f} ± {statistics.pstdev(v):.1f}" if len(v) > 1 else f"{v[0]:.1f}"

    def diag(variant, preset):
        rs = pick(variant, preset, PANOPTIC_HELD_OUT)
        tot = {k: sum(r["instances"][k] for r in rs) for k in DIAG_KEYS if k != "labelled_share"}
        lab = statistics.mean(r["instances"]["labelled_share"] for r in rs)
        return [f"{100 * lab:.0f} %", tot["split"], f"{tot['merged']} ({tot['merges']})", tot["unlabelled"],
                f"{tot['matched']} / {tot['gt_instances']}"]

    def qpr(variant, preset, ceiling=False):
        rs = [r["queries"] for r in pick(variant, preset, PANOPTIC_HELD_OUT) if (r.get("queries") or {}).get("recall")
              is not None]
        if ceiling:
            rs = [q["ceiling"] for q in rs if q.get("ceiling")]
        return [f"{statistics.mean(q[k] for q in rs):.0f}" if rs else "-" for k in ("precision", "recall")]

    presets = list(PANOPTIC_PRESETS)
    metrics = table(["variant"] + [f"{p} {m}" for p in presets for m in ("mIoU", "PRQ(T)", "PRQ(S)", "dev PRQ(T)")],
                    [[desc] + [c for p in presets for c in (ms(name, p, "mIoU"), ms(name, p, "PRQ_T"),
                                                             ms(name, p, "PRQ_S"), ms(name, p, "PRQ_T", PANOPTIC_DEV_SEEDS))]
                     for name, desc, _, _ in PANOPTIC_VARIANTS])
    diags = table(["variant", "preset", "labelled", "split", "merged (merging instances)", "unlabelled", "matched"],
                  [[name, p] + diag(name, p) for name in ("default", "paper", "reference", "no_consensus", "no_split",
                                                          "no_new_floor", "no_cross", "no_single_class")
                   for p in presets if pick(name, p, PANOPTIC_HELD_OUT)])
    queries = table(["variant"] + [f"{p} {m}" for p in presets for m in ("precision", "recall")],
                    [[name] + [c for p in presets for c in qpr(name, p)] for name in ("default", "paper", "reference")]
                    + [["GT instances (ceiling), the default's features"]
                       + [c for p in presets for c in qpr("default", p, ceiling=True)]])
    cl = lambda v, k: ms(v, "clean", k, PANOPTIC_HELD_OUT)
    return prose("panoptic", dim=opts.dim, held_out=", ".join(map(str, PANOPTIC_HELD_OUT)),
                 dev=", ".join(map(str, PANOPTIC_DEV_SEEDS)), metrics=metrics, diags=diags, queries=queries,
                 clean_seeds=", ".join(map(str, PANOPTIC_HELD_OUT[:2])),
                 clean="; ".join(f"{v} {cl(v, 'mIoU')} / {cl(v, 'PRQ_T')} / {cl(v, 'PRQ_S')}"
                                 for v in ("default", "paper", "reference")))


ECOSYSTEM_FRAME = 150  # the frame of the README's panoptic render


def ecosystem_run(opts) -> list:
    """Issue 30: `onlinepg-ti export --mesh --boxes` on the mapping section's saved room run, timed, and the
    mesh against the scene's GT points (accuracy: vertex -> nearest GT point; completeness: share of the GT
    points with a vertex within 3 cm); a panoptic render for the README; the cost of `--viewer` (runs with
    and without it in turn); `batch` against the same scenes run one after another."""
    import numpy as np
    import open3d as o3d
    from scipy.spatial import cKDTree

    from onlinepg_ti.io.groundtruth import read_ground_truth

    work, dim, fresh = Path(opts.work), opts.dim, opts.fresh
    run = work / "runs" / "mapping_room"
    if not (run / "map.ply").exists():
        raise SystemExit(f"{run} has no map.ply: run `--sections mapping` first")
    from onlinepg_ti.config import load_run_config

    scene = Path(load_run_config(run / "config.yaml")[1]["dataset"])
    gt = read_ground_truth(scene / "gt")
    rows = []
    for color, suffix in (("rgb", ".ply"), ("instance", ".glb")):
        out = work / "export" / f"mesh_{color}{suffix}"
        t0 = time.time()
        cli("export", run, "--mesh", "--boxes", "--color", color, "--out", out)
        dt_s = time.time() - t0
        row = {"color": color, "file": out.name, "seconds": round(dt_s, 1), "bytes": out.stat().st_size}
        if suffix == ".ply":
            V = np.asarray(o3d.io.read_triangle_mesh(str(out)).vertices)
            d_acc = cKDTree(gt.points).query(V)[0]
            d_comp = cKDTree(V).query(gt.points)[0]
            row.update(vertices=len(V), accuracy_median_cm=round(100 * float(np.median(d_acc)), 2),
                       accuracy_p90_cm=round(100 * float(np.percentile(d_acc, 90)), 2),
                       completeness_3cm=round(float((d_comp < 0.03).mean()), 4))
        rows.append(row)
    # the panoptic render of one frame, for the README: RGB | semantic (with its legend) | instance
    import shutil

    import cv2

    frame, rdir = ECOSYSTEM_FRAME, work / "export" / "renders"
    shutil.rmtree(rdir, ignore_errors=True)
    cli("render", run, "--frame", frame, "--panoptic", "--out", rdir)
    stem = next(rdir.glob("*_semantic.png")).name[:-len("_semantic.png")]
    imgs = [cv2.imread(str(rdir / f"{stem}_{k}.png")) for k in ("rgb", "semantic", "instance")]
    img = ROOT / "docs" / "images" / "panoptic_render.png"
    img.parent.mkdir(parents=True, exist_ok=True)
    small = [cv2.resize(m, (m.shape[1] // 2, m.shape[0] // 2), interpolation=cv2.INTER_AREA) for m in imgs]
    cv2.imwrite(str(img), cv2.hconcat(small))
    boxes = json.loads((work / "export" / "boxes.json").read_text())["instances"]
    view = _viewer_cost(work, dim, fresh)
    shot = _viewer_screenshot(work / "runs" / "viewer_cost.rrd", ROOT / "docs" / "images" / "rerun_view.png")
    rows.append({"viewer": view, "batch": _batch_throughput(work, dim, fresh), "gt_points": len(gt.points),
                 "boxes": len(boxes), "frame": frame, "screenshot": bool(shot)})
    return rows


def ecosystem_render(rows: list, opts) -> str:
    import statistics

    extra = rows[-1]
    view, b = extra["viewer"], extra["batch"]
    exports = table(["colour", "file", "seconds (with --boxes)", "size (MB)"],
                    [[r["color"], r["file"], f"{r['seconds']:.1f}", f"{r['bytes'] / 1e6:.1f}"] for r in rows[:-1]])
    return prose("ecosystem", exports=exports, a=rows[0], extra=extra, completeness=100 * rows[0]["completeness_3cm"],
                 view=view, view_n=len(view["with"]), without=statistics.median(view["without"]),
                 with_=statistics.median(view["with"]), shot=prose("ecosystem_shot") if extra["screenshot"] else "",
                 b=b, seeds=", ".join(map(str, b["seeds"])), batch_rate=60 * b["scenes"] / b["batch_s"],
                 sequential_rate=60 * b["scenes"] / b["sequential_s"])


def _viewer_cost(work: Path, dim: int, fresh: bool, pairs: int = 2) -> dict:
    import statistics

    scene = ensure_scene(work, "room", "realistic", 0, dim, fresh)[0]
    out, rrd = work / "runs" / "viewer_cost", work / "runs" / "viewer_cost.rrd"
    opts = ["--set", "mapping.render_scale=0.5", "--no-eval"]
    walls = {"with": [], "without": []}
    viewer_s = 0.0
    for _ in range(pairs):
        for side in ("without", "with"):
            cli("run", scene, "--out", out, *opts, *(["--viewer", f"rerun:{rrd}"] if side == "with" else []))
            t = json.loads((out / "timings.json").read_text())
            walls[side].append(t["wall_s"])
            viewer_s = t.get("viewer_s", viewer_s)
    ratio = statistics.median(w / o for w, o in zip(walls["with"], walls["without"]))
    return {**walls, "ratio": ratio, "viewer_s": viewer_s, "rrd_mb": rrd.stat().st_size / 1e6}


def _viewer_screenshot(rrd: Path, png: Path) -> bool:
    """The Rerun viewer's own screenshot of a recording, on a virtual X display (False without Xvfb)."""
    import shutil

    here = Path(sys.executable).parent / "rerun"  # the viewer the [viewer] extra installs beside python
    rerun = str(here) if here.exists() else shutil.which("rerun")
    if not (shutil.which("Xvfb") and rerun):
        print("no Xvfb or rerun: no screenshot of the viewer", flush=True)
        return False
    disp = ":97"
    xvfb = subprocess.Popen(["Xvfb", disp, "-screen", "0", "1600x1000x24"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        time.sleep(2)
        runtime = Path(os.environ.get("TMPDIR", "/tmp")) / "onlinepg_xdg"
        runtime.mkdir(mode=0o700, exist_ok=True)
        env = {**os.environ, "DISPLAY": disp, "XDG_RUNTIME_DIR": str(runtime)}
        png.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run([rerun, str(rrd), "--window-size", "1400x800", "--screenshot-to", str(png)], env=env,
                       check=True, timeout=300, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return png.exists()
    finally:
        xvfb.terminate()
        xvfb.wait()


def _batch_throughput(work: Path, dim: int, fresh: bool) -> dict:
    import shutil

    seeds, frames = (0, 1, 2, 3), 60
    scenes = []
    for sd in seeds:
        p = work / "scenes" / f"small_realistic_s{sd}_f{frames}_d{dim}"
        if fresh or not (p / "scene.json").exists():
            cli("synth", p, "--scene", "small", "--noise", "realistic", "--seed", sd, "--frames", frames, "--dim", dim,
                "--prior-every", 5)
        scenes.append(p)
    opts = ["--set", "mapping.keyframe_every=5", "--set", "mapping.render_scale=0.5"]
    seq = work / "runs" / "batch_sequential"
    shutil.rmtree(seq, ignore_errors=True)
    t0 = time.time()
    for p in scenes:
        cli("run", p, "--out", seq / p.name, *opts)
    t_seq = time.time() - t0
    bat = work / "runs" / "batch_ray"
    shutil.rmtree(bat, ignore_errors=True)
    t0 = time.time()
    subprocess.run([sys.executable, "-m", "onlinepg_ti.cli", "batch", *map(str, scenes), "--out", str(bat), *opts],
                   check=True, stdout=subprocess.DEVNULL)
    t_bat = time.time() - t0
    return {"scenes": len(scenes), "frames": frames, "seeds": list(seeds), "sequential_s": t_seq, "batch_s": t_bat,
            "cores": os.cpu_count()}


QUERY_TEXTS = ("chair", "bookshelf")


def query_run(opts) -> list:
    """Issue 6: `onlinepg-ti query` on the mapping section's saved room run (it has map.ply), as a user runs
    it; the picture goes to docs/images/ for the README. A row per text: query.json, and what the CLI printed."""
    import shutil

    run = Path(opts.work) / "runs" / MAPPING_EXPERIMENTS[0][2]
    if not (run / "map.ply").exists():  # the mapping section's first run, made as that section makes it
        room, _ = ensure_scene(Path(opts.work), "room", "realistic", 0, opts.dim, opts.fresh)
        _mapping_run(room, run)
    rows = []
    for text in QUERY_TEXTS:
        cmd = [sys.executable, "-m", "onlinepg_ti.cli", "query", str(run), text, "--top", "3"]
        print("$", "onlinepg-ti query", run, text, "--top 3", flush=True)
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        res = json.loads((run / "query" / f"{text}.json").read_text())
        res["printed"] = "\n".join(l for l in out.splitlines() if not l.startswith(("wrote", "[Taichi]")))
        rows.append(res)
        if res.get("render"):
            img = ROOT / "docs" / "images" / f"query_{text}.png"
            img.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(res["render"]["file"], img)
    return rows


def query_render(rows: list, opts) -> str:
    parts = []
    for res in rows:
        text = res["query"]
        picture = prose("query_picture", text=text, frame=res["render"]["frame"]) if res.get("render") else ""
        parts.append(prose("query_text", text=text, printed=res["printed"], picture=picture))
    return prose("query", texts="".join(parts)[:-1])  # one newline after the last


def fusion_run(opts) -> list:
    """Issue 6: ``onlinepg-ti bench fuse`` on the realistic room: stage #4 per window, warm, vs numpy."""
    from onlinepg_ti.bench.panoptic import bench_fuse

    scene, _ = ensure_scene(Path(opts.work), "room", "realistic", opts.seeds[0], opts.dim, opts.fresh)
    return bench_fuse(str(scene), ["cpu"], repeat=3, log=lambda s: None)


def fusion_render(rows: list, opts) -> str:
    cells = []
    for r in rows:
        npy = f"{r['numpy_update_ms']:.0f} (x{r['numpy_update_ms'] / r['update_ms']:.1f})" if "numpy_update_ms" in r else "-"
        cells.append([r["window"], r["local_voxels"], r["global_voxels"], r["matched"], r["new"], f"{r['match_ms']:.0f}",
                      f"{r['update_ms']:.0f}", f"{r['fuse_ms']:.0f}", npy, f"{r['first_pass_ms']:.0f}"])
    return prose("fusion", seed=opts.seeds[0], dim=opts.dim, table=table(
        ["window", "local voxels", "global voxels after", "matched", "new", "match (ms)", "update (ms)", "fuse (ms)",
         "numpy update (ms)", "first pass (ms)"], cells))


FREE_SPACE_MODES = ("own", "none", "batch")  # mapping.prune.free_space: the default first
SPLAT_DEPTHS = ("centre", "affine")  # raster.splat_depth: the default first


def splatdepth_run(opts) -> dict:
    """The per-pixel depth of a splat (``raster.splat_depth``, docs/rasterizer.md) on the room and Redwood, both
    settings of each scene in this one run, and on the room where the depth error sits against the noise-free
    depth, for each map and for the centre-trained map read with the affine depth."""
    work = Path(opts.work)
    sources = room_and_redwood(work, opts.dim, opts.fresh)
    room = sources[0][1]
    rows = {}
    for key, src in sources:
        for mode in SPLAT_DEPTHS:
            run = work / "runs" / f"splatdepth_{key}_{mode}"
            rows[f"{key}/{mode}"] = _mapping_run(src, run, "--set", f"raster.splat_depth={mode}")
            if key == "room":
                rows[f"{key}/{mode}"]["clean"] = clean_depth_check(room, run, rows[f"{key}/{mode}"]["quality"],
                                                                   ("median",))
    rows["room/centre"]["clean_read_affine"] = clean_depth_check(
        room, work / "runs" / "splatdepth_room_centre", rows["room/centre"]["quality"], ("median",), "affine")
    return rows


def splatdepth_render(rows: dict, opts) -> str:
    runs = setting_rows(rows, lambda mode: mode + (" (default)" if mode == SPLAT_DEPTHS[0] else ""))
    clean = []
    for label, read, c in (("centre-trained", "centre", rows["room/centre"]["clean"]),
                           ("affine-trained", "affine", rows["room/affine"]["clean"]),
                           ("centre-trained", "affine", rows["room/centre"]["clean_read_affine"])):
        m = c["keyframes"]["readings"]["median"]
        clean.append([label, read, f"{m['depth_l1_cm']:.2f}", f"{m['depth_l1_clean_cm']:.2f}",
                      f"{m['depth_l1_clean_edge_cm']:.2f}", f"{m['depth_l1_clean_off_edge_cm']:.2f}",
                      f"{m['signed_clean_off_edge_cm']:+.2f}"])
    return prose("splatdepth", noise_floor=rows["room/centre"]["clean"]["keyframes"]["noise_floor_cm"],
                 runs=table(["scene", "splat depth", "Gaussians"] + QUALITY_HEADER, runs),
                 clean=table(["map", "read as", "vs observed (cm)", "vs noise-free (cm)", "near edges (cm)",
                              "off edges (cm)", "signed off edges (cm)"], clean))


def freespace_run(opts) -> dict:
    """Free-space pruning (``mapping.prune.free_space``, mapping/free_space.py) on the room, Redwood and the
    apartment, whose depth ghosts it is for: every mode of each scene in this one run."""
    work = Path(opts.work)
    sources = room_and_redwood(work, opts.dim, opts.fresh) + [("apartment", ensure_apartment(work, opts.dim,
                                                                                             opts.fresh))]
    rows = {}
    for key, src in sources:
        for mode in FREE_SPACE_MODES:
            rows[f"{key}/{mode}"] = _mapping_run(src, work / "runs" / f"freespace_{key}_{mode}", "--set",
                                                 f"mapping.prune.free_space={mode}")
    return rows


def freespace_render(rows: dict, opts) -> str:
    cells = setting_rows(rows, lambda mode: mode + (" (default)" if mode == FREE_SPACE_MODES[0] else ""),
                         before=lambda r: [r["timings"].get("free_space_pruned", 0)])
    return prose("freespace", table=table(["scene", "mode", "pruned", "Gaussians"] + QUALITY_HEADER, cells))


# (key, mapping.insert.every, mapping.gap_history): the paper's keyframes-only first; 4 keeps the half-way
# views unread; then the same frames drawn as history views too
GAP_SETTINGS = (("0", 0, False), ("4", 4, False), ("4h", 4, True))


def gap_setting(every: int, history: bool, mark_default: bool = False) -> str:
    """A ``GAP_SETTINGS`` entry as the tables name it: "0 (default)", "4", "4 + history"."""
    return f"{every}{' (default)' if mark_default and every == 0 else ''}{' + history' if history else ''}"


def camera_motion(src: Path, keyframe_every: int = 20) -> dict:
    """``pose_motion`` of the stream at ``src``'s valid poses (read from its index, no image decoded)."""
    from onlinepg_ti.io.detect import open_sequence
    from onlinepg_ti.io.frame import valid_pose

    seq = open_sequence(src)
    return pose_motion([r.pose for r in seq.refs if valid_pose(r.pose)], keyframe_every)


def pose_motion(poses: list, keyframe_every: int = 20) -> dict:
    """Mean rotation (degrees) and camera-centre travel (cm) from frame to frame of camera-to-world ``poses``,
    and the rotation summed over each whole keyframe interval (mean): how far apart the paper's keyframes look."""
    import numpy as np

    deg, cm = [], []
    for a, b in zip(poses[:-1], poses[1:]):
        r = a[:3, :3].T @ b[:3, :3]
        deg.append(float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))))
        cm.append(float(np.linalg.norm(b[:3, 3] - a[:3, 3]) * 100))
    per_kf = [sum(deg[i:i + keyframe_every]) for i in range(0, len(deg) - keyframe_every + 1, keyframe_every)]
    return {"deg_per_frame": float(np.mean(deg)), "cm_per_frame": float(np.mean(cm)),
            "deg_per_keyframe_interval": float(np.mean(per_kf))}


def gap_run(opts) -> dict:
    """Issue 4's frames between keyframes: the paper's keyframes-only insertion against ``mapping.insert.every``
    and ``mapping.gap_history`` (``GAP_SETTINGS``) on the room, Redwood and the 1000-frame apartment, in one run,
    with each stream's camera motion."""
    work, dim, fresh = Path(opts.work), opts.dim, opts.fresh
    sources = room_and_redwood(work, dim, fresh) + [("apartment", ensure_apartment(work, dim, fresh)),
                                                    ("room1500", ensure_slow_room(work, dim, fresh))]
    settings = {key: GAP_SETTINGS[:1] if key == "room1500" else GAP_SETTINGS for key, _ in sources}
    rows = {}
    for key, src in sources:
        rows[f"{key}/motion"] = camera_motion(src)
        for k, every, history in settings[key]:
            run = work / "runs" / f"gap_{key}_{k}"
            rows[f"{key}/{k}"] = r = _mapping_run(src, run, "--set", f"mapping.insert.every={every}", "--set",
                                                  f"mapping.gap_history={str(history).lower()}")
            if key.startswith("room"):
                r["clean"] = clean_depth_check(src, run, r["quality"], ("surface",))
    return rows


def gap_render(rows: dict, opts) -> str:
    names = dict(LONG_SCENE_NAMES, room1500="room, its path in 1500 frames (synthetic, realistic priors, seed 0)")
    keys = [name.split("/")[0] for name in rows if name.endswith("/motion")]
    settings = {key: [g for g in GAP_SETTINGS if f"{key}/{g[0]}" in rows] for key in keys}
    cells = []
    for key in keys:
        m = rows[f"{key}/motion"]
        motion = f"{m['deg_per_frame']:.2f}, {m['deg_per_keyframe_interval']:.1f}, {m['cm_per_frame']:.2f}"
        for k, every, history in settings[key]:
            r = rows[f"{key}/{k}"]
            t, q = r["timings"], r["quality"]
            kf, nk = q["keyframes"], q["non_keyframes"]
            renders = sum(p["renders"] for p in t["per_keyframe"])
            pairs = sum(p["renders"] * p["pairs_per_render"] for p in t["per_keyframe"])
            cells.append([names[key], motion, gap_setting(every, history, mark_default=True), t.get("gap_frames", 0),
                          t["gaussians"], f"{kf['psnr']:.2f}", f"{kf['depth_l1_cm']:.2f}", f"{nk['psnr']:.2f}",
                          f"{nk['depth_l1_cm']:.2f}", f"{100 * nk['coverage']:.1f}%", f"{100 * nk['kf_seen']:.1f}%",
                          f"{100 * nk.get('read_seen', nk['kf_seen']):.1f}%", f"{t['fps']:.2f}",
                          f"{t['stages_s']['preprocess']:.1f}", f"{t['stages_s']['optimize']:.1f}", renders,
                          f"{pairs / 1e6:.0f}", f"{1e9 * t['stages_s']['optimize'] / max(pairs, 1):.0f}",
                          f"{t['peak_rss_mb']:.0f}"])
    runs = table(["scene", "motion: deg / frame, deg / 20 frames, cm / frame", "insert.every",
                  "frames read between keyframes", "Gaussians", "keyframes PSNR (dB)", "keyframes depth L1 (cm)",
                  "non-keyframes PSNR (dB)", "non-keyframes depth L1 (cm)", "non-keyframes coverage",
                  "non-keyframes seen by a keyframe", "non-keyframes seen by a frame read", "FPS",
                  "#1 preprocess + insert (s)", "#2 optimise (s)", "renders", "M pairs", "ns per pair",
                  "peak RSS (MB)"], cells)
    clean = ""
    if "room/0" in rows:
        cells = []
        for view in ("keyframes", "non_keyframes"):
            for key, k, every, history in [(key, *g) for key in ("room", "room1500") for g in settings.get(key, ())]:
                c = rows[f"{key}/{k}"]["clean"][view]
                s_ = c["readings"]["surface"]
                cells.append(["room, 1500 frames" if key == "room1500" else "room", view.replace("_", "-"),
                              gap_setting(every, history), f"{c['noise_floor_cm']:.2f}", f"{s_['depth_l1_cm']:.2f}",
                              f"{s_['depth_l1_clean_cm']:.2f}", f"{s_['depth_l1_clean_edge_cm']:.2f}",
                              f"{s_['depth_l1_clean_off_edge_cm']:.2f}", f"{s_['signed_clean_off_edge_cm']:.2f}"])
        clean = prose("gap_clean", table=table(
            ["stream", "views", "insert.every", "sensor noise floor: mean abs(observed - noise-free) (cm)",
             "map depth L1 vs observed (cm)", "map depth L1 vs noise-free (cm)", "vs noise-free near edges (cm)",
             "vs noise-free elsewhere (cm)", "elsewhere, signed (cm)"], cells))
    return prose("gap", runs=runs, clean=clean)


FUZZ_FAULTS = ("truncation", "random bytes", "wrong dtype", "wrong shape", "NaN/Inf", "empty file",
               "a directory in place of the file")


FUZZ_OUTCOMES = ("stopped", "warned", "harmless", "valid file")


def fuzz_run(opts) -> dict:
    """The fuzzed reader suite's long run (tests/test_fuzz_readers.py, ONLINEPG_FUZZ=long): cases and outcomes
    per file type."""
    work = Path(opts.work)
    work.mkdir(parents=True, exist_ok=True)
    report = work / "fuzz_readers.json"
    env = dict(os.environ, ONLINEPG_FUZZ="long", ONLINEPG_FUZZ_REPORT=str(report))
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(ROOT / "tests" /
                        "test_fuzz_readers.py")], cwd=ROOT, env=env, capture_output=True, text=True)
    tail = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else ""
    if r.returncode != 0:
        raise SystemExit(f"the fuzz suite failed ({tail}); fix it before recording its figures:\n{r.stdout[-4000:]}")
    data = json.loads(report.read_text())
    rows = []
    for name, counts in data["types"].items():
        per = {o: sum(n for k, n in counts.items() if k.endswith(": " + o)) for o in FUZZ_OUTCOMES}
        rows.append(dict(file=name, cases=sum(per.values()), **per))
    return {"report": data, "rows": rows, "pytest": tail}


def fuzz_render(record: dict, opts) -> str:
    rows = record["rows"]
    cells = [[r["file"], r["cases"]] + [r[o] for o in FUZZ_OUTCOMES] for r in rows]
    cells.append(["all", sum(r["cases"] for r in rows)] + [sum(r[o] for r in rows) for o in FUZZ_OUTCOMES])
    return prose("fuzz", faults=", ".join(FUZZ_FAULTS), examples=record["report"]["examples_per_pair"],
                 pytest=record["pytest"], table=table(["file", "cases", "stopped (exit 2)", "warned, went on",
                                                       "no effect", "valid file, other values"], cells))


# Every section in the order RESULTS.md shows them. A new section is a NAME_run (its experiments -> a record),
# a NAME_render (record -> markdown, through its template tools/results_prose/NAME.md) and one entry here.
SECTIONS = {
    "speed": Section(speed_run, speed_render),
    "reference": Section(reference_run, reference_render),
    "real": Section(real_run, real_render),
    "raster": Section(raster_run, raster_render),
    "mapping": Section(mapping_run, mapping_render),
    "gap": Section(gap_run, gap_render),
    "keyframe": Section(keyframe_run, keyframe_render),
    "stride": Section(stride_run, stride_render),
    "stretch": Section(stretch_run, stretch_render),
    "freespace": Section(freespace_run, freespace_render),
    "splatdepth": Section(splatdepth_run, splatdepth_render),
    "archs": Section(archs_run, archs_render),
    "clustering": Section(clustering_run, clustering_render),
    "panoptic": Section(panoptic_run, panoptic_render),
    "fusion": Section(fusion_run, fusion_render),
    "query": Section(query_run, query_render),
    "ecosystem": Section(ecosystem_run, ecosystem_render),
    "fuzz": Section(fuzz_run, fuzz_render),
}


def headline(parts: Path) -> list:
    """The table RESULTS.md opens with: the panoptic section's held-out means of the defaults, the paper-exact
    mode and the mask-free reference (from docs/results/panoptic.json, so it moves only with that section)."""
    import statistics

    path = parts / "panoptic.json"
    if not path.exists():
        return []
    rows = [r for r in json.loads(path.read_text()) if r["seed"] in PANOPTIC_HELD_OUT]
    cells = []
    for name, desc, _, _ in PANOPTIC_VARIANTS[:3]:
        out = [desc]
        for p in PANOPTIC_PRESETS:
            rs = [r for r in rows if r["variant"] == name and r["preset"] == p]
            out += [f"{statistics.mean(r[k] for r in rs):.1f}" if rs else "-" for k in ("mIoU", "PRQ_T", "PRQ_S")]
        cells.append(out)
    return [prose("_headline", held_out=", ".join(map(str, PANOPTIC_HELD_OUT)), table=table(
        ["method"] + [f"{p} {m}" for p in PANOPTIC_PRESETS for m in ("mIoU", "PRQ(T)", "PRQ(S)")], cells))]


STAMP = re.compile(r"_Generated by `[^`]*`[^\n]*_\n\n")  # the line a section's run puts under its title


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default=str(ROOT / "runs" / "results"))
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--fresh", action="store_true", help="re-render scenes even if present")
    ap.add_argument("--sections", nargs="*", choices=SECTIONS, default=list(SECTIONS),
                    help="sections to regenerate; the others keep their last output in docs/results/ (none: only "
                         "reassemble RESULTS.md from them)")
    ap.add_argument("--render", action="store_true",
                    help="rewrite the --sections' text from their stored records (docs/results/NAME.json) without "
                         "running anything: for a change of wording; each keeps the stamp of the run it reports")
    ap.add_argument("--out", default=str(ROOT / "docs" / "RESULTS.md"))
    return ap


def rendered(name: str, parts: Path, opts) -> str:
    """Section ``name`` rendered again from its stored record, under the stamp its stored markdown carries."""
    stamp = STAMP.search((parts / f"{name}.md").read_text())
    record = json.loads((parts / f"{name}.json").read_text())
    md = SECTIONS[name].render(record, opts)
    return md.replace("\n\n", "\n\n" + (stamp.group(0) if stamp else ""), 1)


def assembled(parts: Path) -> str:
    """RESULTS.md: the head, the headline table, then every section's stored markdown in ``SECTIONS`` order."""
    body = [(parts / f"{name}.md").read_text() for name in SECTIONS if (parts / f"{name}.md").exists()]
    return prose("_head") + "".join(headline(parts)) + "\n" + "\n".join(body)


def main() -> int:
    args = parser().parse_args()
    parts = Path(args.out).parent / "results"
    parts.mkdir(parents=True, exist_ok=True)
    for name in args.sections:
        if args.render:
            (parts / f"{name}.md").write_text(rendered(name, parts, args))
            continue
        t0 = time.time()
        rows = SECTIONS[name].run(args)
        md = SECTIONS[name].render(rows, args)
        stamp = (f"_Generated by `python tools/make_results.py --sections {name}` on {dt.date.today().isoformat()} "
                 f"({(time.time() - t0) / 60:.1f} min). Machine: {machine()}._\n\n")
        (parts / f"{name}.json").write_text(json.dumps(rows, indent=1))
        (parts / f"{name}.md").write_text(md.replace("\n\n", "\n\n" + stamp, 1))
    Path(args.out).write_text(assembled(parts))
    print(f"wrote {args.out} ({', '.join(args.sections) or 'none'} {'re-rendered' if args.render else 'regenerated'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
