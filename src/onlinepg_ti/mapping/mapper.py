"""The online 3DGS mapper: keyframes in, an optimised Gaussian map out (paper §4.1 and supplement).

Per new keyframe (stages #1 and #2 of the paper's timing):

1. ``add_keyframe``: render the map at the keyframe's pose, insert Gaussians where it does not explain the
   depth (``insertion.py``), and keep the keyframe's images at the optimisation resolution.
2. ``optimize``: ``iterations`` (20) Adam steps on eq. 2 over the new keyframe and ``history_keyframes`` (5)
   past keyframes. Our reading of the paper's "randomly select 5 historical keyframes and perform 20
   optimization iterations": the 5 are drawn once per new keyframe, uniformly without replacement from all
   earlier keyframes (fewer while fewer exist), from a generator seeded by (run seed, keyframe number) so a
   resumed run draws the same ones; with ``batch = all`` every iteration renders all 6 views, averages their
   losses and takes one Adam step (``batch = one`` cycles one view per iteration). Afterwards Gaussians more
   transparent than ``prune_opacity`` or larger than ``prune_scale`` are removed.
   ``visible_only`` (default): the iterations run on a copy of the Gaussians that touch one of the 6 views
   (``Rasterizer.touches``), written back afterwards, and each view renders only those touching it. The others
   would get zero gradients anyway; this way their stale Adam moments do not move them either (selective
   Adam, as gsplat's), and the per-step work (projection, Adam, the finite-check snapshot) scales with what
   the views see, not with the whole map.
   ``occlusion_cull`` (default, with ``batch = all``): from the first iteration's step on, only the Gaussians
   that some pixel of the 6 views reached in its renders (``Rasterizer.walked``) are stepped, and each view
   renders only the ones it reached itself; the others sit behind surfaces that view saturates on, have
   exactly zero gradients from it, and are left out of it (a Gaussian no view reached is left alone,
   moments included, like the Gaussians outside the views). Views that look through a doorway into rooms
   mapped earlier touch Gaussians behind the walls that no pixel reaches; without this they are composited
   in every iteration. An approximation after the first step: a dropped Gaussian that the next 19 steps
   would uncover in a view stays out of it.
   ``depth_cull`` (default): before the first render, each view leaves out the Gaussians lying wholly behind
   its observed depth (``depth_cull.py``). The occlusion cull cannot drop those while the surface in front is
   not yet opaque, since the compositing walks through it; the sensor's depth says they are hidden anyway.

``add_gap_frame`` (``mapping.insert.every`` > 0; not the paper's schedule): frames between keyframes insert
Gaussians the same way, so surfaces that only they see enter the map; no iteration renders them, and the
keyframes' iterations optimise those Gaussians wherever their views see them. With ``gap_history`` they are
kept as views too and join the pool the history views are drawn from (``history_for``): still 5 history
views per keyframe, now from the earlier keyframes and the frames read before it, so those Gaussians are also
optimised from the views that saw them (and each keyframe is drawn as history less often).

A step whose gradients or result are not finite is undone and counted, so NaN or Inf never enters the map.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np

from ..config import MappingConfig
from ..raster.camera import bin_cull_limit
from .depth_cull import DepthCullConfig, behind_observed_depth
from .free_space import FreeSpaceConfig, in_observed_free_space
from .gaussians import AdamConfig, GaussianStore
from .insertion import InsertionConfig, gaussians_from_depth, hole_fill_depth, unexplained_pixels
from ..raster.rasterizer import Camera, Gradients, RasterConfig, Rasterizer, RenderOutput, l1_rgbd_loss

log = logging.getLogger("onlinepg_ti")


def scaled_camera(cam: Camera, scale: float) -> Camera:
    """The camera of an image resized by ``scale`` with area averaging (pixel centres move by (1 - s) / 2)."""
    if scale == 1.0:
        return cam
    w, h = max(1, round(cam.width * scale)), max(1, round(cam.height * scale))
    sx, sy = w / cam.width, h / cam.height
    return Camera(cam.fx * sx, cam.fy * sy, (cam.cx + 0.5) * sx - 0.5, (cam.cy + 0.5) * sy - 0.5, w, h, cam.pose,
                  cam.near)


def _footprints(n_in: int, n_out: int) -> np.ndarray:
    """Input index bounds [lo, hi) of each output pixel's area footprint when resizing n_in -> n_out pixels."""
    edges = np.arange(n_out + 1) * (n_in / n_out)
    lo = np.floor(edges[:-1] + 1e-9).astype(np.int64)
    hi = np.maximum(np.ceil(edges[1:] - 1e-9).astype(np.int64), lo + 1)
    return np.stack([lo, np.minimum(hi, n_in)], 1)


