"""Where the time goes: run an `onlinepg-ti` command with every Taichi kernel synchronised and timed.

    python tools/profile_kernels.py [--json OUT.json] -- run DATASET --out RUN [options...]

Each ``*_kernel`` of ``onlinepg_ti.kernels`` is wrapped before the CLI is imported, so every caller gets the
timed version (a kernel compiled per spec, as ``forward_kernel(ForwardSpec(...))``, under its own name); a call is timed from launch to ``ti.sync()``. The sync after each launch removes any overlap
between kernels and Python, so the command runs a little slower than it does normally: use it for the split,
and the command's own timings.json for the speed. A kernel's first call compiles it (or loads it from
Taichi's offline cache), so the table shows that call apart (*first ms*) and *ms/call* over the later ones;
*total s* counts every call.
"""
from __future__ import annotations

import argparse
import collections
import importlib
import json
import pkgutil
import sys
import time
from typing import Dict, List


def instrument() -> Dict[str, list]:
    """Wrap every kernel; returns {name: [seconds, calls, first call's seconds]}, filled as they run."""
    import taichi as ti

    import onlinepg_ti.kernels as kernels

    stats: Dict[str, list] = collections.defaultdict(lambda: [0.0, 0, 0.0])

    def timed(kernel, name):
        def call(*args, **kw):
            t0 = time.perf_counter()
            result = kernel(*args, **kw)
            ti.sync()
            s = stats[name]
            dt = time.perf_counter() - t0
            s[0] += dt
            s[1] += 1
            if s[1] == 1:
                s[2] = dt  # the first call compiles (or loads from the offline cache)
            return result
        return call

    def timed_factory(factory):
        # a kernel built per spec (forward_kernel(ForwardSpec) ...) is timed under its own name
        cache = {}

        def build(spec):
            if spec not in cache:
                kernel = factory(spec)
                cache[spec] = timed(kernel, kernel.__name__)
            return cache[spec]
        return build

    for info in pkgutil.iter_modules(kernels.__path__):
        mod = importlib.import_module(f"onlinepg_ti.kernels.{info.name}")
        for name in dir(mod):
            obj = getattr(mod, name)
            if not name.endswith("_kernel") or not callable(obj):
                continue
            setattr(mod, name, timed_factory(obj) if hasattr(obj, "cache_info") else timed(obj, name))
    return stats


def table(stats: Dict[str, list], top: int = 12) -> List[dict]:
    # ms_per_call leaves the first call out (it includes the compile) wherever there are later calls
    rows = [{"kernel": k, "seconds": round(v[0], 3), "calls": v[1], "first_ms": round(1000 * v[2], 3),
             "ms_per_call": round(1000 * ((v[0] - v[2]) / (v[1] - 1) if v[1] > 1 else v[0]), 3)}
            for k, v in stats.items() if v[1]]
    return sorted(rows, key=lambda r: -r["seconds"])[:top]


def main(argv: List[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="also write the table here")
    ap.add_argument("--top", type=int, default=12)
    ap.add_argument("command", nargs=argparse.REMAINDER, help="-- and an onlinepg-ti command line")
    args = ap.parse_args(argv)
    cmd = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not cmd:
        ap.error("give an onlinepg-ti command after --")
    stats = instrument()
    from onlinepg_ti import cli

    t0 = time.perf_counter()
    code = cli.main(cmd)
    wall = time.perf_counter() - t0
    rows = table(stats, args.top)
    total = sum(v[0] for v in stats.values())
    print(f"wall {wall:.1f} s, in kernels {total:.1f} s")
    print(f"{'kernel':<32}{'total s':>9}{'calls':>8}{'first ms':>10}{'ms/call':>10}")
    for r in rows:
        print(f"{r['kernel']:<32}{r['seconds']:>9.2f}{r['calls']:>8}{r['first_ms']:>10.1f}{r['ms_per_call']:>10.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"wall_s": wall, "kernels_s": total, "command": cmd, "kernels": rows}, f, indent=1)
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
