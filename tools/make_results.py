#!/usr/bin/env python3
"""Regenerate docs/RESULTS.md: every figure in it comes from this script.

    python tools/make_results.py [--work runs/results] [--dim 512] [--seeds 0 1 2] [--fresh]

It synthesises the benchmark scenes (reusing ones already rendered with the same options unless --fresh),
runs ``onlinepg-ti run`` on each, evaluates, and writes the tables with the machine and date. About 15
minutes on 2 CPU cores with the defaults.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numpy
    import taichi

    mem = ""
    try:
        kb = int(next(l for l in open("/proc/meminfo") if l.startswith("MemTotal")).split()[1])
        mem = f", {kb / 2**20:.0f} GiB RAM"
    except (OSError, StopIteration):
        pass
    return (f"{cpu}, {os.cpu_count()} cores{mem}; {platform.system()} {platform.release()}; Python "
            f"{platform.python_version()}, numpy {numpy.__version__}, Taichi {taichi.__version__}")


def cli(*args) -> None:
    cmd = [sys.executable, "-m", "onlinepg_ti.cli", *map(str, args)]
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


def reference_section(work: Path, dim: int, seeds, fresh: bool) -> tuple:
    rows = []
    for noise in ("clean", "realistic", "harsh"):
        for seed in seeds:
            scene, synth_s = ensure_scene(work, "room", noise, seed, dim, fresh)
            run = work / "runs" / f"reference_{scene.name}"
            cli("run", scene, "--out", run)
            m = json.loads((run / "metrics.json").read_text())
            t = json.loads((run / "timings.json").read_text())
            s = next(iter(m["scenes"].values()))
            rows.append(dict(noise=noise, seed=seed, **{k: s[k] for k in ("mIoU", "mAcc", "PRQ_T", "PRQ_S", "coverage")},
                             fps=t["fps"], wall_s=t["wall_s"], keyframes=t["keyframes"], synth_s=synth_s,
                             rss=t["peak_rss_mb"]))
    lines = ["## Reference fusion on the synthetic benchmark (issue 2)", "",
             "The numpy reference fusion (`fusion.method=reference`: confidence-weighted voxel features, class by "
             "argmax cosine, instances = connected components of same-class voxels) on the `room` scene "
             f"(300 frames, 15 keyframes, D = {dim}), per prior-noise preset and seed. Metrics in percent on the "
             "GT points (DATA.md §5, 5 cm radius); coverage = GT points with a voxel within the radius.", "",
             "| noise | seed | mIoU | mAcc | PRQ(T) | PRQ(S) | coverage | run wall (s) | FPS | peak RSS (MB) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['noise']} | {r['seed']} | {r['mIoU']:.2f} | {r['mAcc']:.2f} | {r['PRQ_T']:.2f} | "
                     f"{r['PRQ_S']:.2f} | {r['coverage']:.1f} | {r['wall_s']:.1f} | {r['fps']:.1f} | {r['rss']:.0f} |")
    lines += ["", "Mean over seeds:", "", "| noise | mIoU | mAcc | PRQ(T) | PRQ(S) |", "|---|---|---|---|---|"]
    for noise in ("clean", "realistic", "harsh"):
        rs = [r for r in rows if r["noise"] == noise]
        mean = {k: sum(r[k] for r in rs) / len(rs) for k in ("mIoU", "mAcc", "PRQ_T", "PRQ_S")}
        lines.append(f"| {noise} | {mean['mIoU']:.2f} | {mean['mAcc']:.2f} | {mean['PRQ_T']:.2f} | {mean['PRQ_S']:.2f} |")
    synth = [r["synth_s"] for r in rows]
    lines += ["", f"Rendering one `room` scene (`onlinepg-ti synth`, 300 frames at 640x480 + priors) took "
                  f"{min(synth):.0f}-{max(synth):.0f} s on the CPU arch.", ""]
    return "\n".join(lines), rows


def real_data_section(work: Path) -> tuple:
    data = ROOT.parent / "shared" / "data"
    lines = ["## Real frames, geometry only (issue 2)", ""]
    rows = []
    for name in ("redwood-livingroom1-micro", "redwood-rgbd-5"):
        src = data / name
        if not src.is_dir():
            lines.append(f"- {name}: not present at {src}, skipped.")
            continue
        run = work / "runs" / f"reference_{name}"
        cli("run", src, "--out", run)
        t = json.loads((run / "timings.json").read_text())
        import numpy as np

        with np.load(run / "grid.npz") as g:
            vox = len(g["coords"])
        rows.append(dict(name=name, frames=t["frames"], keyframes=t["keyframes"], voxels=vox, wall_s=t["wall_s"], fps=t["fps"]))
        lines.append(f"- `{name}`: {t['frames']} frames, {t['keyframes']} keyframes, {vox} occupied 3 cm voxels, "
                     f"{t['wall_s']:.1f} s ({t['fps']:.1f} FPS). No priors there, so no classes or instances.")
    lines.append("")
    return "\n".join(lines), rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default=str(ROOT / "runs" / "results"))
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--fresh", action="store_true", help="re-render scenes even if present")
    ap.add_argument("--out", default=str(ROOT / "docs" / "RESULTS.md"))
    args = ap.parse_args()
    work = Path(args.work)
    t0 = time.time()
    ref_md, ref_rows = reference_section(work, args.dim, args.seeds, args.fresh)
    real_md, real_rows = real_data_section(work)
    head = ["# Results", "",
            f"Generated by `python tools/make_results.py` on {dt.date.today().isoformat()} "
            f"in {(time.time() - t0) / 60:.1f} minutes.", "", f"Machine: {machine()}.", "",
            "Timings are wall-clock on this machine; the metrics are deterministic for a seed.", ""]
    text = "\n".join(head) + "\n" + ref_md + "\n" + real_md
    Path(args.out).write_text(text)
    raw = Path(args.out).with_name("results.json")
    raw.write_text(json.dumps({"reference": ref_rows, "real": real_rows}, indent=1))
    print(f"wrote {args.out} and {raw}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
