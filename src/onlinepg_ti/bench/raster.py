"""``onlinepg-ti bench``: kernel microbenchmarks, each against its numpy reference in the same run.

Times are medians of ``repeat`` runs after one warm-up (which also compiles the kernels); a render's
timing includes its host-side buffers and prefix sums, as a caller would pay them.
"""
from __future__ import annotations

import time
from typing import Callable, List, Sequence

import numpy as np


def _interleaved_ms(fns: Sequence[Callable[[], object]], repeat: int) -> List[float]:
    """Median milliseconds of each of ``fns``, timed in turn within each of ``repeat`` rounds (after one warm-up
    round), so a drift of the machine's speed during the benchmark hits every one of them alike."""
    for fn in fns:
        fn()  # warm-up / compile
    ts: List[List[float]] = [[] for _ in fns]
    for _ in range(repeat):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t0)
    return [1000.0 * float(np.median(t)) for t in ts]


def _median_ms(fn: Callable[[], object], repeat: int) -> float:
    return _interleaved_ms([fn], repeat)[0]


def bench_raster(archs: Sequence[str], sizes: Sequence[tuple], counts: Sequence[int], repeat: int = 5,
                 numpy_repeat: int = 1, with_numpy: bool = True, log: Callable[[str], None] = print,
                 forwards: Sequence[str] = ("auto",), backwards: Sequence[str] = ("auto",),
                 bin_culls: Sequence[str] = ("ellipse",)) -> List[dict]:
    """Forward and forward+backward milliseconds per (arch, forward schedule, backward schedule, bin cull, size,
    count), and the numpy tile rasterizer's. ``forwards`` / ``backwards`` / ``bin_culls``: RasterConfig.forward
    / .schedule / .bin_cull values to time on every arch (e.g. rows and pixels), interleaved round by round
    within an arch (``_interleaved_ms``), so their ratios are not a drift of the machine."""
    from . import backend
    from .bench_scene import room_gaussians
    from .raster.rasterizer import RasterConfig, Rasterizer
    from .reference.raster_tiles import NumpyTileRasterizer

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
                row["numpy_fwd_ms"] = _median_ms(lambda: npr.render(g, cam), numpy_repeat)
                row["numpy_fwdbwd_ms"] = _median_ms(lambda: npr.backward(npr.render(g, cam), gc, gd), numpy_repeat)
            for arch in archs:
                backend.init(arch)
                ras = [Rasterizer(RasterConfig(forward=f, schedule=b, bin_cull=c))
                       for f in forwards for b in backwards for c in bin_culls]
                timed = _interleaved_ms([(lambda r=r: r.render(g, cam)) for r in ras] +
                                        [(lambda r=r: r.backward(r.render(g, cam), gc, gd)) for r in ras], repeat)
                for k, r in enumerate(ras):
                    out = r.render(g, cam)
                    r2 = dict(row, arch=arch, forward=r.config.resolved_forward(),
                              backward=r.config.resolved_schedule(), bin_cull=r.config.bin_cull,
                              pairs=int(out.ctx["pairs"]), coverage=float(out.alpha.mean()),
                              mean_last=float(out.ctx["last"].mean()), fwd_ms=timed[k], fwdbwd_ms=timed[len(ras) + k])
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