def footprint_range(depth: np.ndarray, width: int, height: int) -> tuple:
    """Per output pixel of an area resize to (height, width), the smallest and largest input depth its
    footprint covers (separable: over the footprint's columns, then its rows)."""
    d = np.asarray(depth, np.float32)
    out = []
    for reduce in (np.minimum, np.maximum):
        a = d
        for axis, n_out in ((1, width), (0, height)):
            fp = _footprints(a.shape[axis], n_out)
            pad = [(0, 0), (0, 0)]
            pad[axis] = (0, 1)  # reduceat needs every index below the length
            padded = np.pad(a, pad, mode="edge")
            a = reduce.reduceat(padded, fp.ravel(), axis=axis).take(np.arange(0, 2 * n_out, 2), axis=axis)
        out.append(a)
    return out[0], out[1]


def resize_rgbd(rgb: np.ndarray, depth: np.ndarray, width: int, height: int, drop_mixed: bool = False):
    """Area-resize colour (to float [0, 1]) and depth; a low-res depth pixel is valid only if all its inputs are,
    and, with ``drop_mixed``, only if they lie on one surface: no two further apart than max(EDGE_ABS,
    EDGE_REL x the nearer) (``insertion.depth_jumps``' rule). Averaged across a depth edge, a pixel reads a
    depth between the surfaces, where nothing is; the depth loss would pull the edge's Gaussians there."""
    import cv2

    from .insertion import EDGE_ABS, EDGE_REL

    col = rgb.astype(np.float32) / (255.0 if rgb.dtype == np.uint8 else 1.0)
    if (width, height) == (depth.shape[1], depth.shape[0]):
        return col, depth.astype(np.float32)
    col = cv2.resize(col, (width, height), interpolation=cv2.INTER_AREA)
    valid = (depth > 0).astype(np.float32)
    d = cv2.resize(depth.astype(np.float32) * valid, (width, height), interpolation=cv2.INTER_AREA)
    frac = cv2.resize(valid, (width, height), interpolation=cv2.INTER_AREA)
    keep = frac > 0.999
    if drop_mixed:
        lo, hi = footprint_range(depth, width, height)
        keep &= hi - lo <= np.maximum(EDGE_ABS, EDGE_REL * lo)
    d = np.where(keep, d / np.maximum(frac, 1e-6), 0.0).astype(np.float32)
    return col, d


@dataclass
class KeyframeView:
    """A keyframe as the optimiser sees it: images at the optimisation resolution and their camera."""

    index: int  # frame index in the (strided) sequence
    stem: str
    rgb: np.ndarray  # (h, w, 3) float32 in [0, 1]
    depth: np.ndarray  # (h, w) float32 metres, 0 = invalid
    camera: Camera
    full_depth: Optional[np.ndarray] = None  # (H, W) input depth, kept for free_space_prune only
    full_camera: Optional[Camera] = None


@dataclass
class MapperStats:
    """What the mapper did: the last keyframe's figures (timings.json, the benchmarks), then totals over the
    stream (a checkpoint keeps them: ``Mapper.state_dict``)."""

    # the last keyframe's
    history: List[int] = field(default_factory=list)  # its history views (history_for: h < 0 is gap view -h - 1)
    last_loss: float = float("nan")
    touching: int = 0  # Gaussians touching one of its views
    optimised: int = 0  # of those, the ones its iterations after the first optimised (occlusion_cull)
    pairs_per_render: float = 0.0  # mean tile-Gaussian pairs of its renders (their compositing load)
    renders: int = 0  # renders (each with its backward) of its iterations
    behind: int = 0  # Gaussians a view of it left out behind its observed depth (mean over views)
    map_wide_s: float = 0.0  # seconds of its optimize() in the steps that walk the whole map (see optimize)
    # totals over the stream
    inserted: int = 0
    pruned: int = 0
    steps: int = 0
    rejected_steps: int = 0
    free_space_pruned: int = 0  # Gaussians removed because a keyframe's depth sees through them
    gap_frames: int = 0  # frames between keyframes that inserted Gaussians (mapping.insert.every)
    gap_inserted: int = 0  # Gaussians they inserted (also counted in ``inserted``)


