"""``onlinepg-ti bench keyframe``: what one keyframe costs as the map grows, measured so that drift cancels.

Timing every keyframe of one run, as ``timings.json`` does, cannot tell a slow growth from this VM's
speed drifting during the run (10-50 % between two runs of the same map). So this benchmark maps the scene
once (the mapper alone: no clustering or fusion), keeps the mapper's state just before each *probe*
keyframe, and then replays every probe from its state in turn, ``rounds`` times, in an order that rotates
each round. Each figure is a median over the rounds, and a change in the machine's speed hits every probe
alike.

Each probe keyframe is replayed in two variants:

- *full*: insertion and the 20 iterations on the map as it stood (what the run does);
- *cut*: the same insertion, then the 20 iterations on the map cut to the Gaussians that touch one of the
  keyframe's 6 views (``Rasterizer.touches``). With ``mapping.cull.visible_only`` (default) the optimisation
  is the same one: the other Gaussians get no gradients and are left alone. The benchmark reports whether
  the last loss is bit-identical (it is on cpu and vulkan here; the cut changes no kernel's inputs). So
  *full - cut* is what the rest of the map costs the keyframe: the part of the per-keyframe time that grows
  with the map and not with what the keyframe sees.

On this 2-core VM replays of the same work differ by 6-20 % in one run and up to 123 % in another (the
keyframe section's rounds, four runs on 2026-12-20), more than *full - cut*. So the benchmark
also reports the mapper's own timer of the steps that walk the whole map (``MapperStats.map_wide_s``:
selecting what touches the views, writing it back, pruning), whose difference between the two variants
is that same cost, timed directly.

What a keyframe composites grows with what its views see, so the benchmark also follows each probe's own
view as the map grows (``view_load``): right after each probe keyframe is optimised in the mapping pass, it
renders every probe view so far as the first iteration would (after ``mapping.cull.depth``) and counts the
tile-Gaussian pairs, and how many of them belong to Gaussians lying behind the observed depth at their
centre's pixel (``depth_cull.behind_centre_depth``). A view's load rising while it sees the same images is
the map filling in behind and around what the view sees. It also records, per probe, the first-render load
of each of the 6 views its iterations render (``views_first_pairs``: the keyframe's, then its history's):
the history is drawn from the whole past, so which views are drawn sets much of a keyframe's load. To tell
the draw from the map, it also renders every view the draw could have picked (``pool_first_pairs``: every
earlier keyframe's) and reports the load the 6 views have in expectation over the draw
(``expected_pairs_per_view``) beside the drawn one.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

VARIANTS = ("full", "cut")


@dataclass
class _Probe:
    number: int  # keyframe number (mapped keyframes before it)
    frame: object  # the keyframe's Frame record
    state: Dict[str, np.ndarray]  # the store just before it
    keyframes: list  # the mapper's keyframe views just before it


def _first_render(mapper, view):
    """The map's params, the Gaussians ``view``'s first iteration keeps (those touching it, less those
    ``mapping.cull.depth`` finds behind its depth, as ``GaussianMapper.optimize`` keeps them) and its render
    of them."""
    from ..mapping.depth_cull import behind_observed_depth

    p = mapper.store.params()
    keep = mapper.touching_each([view])[0]
    if mapper.cfg.cull.depth:
        rows = np.nonzero(keep)[0]
        keep[rows[behind_observed_depth(p.take(rows), view.camera, view.depth, mapper.depth_cull)]] = False
    return p, keep, mapper.rasterizer.render(p.take(keep), view.camera)


def first_render_pairs(mapper, view) -> int:
    """The tile-Gaussian pairs of ``view``'s first render on the map as it stands (``view_load``'s pairs)."""
    return int(_first_render(mapper, view)[2].ctx.pairs)


def view_load(mapper, view) -> dict:
    """What ``view`` composites on the mapper's map as it stands, as its first iteration renders it (after
    ``mapping.cull.depth``): Gaussians kept, tile-Gaussian pairs, and the share of both that lies behind the
    observed depth at the Gaussian's centre pixel (``behind_centre_depth``; *hidden_walked*: of those, the
    ones some pixel's compositing still reached, which the occlusion cull keeps for the other 19 iterations),
    and the share whose centre projects off the image (*off_image*: neither test makes a claim for them)."""
    from ..mapping.depth_cull import behind_centre_depth, centre_pixels

    p, keep, out = _first_render(mapper, view)
    hidden = keep & behind_centre_depth(p, view.camera, view.depth, mapper.depth_cull)
    walked = np.zeros(len(p), bool)
    walked[np.nonzero(keep)[0][mapper.rasterizer.walked(out)]] = True
    rest = mapper.rasterizer.render(p.take(keep & ~hidden), view.camera)
    off = keep & ~centre_pixels(p, view.camera)[4]  # touching with its centre off the image: no cull tests it
    inside = mapper.rasterizer.render(p.take(keep & ~off), view.camera)
    return dict(map=len(p), kept=int(keep.sum()), pairs=int(out.ctx.pairs), hidden=int(hidden.sum()),
                hidden_walked=int((hidden & walked).sum()), hidden_pairs=int(out.ctx.pairs - rest.ctx.pairs),
                off_image=int(off.sum()), off_image_pairs=int(out.ctx.pairs - inside.ctx.pairs))


def expected_pairs_per_view(own: int, pool: Sequence[int], k: int) -> float:
    """The mean first-render pairs per view that a keyframe's views have in expectation over the history draw:
    its own view and ``k`` views drawn uniformly without replacement from ``pool`` (each pool view is drawn
    with probability k / len(pool), so the drawn views' expected sum is k x the pool's mean)."""
    if k == 0 or not len(pool):
        return float(own)
    return (own + k * float(np.mean(pool))) / (k + 1)


def probe_numbers(n_keyframes: int, history: int, probes: int) -> List[int]:
    """``probes`` keyframe numbers evenly spaced from the first with a full history to the last."""
    first = min(history, n_keyframes - 1)
    return sorted(set(np.linspace(first, n_keyframes - 1, max(1, probes)).round().astype(int).tolist()))


def _restore(mapper, probe: _Probe) -> None:
    from ..mapping.gaussians import GaussianStore

    mapper.store = GaussianStore.from_state(probe.state)
    mapper.keyframes = list(probe.keyframes)


def _cut_to_views(mapper) -> int:
    """Cut the map to the Gaussians touching the newest keyframe's views and its history; returns how many."""
    seen = mapper.touching(mapper.views_for(len(mapper.keyframes) - 1))
    mapper.store = mapper.store.subset(np.nonzero(seen)[0])
    return int(seen.sum())


