"""``onlinepg-ti bench cluster`` and ``bench fuse``: one window's clustering and local grids, and the
local-to-global fusion, each beside its numpy reference in the same run (medians after one warm-up)."""
from __future__ import annotations

import time
from typing import Callable, List, Sequence

import numpy as np

from .timing import median_ms


def bench_cluster(scene: str, archs: Sequence[str], repeat: int = 5, log: Callable[[str], None] = print) -> List[dict]:
    """One window of the paper's size (the first ``window.size`` keyframes of ``scene``): clustering time by
    step, local grid time (built as the run builds a window that moved), and the overlap kernel against the two numpy references on the same segments."""
    from .. import backend
    from ..config import load_config
    from ..io.detect import open_sequence
    from ..io.priors import PriorsReader
    from ..panoptic.clustering import cluster_window, count_overlaps
    from ..panoptic.grids import build_local_grid
    from ..panoptic.segments import observe_keyframe
    from ..reference.clustering import overlap_reference, overlap_sparse

    cfg = load_config()
    seq = open_sequence(scene, "auto", 1, 0, None)
    pri = PriorsReader(f"{scene}/priors")
    if not pri.exists:
        from ..errors import DataError

        raise DataError(scene, "has no priors/ folder: the clustering benchmark needs masks and features")
    idx = list(range(0, len(seq), cfg.mapping.keyframe_every))[:cfg.window.size]
    rows = []
    for arch in archs:
        backend.init(arch)
        obs = []
        for n, i in enumerate(idx):
            f = seq.load(i)
            obs.append(observe_keyframe(n, f, pri.read(f.stem, *f.depth.shape), cfg.clustering, cfg.grid))
        segs = [s for o in obs for s in o.segments]
        keysets = [s.keys for s in segs]
        inst = cluster_window(obs, cfg.clustering, cfg.grid.voxel_size)
        r = dict(arch=arch, keyframes=len(obs), segments=len(segs), entries=int(sum(len(k) for k in keysets)),
                 instances=inst.n_instances)
        steps = {k: [] for k in ("overlap", "visibility", "graph", "cluster")}
        for _ in range(repeat):
            s = cluster_window(obs, cfg.clustering, cfg.grid.voxel_size).seconds
            for k in steps:
                steps[k].append(s[k])
        r.update({f"{k}_ms": 1000 * float(np.median(v)) for k, v in steps.items()})
        # as a run builds a window that moved: its last ``window.step`` keyframes new to the global map
        once = cfg.fusion.feature_keyframes == "new"
        new, samples = (min(cfg.window.step, len(obs)), cfg.matching.feature_samples) if once else (0, None)
        r["local_grid_ms"] = median_ms(lambda: build_local_grid(obs, inst, cfg.grid.voxel_size, new, samples),
                                        max(1, repeat // 2))
        r["overlap_kernel_ms"] = median_ms(lambda: count_overlaps(segs), repeat)
        r["overlap_numpy_pairwise_ms"] = median_ms(lambda: overlap_reference(keysets), 1)
        r["overlap_numpy_sparse_ms"] = median_ms(lambda: overlap_sparse(keysets), repeat)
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
    from ..io.detect import open_sequence
    from ..io.priors import PriorsReader
    from ..panoptic.local_map import LocalMapStage

    seq = open_sequence(scene, "auto", 1, 0, None)
    pri = PriorsReader(f"{scene}/priors")
    if not pri.exists:
        from ..errors import DataError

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
    from .. import backend
    from ..config import load_config
    from ..panoptic.global_map import GlobalMap
    from ..reference.global_fusion import fuse_features_numpy, update_labels_numpy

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
        from ..panoptic.matching import padded_rows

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