_PARAMS = ("means", "log_scales", "quats", "opacity_logits", "colors")


def _accumulate(total: Optional[Gradients], g: Gradients, w: float, rows: Optional[np.ndarray] = None,
                n: int = 0) -> Gradients:
    """total += w * g, where g holds the Gaussians ``rows`` (distinct) of a store of ``n`` (all if None).

    The total is kept packed (``Gradients.packed``), so a view's rows are added in two scatters of whole
    rows (``kernels/scatter.py``) instead of a gather, add and scatter per field."""
    if g.packed is None:
        raise ValueError("_accumulate needs the packed gradients Rasterizer.backward returns")
    if total is None:
        if rows is None:
            return Gradients.from_packed(*(a * np.float32(w) for a in g.packed))
        total = Gradients.from_packed(*(np.zeros((n, a.shape[1]), np.float32) for a in g.packed))
    if rows is None:
        for t, a in zip(total.packed, g.packed):
            t += a * np.float32(w)
    elif len(rows):
        from onlinepg_ti.kernels.scatter import scatter_add_rows_kernel

        r = np.ascontiguousarray(rows, np.int32)
        for t, a in zip(total.packed, g.packed):
            scatter_add_rows_kernel(np.ascontiguousarray(a), r, float(w), t)
    return total


def _take(g: Gradients, idx: np.ndarray) -> Gradients:
    """The rows ``idx`` of a total built by ``_accumulate`` (always packed)."""
    return Gradients.from_packed(*(a[idx] for a in g.packed))


def _finite(g: Gradients) -> bool:
    return all(np.isfinite(getattr(g, k)).all() for k in _PARAMS)


