"""``onlinepg-ti bench run``: whole runs timed in alternation, the defaults against other settings.

Each round runs ``onlinepg-ti run`` once per side, in a fresh process (its own Taichi runtime and peak RSS),
sides in turn (A B A B ...), so a drift of the machine's speed hits both sides alike. Per side: FPS median and
range, the four stages' median seconds, peak RSS, what holds the memory (timings.json's ``memory_mb``), the
time per composited tile-Gaussian pair, and the map's quality and panoptic metrics (deterministic: the first
round's). Sides are named by their settings: ``defaults`` and e.g. ``mapping.render_scale=1.0``.
"""
from __future__ import annotations

import json
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

from ..errors import OnlinePGError

STAGES = ("preprocess", "optimize", "cluster", "fuse")
# timings.json's seconds per window of stage #3 (clustering, then its local grids) and #4 (the fusion)
PER_WINDOW = ("cluster_s_per_window", "local_grid_s_per_window", "fuse_s_per_window")


def ns_per_pair(t: dict) -> Optional[float]:
    """Optimise seconds per composited tile-Gaussian pair (all renders of all keyframes), in ns."""
    pairs = sum(k["renders"] * k["pairs_per_render"] for k in t.get("per_keyframe", []) if k["pairs_per_render"] >= 0)
    return 1e9 * t["stages_s"]["optimize"] / pairs if pairs else None


def summarise(runs: List[dict]) -> dict:
    """One side's rounds (each: timings, quality, metrics) -> medians, ranges and the first round's figures."""
    ts = [r["timings"] for r in runs]
    fps = [t["fps"] for t in ts]
    rss = [t["peak_rss_mb"] for t in ts]
    nspp = [x for x in (ns_per_pair(t) for t in ts) if x is not None]
    return {"rounds": len(ts), "fps": fps, "fps_median": statistics.median(fps), "fps_min": min(fps),
            "fps_max": max(fps), "wall_s_median": statistics.median(t["wall_s"] for t in ts),
            "stages_s_median": {s: statistics.median(t["stages_s"].get(s, 0.0) for t in ts) for s in STAGES},
            "per_window_s_median": {k: statistics.median(t[k] for t in ts) for k in PER_WINDOW if k in ts[0]},
            "peak_rss_mb": rss, "peak_rss_mb_max": max(rss), "memory_mb": ts[0].get("memory_mb", {}),
            "ns_per_pair_median": statistics.median(nspp) if nspp else None,
            "render_scale": ts[0].get("render_scale"), "gaussians": sorted({t.get("gaussians") for t in ts},
                                                                           key=lambda g: -1 if g is None else g),
            "frames": ts[0]["frames"], "keyframes": ts[0]["keyframes"],
            "quality": runs[0].get("quality"), "metrics": runs[0].get("metrics")}


def _one_run(scene: str, out: Path, sets: Sequence[str], evaluate: bool, configs: Sequence[str] = ()) -> dict:
    cmd = [sys.executable, "-m", "onlinepg_ti", "run", scene, "--out", str(out), "--overwrite"]
    for c in configs:
        cmd += ["--config", c]
    for s in sets:
        cmd += ["--set", s]
    if not evaluate:
        cmd.append("--no-eval")
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or ["(no output)"]
        raise OnlinePGError(f"bench run: `{' '.join(cmd)}` exited {p.returncode}: {tail[0]}")
    read = lambda name: json.loads((out / name).read_text()) if (out / name).exists() else None
    metrics = read("metrics.json")
    if metrics:
        metrics = next(iter(metrics.get("scenes", {}).values()), None)
        metrics = {k: metrics[k] for k in ("mIoU", "mAcc", "PRQ_T", "PRQ_S") if k in metrics} if metrics else None
    return {"timings": read("timings.json"), "quality": read("quality.json"), "metrics": metrics}


def bench_run(scene: str, work: str, sets: Sequence[str] = (), against: Sequence[Sequence[str]] = (),
              rounds: int = 3, evaluate: bool = True, log: Callable[[str], None] = print,
              configs: Sequence[str] = ()) -> Dict[str, dict]:
    """``rounds`` rounds of one run per side: the defaults (+ ``sets``), then each of ``against`` (settings
    added to ``sets``). Runs go to ``work``/<side>_<round>. Returns side name -> ``summarise``."""
    if rounds < 1:
        raise OnlinePGError("bench run: --repeat must be >= 1")
    sides = [("defaults", list(sets))] + [(" ".join(a), list(sets) + list(a)) for a in against]
    runs: Dict[str, List[dict]] = {name: [] for name, _ in sides}
    for r in range(rounds):
        for i, (name, opts) in enumerate(sides):
            res = _one_run(scene, Path(work) / f"side{i}_{r}", opts, evaluate, configs)
            runs[name].append(res)
            t = res["timings"]
            log(f"round {r + 1}/{rounds} {name}: {t['fps']:.2f} FPS, {t['wall_s']:.1f} s, "
                f"peak RSS {t['peak_rss_mb']:.0f} MB")
    return {name: summarise(rs) for name, rs in runs.items()}


def format_bench_run(summary: Dict[str, dict]) -> str:
    """The sides as a table: FPS median (range), stages, peak RSS, ns per pair, quality, PRQ(T)."""
    head = ("| side | render scale | FPS median (min - max) | wall (s) | preprocess / optimise / cluster / fuse (s) "
            "| peak RSS (MB) | ns per pair | keyframe PSNR (dB) / depth L1 (cm) | non-keyframe PSNR / depth L1 "
            "| mIoU / PRQ(T) / PRQ(S) |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, s in summary.items():
        st = s["stages_s_median"]
        q, m = s.get("quality") or {}, s.get("metrics") or {}
        kf, nk = q.get("keyframes", {}), q.get("non_keyframes", {})
        qk = f"{kf['psnr']:.2f} / {kf['depth_l1_cm']:.2f}" if kf else "-"
        qn = f"{nk['psnr']:.2f} / {nk['depth_l1_cm']:.2f}" if nk else "-"
        mm = f"{m['mIoU']:.2f} / {m['PRQ_T']:.2f} / {m['PRQ_S']:.2f}" if m else "-"
        nspp = f"{s['ns_per_pair_median']:.0f}" if s["ns_per_pair_median"] is not None else "-"
        lines.append(f"| {name} | {s['render_scale']} | {s['fps_median']:.2f} ({s['fps_min']:.2f} - {s['fps_max']:.2f}) "
                     f"| {s['wall_s_median']:.1f} | {' / '.join(f'{st[k]:.1f}' for k in STAGES)} "
                     f"| {s['peak_rss_mb_max']:.0f} | {nspp} | {qk} | {qn} | {mm} |")
    return "\n".join(lines)
