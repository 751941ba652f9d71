"""``onlinepg-ti bench raster``: the Gaussian rasterizer's forward and forward + backward against the numpy tile
rasterizer in the same run.

Times are medians of ``repeat`` runs after one warm-up (which also compiles the kernels); a render's
timing includes its host-side buffers and prefix sums, as a caller would pay them.
"""
from __future__ import annotations

from typing import Callable, List, Sequence

import numpy as np

from .timing import interleaved_ms, median_ms


def bench_raster(archs: Sequence[str], sizes: Sequence[tuple], counts: Sequence[int], repeat: int = 5,
                 numpy_repeat: int = 1, with_numpy: bool = True, log: Callable[[str], None] = print,
                 forwards: Sequence[str] = ("auto",), backwards: Sequence[str] = ("auto",),
                 bin_culls: Sequence[str] = ("ellipse",)) -> List[dict]:
    """Forward and forward+backward milliseconds per (arch, forward schedule, backward schedule, bin cull, size,
    count), and the numpy tile rasterizer's. ``forwards`` / ``backwards`` / ``bin_culls``: RasterConfig.forward
    / .schedule / .bin_cull values to time on every arch (e.g. rows and pixels), interleaved round by round
    within an arch (``_interleaved_ms``), so their ratios are not a drift of the machine."""
    from .. import backend
    from .scene import room_gaussians
    from ..raster.rasterizer import RasterConfig, Rasterizer
    from ..reference.raster_tiles import NumpyTileRasterizer

    rows = []
    scenes = {}
    for (w, h) in sizes:
        for n in counts:
            scenes[(w, h, n)] = room_gaussians(n, w, h)
    rng = np.random.default_rng(0)
    for (w, h) in sizes:
        gc = (rng.standard_normal((h, w, 3)) * 1e-3).astype(np.float32)
        gd = (rng.standard_normal((h, w)) * 1e-3).astype(np.float32)
        for n in counts:
            g, cam = scenes[(w, h, n)]
            row = dict(width=w, height=h, gaussians=n)
            if with_numpy:
                npr = NumpyTileRasterizer()
                row["numpy_fwd_ms"] = median_ms(lambda: npr.render(g, cam), numpy_repeat)
                row["numpy_fwdbwd_ms"] = median_ms(lambda: npr.backward(npr.render(g, cam), gc, gd), numpy_repeat)
            for arch in archs:
                backend.init(arch)
                ras = [Rasterizer(RasterConfig(forward=f, schedule=b, bin_cull=c))
                       for f in forwards for b in backwards for c in bin_culls]
                timed = interleaved_ms([(lambda r=r: r.render(g, cam)) for r in ras] +
                                        [(lambda r=r: r.backward(r.render(g, cam), gc, gd)) for r in ras], repeat)
                for k, r in enumerate(ras):
                    out = r.render(g, cam)
                    r2 = dict(row, arch=arch, forward=r.config.resolved_forward(),
                              backward=r.config.resolved_schedule(), bin_cull=r.config.bin_cull,
                              pairs=int(out.ctx.pairs), coverage=float(out.alpha.mean()),
                              mean_last=float(out.ctx.last.mean()), fwd_ms=timed[k], fwdbwd_ms=timed[len(ras) + k])
                    if with_numpy:
                        r2["speedup_fwd"] = r2["numpy_fwd_ms"] / r2["fwd_ms"]
                        r2["speedup_fwdbwd"] = r2["numpy_fwdbwd_ms"] / r2["fwdbwd_ms"]
                    rows.append(r2)
                    log(format_raster_row(r2))
    backend.init("cpu")
    return rows


RASTER_HEADER = (f"{'arch':<7}{'forward':>8}{'backward':>9}{'cull':>8}{'image':>9}{'gaussians':>10}{'pairs':>9}{'fwd ms':>9}{'fwd+bwd':>9}"
                 f"{'numpy fwd':>11}{'numpy f+b':>11}{'x fwd':>7}{'x f+b':>7}")


def format_raster_row(r: dict) -> str:
    img = f"{r['width']}x{r['height']}"
    s = f"{r['arch']:<7}{r['forward']:>8}{r['backward']:>9}{r['bin_cull']:>8}{img:>9}{r['gaussians']:>10}{r['pairs']:>9}{r['fwd_ms']:>9.1f}{r['fwdbwd_ms']:>9.1f}"
    if "numpy_fwd_ms" in r:
        s += (f"{r['numpy_fwd_ms']:>11.0f}{r['numpy_fwdbwd_ms']:>11.0f}{r['speedup_fwd']:>7.1f}"
              f"{r['speedup_fwdbwd']:>7.1f}")
    return s