class GaussianMapper:
    """Owns the Gaussian store, the rasterizer and the keyframes seen so far."""

    def __init__(self, cfg: MappingConfig, seed: int = 0, raster: Optional[RasterConfig] = None,
                 max_depth: float = 6.0):
        from .. import backend
        from ..config import resolve_render_scale

        # "auto" becomes the running arch's scale here, so every view below reads a number
        self.cfg = dataclasses.replace(cfg, render_scale=resolve_render_scale(cfg.render_scale, backend.current()))
        self.seed = int(seed)
        self.store = GaussianStore()
        self.rasterizer = Rasterizer(raster or RasterConfig())
        self.adam = AdamConfig.from_mapping(cfg)
        self.insertion = InsertionConfig(cfg.insert.stride, cfg.insert.silhouette, cfg.insert.depth_error, max_depth)
        self.depth_cull = DepthCullConfig(cfg.cull.depth_margin, cfg.cull.depth_margin_rel, cfg.cull.depth_window,
                                          max_window=cfg.cull.depth_max_window)
        self.free_space = FreeSpaceConfig(cfg.cull.depth_margin, cfg.cull.depth_margin_rel)
        self.keyframes: List[KeyframeView] = []
        # gap_history: the views of the frames between keyframes, and how many keyframes there were when each
        # was read (it may be drawn as history from the next keyframe on)
        self.gap_views: List[KeyframeView] = []
        self.gap_after: List[int] = []
        self.gap_read: List[int] = []  # frame indices of every frame between keyframes that add_gap_frame read
        self.stats = MapperStats()
        self._pairs, self._renders = 0, 0  # tile-Gaussian pairs rendered and renders, this keyframe's iterations

    def __len__(self) -> int:
        return len(self.store)

    # -- stage 1 -------------------------------------------------------------------------------------------
    def add_keyframe(self, index: int, stem: str, rgb: np.ndarray, depth: np.ndarray, pose: np.ndarray,
                     intrinsics, masks: Optional[np.ndarray] = None) -> int:
        """Insert Gaussians for what the map misses in this keyframe and remember it; returns how many."""
        kv = self.view(index, stem, rgb, depth, pose, intrinsics)
        n = self._insert_unexplained(rgb, depth, pose, intrinsics, kv.camera, masks, len(self.keyframes))
        self.keyframes.append(kv)
        return n

    def add_gap_frame(self, rgb: np.ndarray, depth: np.ndarray, pose: np.ndarray, intrinsics, index: int = -1,
                      stem: str = "") -> int:
        """``mapping.insert.every``: insert Gaussians for what the map misses in a frame between keyframes,
        as a keyframe would, tagged keyframe -1, mask -1 (no 2D mask: no 3D segment claims them). Keeps no view
        of it unless ``gap_history`` (then it may be drawn as history, ``history_for``). Returns how many."""
        cam = scaled_camera(Camera.from_intrinsics(pose, intrinsics), self.cfg.render_scale)
        n = self._insert_unexplained(rgb, depth, pose, intrinsics, cam, None, -1)
        if self.cfg.gap_history:
            self.gap_views.append(self.gap_view(index, stem, rgb, depth, pose, intrinsics))
            self.gap_after.append(len(self.keyframes))
        self.gap_read.append(int(index))
        self.stats.gap_frames += 1
        self.stats.gap_inserted += n
        return n

    def _insert_unexplained(self, rgb: np.ndarray, depth: np.ndarray, pose: np.ndarray, intrinsics, cam: Camera,
                            masks: Optional[np.ndarray], tag: int) -> int:
        """Render the map at ``cam`` (the optimisation resolution), append Gaussians for the full-resolution
        depth pixels it does not explain (``insertion.py``) with keyframe tag ``tag``; returns how many."""
        import cv2

        full = Camera.from_intrinsics(pose, intrinsics)
        rendered = None
        if len(self.store):
            out = self.rasterizer.render(self.store.params(), cam)
            if cam.width != full.width or cam.height != full.height:
                size = (full.width, full.height)
                up = lambda a: cv2.resize(a, size, interpolation=cv2.INTER_NEAREST)
                out = RenderOutput(out.color, up(out.depth), up(out.alpha))
            rendered = out
        where = unexplained_pixels(depth, rendered, self.insertion)
        if self.cfg.insert.fill_holes:  # a backdrop where the image shows what the depth missed (insertion.py)
            filled = hole_fill_depth(depth, self.insertion.max_depth)
            holes = ~(depth > 0) & (filled > 0)
            if rendered is not None:
                holes &= rendered.alpha < self.insertion.silhouette
            where, depth = where | holes, np.where(holes, filled, depth)
        params, mask_id = gaussians_from_depth(rgb, depth, full.pose, full.fx, full.fy, full.cx, full.cy, where,
                                               self.cfg.insert.stride, masks, edge_aware=self.cfg.insert.edge_aware,
                                               shape=self.cfg.insert.shape,
                                               stretch_clearance=self.cfg.insert.stretch_clearance,
                                               depth_at=self.cfg.insert.depth)
        self.store.append(params, keyframe=tag, mask_id=mask_id)
        self.stats.inserted += len(params)
        return len(params)

    # -- stage 2 -------------------------------------------------------------------------------------------
    def history_for(self, kf_number: int) -> List[int]:
        """The past views optimised with keyframe ``kf_number`` (drawn once, reproducibly; see module): keyframe
        numbers, and with ``gap_history`` gap view j as -(j + 1). The pool is the ``kf_number`` earlier
        keyframes followed by the gap views read before this keyframe; without gap views the draw is the
        paper's, identical to drawing from the keyframes alone."""
        n_gap = int(np.searchsorted(self.gap_after, kf_number, side="right"))
        pool = kf_number + n_gap
        k = min(self.cfg.history_keyframes, pool)
        if k == 0:
            return []
        rng = np.random.default_rng([self.seed, kf_number])
        drawn = sorted(int(i) for i in rng.choice(pool, k, replace=False))
        return [i if i < kf_number else -(i - kf_number + 1) for i in drawn]

    def history_view(self, h: int) -> KeyframeView:
        """The view of history entry ``h`` (``history_for``)."""
        return self.keyframes[h] if h >= 0 else self.gap_views[-h - 1]

    def views_for(self, kf_number: int) -> List[KeyframeView]:
        """Keyframe ``kf_number`` and its history views: the views its iterations render (sets
        ``stats.history``)."""
        hist = self.history_for(kf_number)
        self.stats.history = hist
        return [self.keyframes[kf_number]] + [self.history_view(h) for h in hist]

    def touching_each(self, views: List[KeyframeView]) -> List[np.ndarray]:
        """Per view, which Gaussians of the store cover a tile of it (``Rasterizer.touches``)."""
        p = self.store.params()
        return [self.rasterizer.touches(p, v.camera) for v in views]

    def touching(self, views: List[KeyframeView]) -> np.ndarray:
        """Which Gaussians of the store cover a tile of one of ``views``."""
        seen = np.zeros(len(self.store), bool)
        for t in self.touching_each(views):
            seen |= t
        return seen

    def _cull_limit(self, store: GaussianStore) -> Optional[np.ndarray]:
        """``bin_cull_limit`` of ``store``'s opacities (None when the rasterizer does not cull by ellipse):
        ``optimize`` takes it once per iteration, for all the iteration's views, which share one Adam step."""
        if self.rasterizer.config.bin_cull != "ellipse":
            return None
        return bin_cull_limit(store.params().opacity_logits)

    def view_loss(self, view: KeyframeView, weight: float, total: Optional[Gradients],
                  store: Optional[GaussianStore] = None, rows: Optional[np.ndarray] = None, want_reached: bool = False,
                  limit: Optional[np.ndarray] = None):
        """Eq. 2 on one view; its gradients, x ``weight``, added to ``total``. ``rows`` (indices into the
        store), when given, renders only those Gaussians (the others get no gradient). ``limit``: the store's
        ``_cull_limit`` if the caller has it (else the render computes it). Returns the loss, the total and, if
        ``want_reached``, the Gaussians (store indices) the render reached (``Rasterizer.walked``)."""
        store = self.store if store is None else store
        params = store.params()
        if rows is not None:
            params = params.take(rows)
            limit = None if limit is None else np.take(limit, rows)
        out = self.rasterizer.render(params, view.camera, median=self.cfg.depth.render == "median", cull_limit=limit)
        self._pairs += out.ctx.pairs
        self._renders += 1
        reached = None
        if want_reached:
            w = self.rasterizer.walked(out)
            reached = np.nonzero(w)[0] if rows is None else rows[w]
        loss, *image_grads = l1_rgbd_loss(out, view.rgb, view.depth, self.cfg.alpha, self.cfg.depth.render,
                                          self.cfg.depth.alpha_floor)
        g = self.rasterizer.backward(out, *image_grads)
        return loss, _accumulate(total, g, weight, rows, len(store)), reached

    def optimize(self) -> float:
        """Optimise the newest keyframe with its history (eq. 2, Adam); returns the last iteration's loss.

        ``stats.map_wide_s`` times the steps whose work grows with the whole map rather than with what the
        views see: selecting the Gaussians that touch the views, writing them back, pruning."""
        self.stats.map_wide_s = 0.0
        if not self.keyframes or not len(self.store):
            return float("nan")
        t_select = time.perf_counter()
        newest = len(self.keyframes) - 1
        views = self.views_for(newest)
        store, idx = self.store, None
        rows: List[Optional[np.ndarray]] = [None] * len(views)  # per view, the Gaussians it renders (None: all)
        if self.cfg.cull.visible_only and self.cfg.iterations > 0:
            each = self.touching_each(views)
            seen = np.logical_or.reduce(each)
            if not seen.all():
                idx = np.nonzero(seen)[0]
                store = self.store.subset(idx)
                each = [t[idx] for t in each]
            # each view renders only what touches it: the others fall in none of its bins, so leaving them
            # out changes no pixel and no gradient (bit for bit: the depth order keeps index order on ties)
            rows = [None if t.all() else np.nonzero(t)[0] for t in each]
        map_wide = time.perf_counter() - t_select
        self.stats.optimised = self.stats.touching = len(store)
        self._pairs, self._renders = 0, 0
        loss = float("nan")
        cull = self.cfg.cull.occlusion and self.cfg.batch == "all" and self.cfg.iterations > 1
        outer, inner_idx = store, None
        self.stats.behind = 0
        if self.cfg.cull.depth and len(store):
            sp = store.params()
            behind = []
            for j, v in enumerate(views):  # tested among the Gaussians the view renders
                r = rows[j]
                b = behind_observed_depth(sp if r is None else sp.take(r), v.camera, v.depth, self.depth_cull)
                behind.append(int(b.sum()))
                if b.any():
                    rows[j] = np.nonzero(~b)[0] if r is None else r[~b]
            self.stats.behind = int(np.mean(behind))
        for it in range(self.cfg.iterations if len(store) else 0):
            batch = range(len(views)) if self.cfg.batch == "all" else [it % len(views)]
            total, loss, reached = None, 0.0, []
            limit = self._cull_limit(store)  # the opacities stay as they are until this iteration's step
            for j in batch:
                lv, total, r = self.view_loss(views[j], 1.0 / len(batch), total, store, rows[j], cull and it == 0,
                                              limit)
                reached.append(r)
                loss += lv / len(batch)
            if cull and it == 0:
                walked = np.zeros(len(store), bool)
                for r in reached:
                    walked[r] = True
                if walked.any():
                    if not walked.all():
                        # the others' gradients are exactly zero: step only the reached ones, from here on
                        inner_idx = np.nonzero(walked)[0]
                        store = outer.subset(inner_idx)
                        total = _take(total, inner_idx)
                        self.stats.optimised = len(store)
                    # each view renders only what it reached itself (positions in the stepped store)
                    pos = np.cumsum(walked) - 1
                    rows = [None if len(r) == len(store) else pos[r] for r in reached]
            self._safe_step(total, loss, store)
        if inner_idx is not None:
            outer.assign(inner_idx, store)
        t_back = time.perf_counter()
        if idx is not None:
            self.store.assign(idx, outer)
        self.stats.pairs_per_render = self._pairs / max(self._renders, 1)
        self.stats.renders = self._renders
        # a gap view owns no Gaussians of its own (they all carry tag -1): it prunes only under "batch"
        self.prune(list(zip([newest] + [h if h >= 0 else None for h in self.stats.history], views)))
        self.stats.map_wide_s = map_wide + time.perf_counter() - t_back
        self.stats.last_loss = loss
        return loss

    def _safe_step(self, grads: Gradients, loss: float, store: Optional[GaussianStore] = None) -> bool:
        store = self.store if store is None else store
        if not (np.isfinite(loss) and _finite(grads)):
            self.stats.rejected_steps += 1
            log.warning("optimisation step rejected: non-finite loss or gradients (keyframe %d)",
                        len(self.keyframes) - 1)
            return False
        snap = store.snapshot()
        store.step(grads, self.adam)
        if not store.finite():
            store.restore(snap)
            self.stats.rejected_steps += 1
            log.warning("optimisation step undone: it made parameters non-finite (keyframe %d)",
                        len(self.keyframes) - 1)
            return False
        self.stats.steps += 1
        return True

    def prune(self, views: Optional[List[Tuple[Optional[int], KeyframeView]]] = None) -> int:
        """Remove the Gaussians more transparent than ``prune_opacity`` or larger than ``prune_scale`` and, with
        ``free_space_prune``, those the full-resolution depth of ``views`` ((keyframe number or None, view)
        pairs) sees through (``free_space.py``): ``own``, in the keyframe that inserted them (a view with None
        owns none); ``batch``, in any of them. Returns how many."""
        p = self.store.params()
        opacity = 1.0 / (1.0 + np.exp(-p.opacity_logits.astype(np.float64)))
        big = np.exp(p.log_scales.max(axis=1)) > self.cfg.prune.scale
        keep = (opacity >= self.cfg.prune.opacity) & ~big
        if self.cfg.prune.free_space != "none" and views:
            free = np.zeros(len(keep), bool)
            source = self.store.tag("keyframe")
            for number, v in views:
                if v.full_depth is None or (number is None and self.cfg.prune.free_space != "batch"):
                    continue
                test = np.ones(len(keep), bool) if self.cfg.prune.free_space == "batch" else source == number
                if test.any():
                    sub = np.nonzero(test)[0]
                    free[sub[in_observed_free_space(p.take(sub), v.full_camera, v.full_depth, self.free_space)]] = True
            self.stats.free_space_pruned += int((free & keep).sum())
            keep &= ~free
        removed = self.store.prune(keep) if not keep.all() else 0
        self.stats.pruned += removed
        return removed

    # -- use -----------------------------------------------------------------------------------------------
    def render(self, cam: Camera, median: bool = True) -> RenderOutput:
        """The map at ``cam``, with its median and surface depths unless ``median`` is False (the readings of
        ``mapping.depth.eval``)."""
        band = (self.cfg.depth.surface_band, self.cfg.depth.surface_band_rel) if median else None
        return self.rasterizer.render(self.store.params(), cam, median=median, surface=band)

    def state_dict(self) -> Dict[str, np.ndarray]:
        d = {f"store/{k}": v for k, v in self.store.state_dict().items()}
        d["kf/index"] = np.array([k.index for k in self.keyframes], np.int64)
        d["kf/stem"] = np.array([k.stem for k in self.keyframes], dtype=str)
        s = self.stats
        d["stats"] = np.array([s.inserted, s.pruned, s.steps, s.rejected_steps], np.int64)
        d["stats/free_space_pruned"] = np.array(s.free_space_pruned, np.int64)
        d["stats/gap"] = np.array([s.gap_frames, s.gap_inserted], np.int64)
        d["gap/index"] = np.array([v.index for v in self.gap_views], np.int64)
        d["gap/stem"] = np.array([v.stem for v in self.gap_views], dtype=str)
        d["gap/after"] = np.array(self.gap_after, np.int64)
        d["gap/read"] = np.array(self.gap_read, np.int64)
        return d

    def load_state(self, d: Dict[str, np.ndarray], keyframes: List[KeyframeView],
                   gap_views: Optional[List[KeyframeView]] = None) -> None:
        """Restore a ``state_dict``; ``keyframes`` (and ``gap_views``, ``gap_history``) are the views re-read
        from the dataset, in order (``d["kf/index"]``, ``d["gap/index"]``)."""
        self.store = GaussianStore.from_state({k[6:]: v for k, v in d.items() if k.startswith("store/")})
        self.keyframes = list(keyframes)
        self.gap_views = list(gap_views or [])
        self.gap_after = [int(x) for x in d.get("gap/after", [])]
        self.gap_read = [int(x) for x in d.get("gap/read", [])]
        if len(self.gap_after) != len(self.gap_views):
            raise ValueError(f"the state lists {len(self.gap_after)} gap views, {len(self.gap_views)} given")
        self.stats.inserted, self.stats.pruned, self.stats.steps, self.stats.rejected_steps = (int(x) for x in d["stats"])
        self.stats.free_space_pruned = int(d["stats/free_space_pruned"]) if "stats/free_space_pruned" in d else 0
        self.stats.gap_frames, self.stats.gap_inserted = (int(x) for x in d.get("stats/gap", (0, 0)))

    def gap_view(self, index: int, stem: str, rgb: np.ndarray, depth: np.ndarray, pose: np.ndarray,
                 intrinsics) -> KeyframeView:
        """A frame between keyframes as ``gap_history`` keeps it: as a keyframe's view, but without the
        full-resolution depth unless ``free_space_prune = batch`` (under ``own`` it prunes nothing, owning no
        Gaussians, and a 640x480 depth per kept frame adds up over a long stream)."""
        return self.view(index, stem, rgb, depth, pose, intrinsics, keep_full=self.cfg.prune.free_space == "batch")

    def view(self, index: int, stem: str, rgb: np.ndarray, depth: np.ndarray, pose: np.ndarray,
             intrinsics, keep_full: bool = True) -> KeyframeView:
        """A keyframe view as ``add_keyframe`` keeps it (used to rebuild the keyframes on resume); the
        full-resolution depth only with ``free_space_prune`` and ``keep_full``."""
        full = Camera.from_intrinsics(pose, intrinsics)
        cam = scaled_camera(full, self.cfg.render_scale)
        col, d = resize_rgbd(rgb, depth, cam.width, cam.height, self.cfg.drop_mixed_depth)
        if self.cfg.prune.free_space == "none" or not keep_full:
            return KeyframeView(index, stem, col, d, cam)
        return KeyframeView(index, stem, col, d, cam, np.asarray(depth, np.float32), full)
