#!/usr/bin/env python3
"""Wall time per rasterizer kernel (render and backward) on the benchmark room, on the CPU arch.

    python tools/profile_raster.py [--gaussians 100000] [--size 320x240] [--repeat 5]
"""
import argparse
import time
from collections import defaultdict

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gaussians", type=int, default=100000)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))

    from onlinepg_ti import backend
    backend.init("cpu")
    import onlinepg_ti.kernels.binning as kb
    import onlinepg_ti.kernels.project as kp
    import onlinepg_ti.kernels.project_backward as kpb
    import onlinepg_ti.kernels.raster_backward as krb
    import onlinepg_ti.kernels.raster_forward as kf
    from onlinepg_ti.bench.scene import room_gaussians
    from onlinepg_ti.raster.rasterizer import Rasterizer

    g, cam = room_gaussians(args.gaussians, w, h)
    r = Rasterizer()
    gc = np.full((h, w, 3), 1e-3, np.float32)
    gd = np.full((h, w), 1e-3, np.float32)
    r.backward(r.render(g, cam), gc, gd)  # compile everything first

    spent = defaultdict(float)
    for mod in (kp, kb, kf, krb, kpb):
        for name in [n for n in dir(mod) if n.endswith("_kernel")]:
            kernel = getattr(mod, name)

            def timed(*a, _k=kernel, _n=name):
                t0 = time.perf_counter()
                out = _k(*a)
                spent[_n] += time.perf_counter() - t0
                return out

            setattr(mod, name, timed)
    t_render = t_back = 0.0
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        out = r.render(g, cam)
        t1 = time.perf_counter()
        r.backward(out, gc, gd)
        t_render += t1 - t0
        t_back += time.perf_counter() - t1
    n = args.repeat
    print(f"{args.gaussians} Gaussians at {w}x{h}, {out.ctx.pairs} pairs, mean of {n} runs")
    print(f"render   {1000 * t_render / n:7.1f} ms")
    print(f"backward {1000 * t_back / n:7.1f} ms")
    for name, s in sorted(spent.items(), key=lambda kv: -kv[1]):
        print(f"  {name:<26}{1000 * s / n:7.1f} ms")


if __name__ == "__main__":
    main()