def bench_keyframe(scene: str, cfg, archs: Sequence[str] = ("cpu",), probes: int = 5, rounds: int = 3,
                   at: Optional[Sequence[int]] = None, log: Callable[[str], None] = print) -> List[dict]:
    """Per arch and probe keyframe: median insertion and optimisation seconds over ``rounds`` alternated
    replays, on the full map and on the map cut to what the keyframe's views touch (see the module)."""
    from .. import backend
    from ..io.detect import open_sequence
    from ..errors import DataError
    from ..mapping.mapper import GaussianMapper
    from ..raster.rasterizer import RasterConfig

    seq = open_sequence(scene, cfg.input.format, cfg.input.stride, cfg.input.max_frames, cfg.input.intrinsics)
    kf_idx = list(range(0, len(seq), cfg.mapping.keyframe_every))
    if at:
        bad = [k for k in at if not 0 <= k < len(kf_idx)]
        if bad:
            raise DataError(scene, f"has {len(kf_idx)} keyframes; --at {bad} is out of range")
        wanted = sorted(set(int(k) for k in at))
    else:
        wanted = probe_numbers(len(kf_idx), cfg.mapping.history_keyframes, probes)
    rows: List[dict] = []
    for arch in archs:
        backend.init(arch)
        mapper = GaussianMapper(cfg.mapping, cfg.runtime.seed, raster=RasterConfig.from_settings(cfg.raster),
                                max_depth=cfg.grid.max_depth)
        kept: List[_Probe] = []
        loads: Dict[int, List[dict]] = {}  # probe number -> its view's load after each probe so far
        drawn: Dict[int, List[int]] = {}  # probe number -> first-render pairs of its view and its history views
        pool: Dict[int, List[int]] = {}  # probe number -> first-render pairs of every earlier keyframe's view
        t_map = time.perf_counter()
        for i in kf_idx:  # the run's mapping loop, up to the last probe (unreadable or depthless frames skipped)
            if len(mapper.keyframes) > wanted[-1]:
                break
            try:
                f = seq.load(i)
            except DataError as exc:
                log(f"skipping keyframe {seq.refs[i].stem}: {exc}")
                continue
            if not np.any(f.depth > 0):
                log(f"skipping keyframe {f.stem}: no valid depth")
                continue
            k = len(mapper.keyframes)
            if k in wanted:
                kept.append(_Probe(k, f, mapper.store.state_dict(), list(mapper.keyframes)))
            mapper.add_keyframe(f.index, f.stem, f.rgb, f.depth, f.pose, f.intrinsics)
            if k in wanted:  # the first-render load of each view its iterations will render (same draw) ...
                drawn[k] = [first_render_pairs(mapper, v) for v in mapper.views_for(k)]
                # ... and of every view the draw could have picked (the pool of history_for: the past keyframes)
                pool[k] = [first_render_pairs(mapper, v) for v in mapper.keyframes[:k]]
            mapper.optimize()
            if k in wanted:
                for q in kept:
                    loads.setdefault(q.number, []).append(dict(after=k, **view_load(mapper, mapper.keyframes[q.number])))
            if k in wanted or (k + 1) % 10 == 0:  # progress: the mapping pass is most of the benchmark's time
                log(f"{arch}: keyframe {k + 1}/{wanted[-1] + 1} mapped ({len(mapper)} Gaussians, "
                    f"{time.perf_counter() - t_map:.0f} s)")
        missed = [k for k in wanted if k not in {p.number for p in kept}]
        if not kept:
            raise DataError(scene, f"only {len(mapper.keyframes)} keyframes could be mapped: no probe keyframe "
                                   f"({wanted}) was reached")
        if missed:
            log(f"{arch}: probes {missed} not reached (skipped frames left {len(mapper.keyframes)} keyframes)")
        log(f"{arch}: mapped {len(mapper.keyframes)} keyframes in {time.perf_counter() - t_map:.0f} s; "
            f"replaying {len(kept)} probes x {len(VARIANTS)} variants x {rounds} rounds")
        times = {(p.number, v): {"insert_s": [], "optimize_s": [], "map_wide_s": []} for p in kept for v in VARIANTS}
        info: Dict[tuple, dict] = {}
        for r in range(rounds):
            order = kept[r % len(kept):] + kept[:r % len(kept)]
            for p in order:
                for v in (VARIANTS if r % 2 == 0 else VARIANTS[::-1]):
                    _restore(mapper, p)
                    f = p.frame
                    t0 = time.perf_counter()
                    mapper.add_keyframe(f.index, f.stem, f.rgb, f.depth, f.pose, f.intrinsics)
                    t1 = time.perf_counter()
                    before = len(mapper.store)
                    if v == "cut":
                        _cut_to_views(mapper)
                    t2 = time.perf_counter()
                    loss = mapper.optimize()
                    t3 = time.perf_counter()
                    times[(p.number, v)]["insert_s"].append(t1 - t0)
                    times[(p.number, v)]["optimize_s"].append(t3 - t2)
                    s = mapper.stats
                    times[(p.number, v)]["map_wide_s"].append(s.map_wide_s)
                    info.setdefault((p.number, v), dict(map=before, touching=s.touching,
                                                        optimised=s.optimised, renders=s.renders,
                                                        pairs_per_render=s.pairs_per_render, loss=loss))
        for p in kept:
            full, cut = info[(p.number, "full")], info[(p.number, "cut")]
            tf, tc = times[(p.number, "full")], times[(p.number, "cut")]
            row = dict(arch=arch, keyframe=p.number, frame=int(p.frame.index), map_gaussians=full["map"],
                       touching=full["touching"], optimised=full["optimised"], renders=full["renders"],
                       pairs_per_render=full["pairs_per_render"], rounds=rounds,
                       insert_s=float(np.median(tf["insert_s"])),
                       optimize_full_s=float(np.median(tf["optimize_s"])),
                       optimize_cut_s=float(np.median(tc["optimize_s"])),
                       map_wide_full_s=float(np.median(tf["map_wide_s"])),
                       map_wide_cut_s=float(np.median(tc["map_wide_s"])),
                       optimize_full_all_s=tf["optimize_s"], optimize_cut_all_s=tc["optimize_s"],
                       loss_full=full["loss"], loss_cut=cut["loss"],
                       same_loss=bool(full["loss"] == cut["loss"] or (np.isnan(full["loss"]) and np.isnan(cut["loss"]))),
                       view_loads=loads.get(p.number, []), views_first_pairs=drawn.get(p.number, []),
                       pool_first_pairs=pool.get(p.number, []))
            if row["views_first_pairs"]:
                row["drawn_pairs_per_view"] = float(np.mean(row["views_first_pairs"]))
                row["expected_pairs_per_view"] = expected_pairs_per_view(
                    row["views_first_pairs"][0], row["pool_first_pairs"], len(row["views_first_pairs"]) - 1)
            row["map_overhead_s"] = row["optimize_full_s"] - row["optimize_cut_s"]
            row["ns_per_pair"] = row["optimize_cut_s"] / max(row["renders"] * row["pairs_per_render"], 1) * 1e9
            rows.append(row)
        base = [r for r in rows if r["arch"] == arch][0]
        log(KEYFRAME_HEADER)
        for r in rows:
            if r["arch"] == arch:
                r["full_vs_first"] = r["optimize_full_s"] / base["optimize_full_s"]
                log(format_keyframe_row(r))
        log("history draw (first-render pairs per view: the views drawn, and their expectation over the draw):")
        for r in rows:
            if r["arch"] == arch and r.get("views_first_pairs"):
                log(f"  keyframe {r['keyframe']:>3}: drawn {r['drawn_pairs_per_view']:.0f}, expected "
                    f"{r['expected_pairs_per_view']:.0f} (pool of {len(r['pool_first_pairs'])} views)")
        log("view load (pairs of one probe's view as the first iteration renders it; hidden = behind the observed "
            "depth at the centre pixel):")
        for r in rows:
            if r["arch"] == arch and r["view_loads"]:
                log(f"  view {r['keyframe']:>3}: " + ", ".join(
                    f"after {v['after']}: {v['pairs']} ({100 * v['hidden_pairs'] / max(v['pairs'], 1):.0f} % hidden)"
                    for v in r["view_loads"]))
    backend.init("cpu")
    return rows


KEYFRAME_HEADER = (f"{'arch':<7}{'kf':>4}{'map':>9}{'touching':>9}{'stepped':>8}{'pairs/rnd':>10}{'insert s':>9}"
                   f"{'opt full':>9}{'opt cut':>8}{'full-cut':>9}{'wide full':>10}{'wide cut':>9}{'ns/pair':>8}"
                   f"{'x first':>8}  same loss")


def format_keyframe_row(r: dict) -> str:
    return (f"{r['arch']:<7}{r['keyframe']:>4}{r['map_gaussians']:>9}{r['touching']:>9}{r['optimised']:>8}"
            f"{r['pairs_per_render']:>10.0f}{r['insert_s']:>9.3f}{r['optimize_full_s']:>9.2f}{r['optimize_cut_s']:>8.2f}"
            f"{r['map_overhead_s']:>9.2f}{r['map_wide_full_s']:>10.3f}{r['map_wide_cut_s']:>9.3f}"
            f"{r['ns_per_pair']:>8.0f}{r['full_vs_first']:>8.2f}  "
            + ("yes" if r["same_loss"] else f"no ({r['loss_full']:.6g} vs {r['loss_cut']:.6g})"))