def bench_cluster(scene: str, archs: Sequence[str], repeat: int = 5, log: Callable[[str], None] = print) -> List[dict]:
    """One window of the paper's size (the first ``window.size`` keyframes of ``scene``): clustering time by
    step, local grid time (built as the run builds a window that moved), and the overlap kernel against the two numpy references on the same segments."""
    from . import backend
    from .config import load_config
    from .io.detect import open_sequence
    from .io.priors import PriorsReader
    from .panoptic.clustering import cluster_window, count_overlaps
    from .panoptic.grids import build_local_grid
    from .panoptic.local_map import cluster_config, segment_config
    from .panoptic.segments import observe_keyframe
    from .reference.clustering import overlap_reference, overlap_sparse

    cfg = load_config()
    seq = open_sequence(scene, "auto", 1, 0, None)
    pri = PriorsReader(f"{scene}/priors")
    if not pri.exists:
        from .errors import DataError

        raise DataError(scene, "has no priors/ folder: the clustering benchmark needs masks and features")
    idx = list(range(0, len(seq), cfg.mapping.keyframe_every))[:cfg.window.size]
    rows = []
    for arch in archs:
        backend.init(arch)
        obs = []
        for n, i in enumerate(idx):
            f = seq.load(i)
            obs.append(observe_keyframe(n, f, pri.read(f.stem, *f.depth.shape), segment_config(cfg)))
        segs = [s for o in obs for s in o.segments]
        keysets = [s.keys for s in segs]
        cc = cluster_config(cfg)
        inst = cluster_window(obs, cc)
        r = dict(arch=arch, keyframes=len(obs), segments=len(segs), entries=int(sum(len(k) for k in keysets)),
                 instances=inst.n_instances)
        steps = {k: [] for k in ("overlap", "visibility", "graph", "cluster")}
        for _ in range(repeat):
            s = cluster_window(obs, cc).seconds
            for k in steps:
                steps[k].append(s[k])
        r.update({f"{k}_ms": 1000 * float(np.median(v)) for k, v in steps.items()})
        # as a run builds a window that moved: its last ``window.step`` keyframes new to the global map
        once = cfg.fusion.feature_keyframes == "new"
        new, samples = (min(cfg.window.step, len(obs)), cfg.matching.feature_samples) if once else (0, None)
        r["local_grid_ms"] = _median_ms(lambda: build_local_grid(obs, inst, cfg.grid.voxel_size, new, samples),
                                        max(1, repeat // 2))
        r["overlap_kernel_ms"] = _median_ms(lambda: count_overlaps(segs), repeat)
        r["overlap_numpy_pairwise_ms"] = _median_ms(lambda: overlap_reference(keysets), 1)
        r["overlap_numpy_sparse_ms"] = _median_ms(lambda: overlap_sparse(keysets), repeat)
        rows.append(r)
        log(f"{arch:<7} {r['segments']:>4} segments {r['entries']:>7} voxel entries -> {r['instances']:>3} instances | "
            f"cluster {r['cluster_ms']:7.1f} ms (overlap {r['overlap_ms']:.1f}, visibility {r['visibility_ms']:.1f}, "
            f"graph {r['graph_ms']:.1f}) | local grids {r['local_grid_ms']:7.1f} ms | overlap kernel "
            f"{r['overlap_kernel_ms']:.1f} ms vs numpy pairwise {r['overlap_numpy_pairwise_ms']:.0f} ms "
            f"(x{r['overlap_numpy_pairwise_ms'] / r['overlap_kernel_ms']:.1f}), scipy sparse "
            f"{r['overlap_numpy_sparse_ms']:.1f} ms (x{r['overlap_numpy_sparse_ms'] / r['overlap_kernel_ms']:.1f})")
    backend.init("cpu")
    return rows


def _scene_windows(scene: str, cfg) -> list:
    """The local grids of every window of ``scene`` with the run's schedule (no Gaussians), in order."""
    from .io.detect import open_sequence
    from .io.priors import PriorsReader
    from .panoptic.local_map import LocalMapStage

    seq = open_sequence(scene, "auto", 1, 0, None)
    pri = PriorsReader(f"{scene}/priors")
    if not pri.exists:
        from .errors import DataError

        raise DataError(scene, "has no priors/ folder: the fusion benchmark needs masks and features")
    grids = []
    stage = LocalMapStage(cfg, on_local_map=lambda win, inst, grid: grids.append(grid))
    for n, i in enumerate(range(0, len(seq), cfg.mapping.keyframe_every)):
        f = seq.load(i)
        stage.push(stage.observe(n, f, pri.read(f.stem, *f.depth.shape)))
    stage.flush()
    return grids


def bench_fuse(scene: str, archs: Sequence[str], repeat: int = 3, log: Callable[[str], None] = print) -> List[dict]:
    """Stage #4 per window of ``scene``: matching and the eq. 12-15 update (Taichi kernels), warm (the
    median of ``repeat`` passes over all windows after one pass that compiles), beside the same update
    written as vectorised numpy (``reference/global_fusion.py``)."""
    from . import backend
    from .config import load_config
    from .panoptic.global_map import GlobalMap
    from .reference.global_fusion import fuse_features_numpy, update_labels_numpy

    cfg = load_config()
    backend.init("cpu")
    grids = _scene_windows(scene, cfg)
    rows = []
    for arch in archs:
        backend.init(arch)
        passes = []
        for p in range(repeat + 1):  # pass 0 compiles the kernels
            g = GlobalMap(cfg.grid.voxel_size, cfg.matching.mode, feature_samples=cfg.matching.feature_samples)
            passes.append([g.fuse(w) for w in grids])
        for k, w in enumerate(grids):
            warm = [ps[k] for ps in passes[1:]]
            r = dict(arch=arch, window=k, local_voxels=len(w), global_voxels=warm[0]["global_voxels"],
                     matched=warm[0]["matched"], new=warm[0]["new_instances"],
                     match_ms=1000 * float(np.median([x["match_s"] for x in warm])),
                     update_ms=1000 * float(np.median([x["update_s"] for x in warm])),
                     fuse_ms=1000 * float(np.median([x["fuse_s"] for x in warm])),
                     first_pass_ms=1000 * passes[0][k]["fuse_s"])
            rows.append(r)
        # the numpy update of the last window on the map the earlier windows built (same inputs as the kernels)
        g = GlobalMap(cfg.grid.voxel_size, cfg.matching.mode, feature_samples=cfg.matching.feature_samples)
        for w in grids[:-1]:
            g.fuse(w)
        last = grids[-1]
        rws = g._rows_for(last.keys, g.lookup(last.keys))
        from .panoptic.matching import padded_rows

        F = g.F.reshape(-1, g.Dp) if g.D else None
        # what the kernels fuse: the new keyframes' features where the grid has them (grids.py), else F_l
        F_in, C_in = (last.F, last.C) if last.C_fuse is None else (last.F_fuse, last.C_fuse)
        F_l = padded_rows(F_in).reshape(len(last), g.Dp) if g.D else None
        T_l = np.where(last.T >= 0, last.T + g.next_id, -1).astype(np.int32)  # as new ids: every branch runs
        times = []
        for _ in range(repeat):
            Fc, Cc, Tc, Kc = (F.copy() if F is not None else None), g.C.copy(), g.T.copy(), g.K.copy()
            t0 = time.perf_counter()
            if Fc is not None:
                fuse_features_numpy(rws, F_l, C_in, Fc, Cc)
            update_labels_numpy(rws, T_l, last.K, Tc, Kc)
            times.append(time.perf_counter() - t0)
        rows[-1]["numpy_update_ms"] = 1000 * float(np.median(times))
        for r in rows[-len(grids):]:
            extra = (f" | numpy update {r['numpy_update_ms']:.0f} ms (x{r['numpy_update_ms'] / r['update_ms']:.1f})"
                     if "numpy_update_ms" in r else "")
            log(f"{arch:<7} window {r['window']}: {r['local_voxels']:>7} local voxels -> {r['global_voxels']:>7} global, "
                f"{r['matched']:>3} matched {r['new']:>3} new | match {r['match_ms']:6.1f} ms, update "
                f"{r['update_ms']:6.1f} ms, fuse {r['fuse_ms']:6.1f} ms (first pass {r['first_pass_ms']:.0f}){extra}")
    backend.init("cpu")
    return rows
