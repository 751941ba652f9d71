"""The thin Python side of the Gaussian splat rasterizer: owns the scratch buffers, calls the kernels.

    out = rasterizer.render(gaussians, camera)                 # colour, depth, alpha, median (+ features)
    loss, *image_grads = l1_rgbd_loss(out, rgb, depth, 0.9)    # eq. 2 and its image gradients
    grads = rasterizer.backward(out, *image_grads)             # per-parameter gradients

Stages, one kernel module each (``onlinepg_ti.kernels``): project -> binning (count, prefix sum on the host,
fill, per-tile depth sort) -> raster_forward; backward: raster_backward -> project_backward. The float64
oracle of every stage is ``onlinepg_ti.reference.raster``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Optional, Tuple

import numpy as np

from ..errors import ConfigError
from ..kernels.constants import BIN, BIN_CULLS, SPLAT_DEPTHS, SURFACE_BAND, SURFACE_BAND_REL
from .camera import Camera, bin_cull_limit

__all__ = ["Camera", "RasterConfig", "GaussianParams", "RenderOutput", "Gradients", "Rasterizer", "l1_rgbd_loss",
           "loss_and_backward"]


@dataclass
class RasterConfig:
    """Rasterizer settings; the published constants (alpha limits, eps2d, tiles) are fixed in kernels/constants.py."""

    near: float = 0.01
    background: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    # backward schedule: "rows" (one thread per bin, each bin row's pixels as vector lanes, branch-free, no
    # atomics: CPUs), "tiles" (one thread per bin, pixel by pixel: the scalar form of rows, kept as its
    # cross-check), "pixels" (one thread per pixel, float atomics: GPUs, which want more threads than
    # bins), or "auto" (rows on cpu, pixels elsewhere). All run on every arch; same gradients up to
    # summation order.
    schedule: str = "auto"
    # binning: "ordered" (a stable depth argsort + one serial pass: CPUs), "heap" (parallel counting and a
    # heap sort per bin: every backend), or "auto" (ordered on cpu, heap elsewhere). Identical lists.
    sort: str = "auto"
    # forward schedule: "rows" (one thread per pixel row of a bin, its pixels as vector lanes, branch-free:
    # CPUs), "pixels" (one thread per pixel: GPUs), or "auto" (rows on cpu, pixels elsewhere). Same images
    # up to float rounding (a pixel on a threshold may take or skip a slot: docs/rasterizer.md).
    forward: str = "auto"
    # the depth a Gaussian gives the pixels it covers: "centre" (its centre's camera z everywhere: graphdeco,
    # SplaTAM) or "affine" (E[z | pixel] = z + g . (pixel - mean2d) under the EWA linearisation, g its depth
    # slope: reference.raster.depth_slope), so a flat splat on a tilted surface reads that surface's depth
    # across its footprint instead of its centre's. Unlike the schedules, it changes the images.
    splat_depth: str = "centre"
    # which bins of its rectangle a Gaussian is listed in: "ellipse" (only the bins its alpha >= 1/255 ellipse
    # can reach, reference.raster.bins_meeting_ellipse) or "box" (every bin the box around that ellipse
    # overlaps; the earlier default). The same pixels composite the same slots, so the images are
    # the same; "ellipse" drops list entries that add nothing (about 30 % of them on a mapped room), so
    # compositing walks shorter lists. Gradients differ by summation order only.
    bin_cull: str = "ellipse"

    def __post_init__(self):
        if self.splat_depth not in SPLAT_DEPTHS:
            raise ValueError(f"RasterConfig.splat_depth must be one of {SPLAT_DEPTHS}, got {self.splat_depth!r}")
        if self.bin_cull not in BIN_CULLS:
            raise ValueError(f"RasterConfig.bin_cull must be one of {BIN_CULLS}, got {self.bin_cull!r}")

    @property
    def affine(self) -> bool:
        return self.splat_depth == "affine"

    def _resolve(self, field: str, choices: Tuple[str, ...]) -> str:
        """``field``'s value, with "auto" meaning choices[0] on the cpu arch and choices[1] elsewhere."""
        from onlinepg_ti import backend

        value = getattr(self, field)
        if value == "auto":
            return choices[0] if (backend.current() or "cpu") == "cpu" else choices[1]
        if value not in choices:
            raise ValueError(f"RasterConfig.{field} must be auto, {', '.join(choices[:-1])} or {choices[-1]}, "
                             f"got {value!r}")
        return value

    @staticmethod
    def from_settings(settings) -> "RasterConfig":
        """From the run config's ``raster`` section (``config.RasterSettings``); a sort the running arch cannot
        do is a ConfigError here, before a run has done any work."""
        config = RasterConfig(near=settings.near, forward=settings.forward, schedule=settings.backward,
                              sort=settings.sort, splat_depth=settings.splat_depth, bin_cull=settings.bin_cull)
        config.resolved_sort()
        return config

    def resolved_forward(self) -> str:
        return self._resolve("forward", ("rows", "pixels"))

    def resolved_sort(self) -> str:
        from onlinepg_ti import backend

        sort = self._resolve("sort", ("ordered", "heap"))
        if sort == "ordered" and backend.current() == "vulkan":
            # seen on lavapipe with Taichi 1.7.4: tile lists with missing entries and garbage indices
            raise ConfigError("raster.sort=ordered is for CPUs: on Vulkan the integer atomics of its bin count "
                              "(inside loops with data-dependent bounds) lose increments and the tile lists come "
                              "out wrong; use sort=heap or auto")
        return sort

    def resolved_schedule(self) -> str:
        return self._resolve("schedule", ("rows", "pixels", "tiles"))


@dataclass
class GaussianParams:
    """Raw Gaussian parameters (float32): activations are applied inside the kernels."""

    means: np.ndarray  # (N, 3) world
    log_scales: np.ndarray  # (N, 3)
    quats: np.ndarray  # (N, 4) w x y z, any norm
    opacity_logits: np.ndarray  # (N,)
    colors: np.ndarray  # (N, 3) linear RGB

    def __len__(self) -> int:
        return len(self.means)

    def take(self, rows: np.ndarray) -> "GaussianParams":
        """Copies of the Gaussians ``rows`` (indices, or a bool mask over all of them); np.take, about 4x faster
        than fancy indexing here."""
        rows = np.nonzero(rows)[0] if rows.dtype == bool else rows
        fields = (self.means, self.log_scales, self.quats, self.opacity_logits, self.colors)
        return GaussianParams(*(np.take(a, rows, axis=0) for a in fields))

    @staticmethod
    def cast(means, log_scales, quats, opacity_logits, colors) -> "GaussianParams":
        f = lambda a: np.ascontiguousarray(a, dtype=np.float32)
        return GaussianParams(f(means), f(log_scales), f(quats), f(opacity_logits), f(colors))


class TileBins(NamedTuple):
    """A render's Gaussian lists per BIN x BIN-pixel bin (``bin_gaussians``; kernels/binning.py): bin b lists
    ``gauss_ids[tile_start[b]:tile_start[b] + tile_count[b]]``, nearest first, one slot per (bin, Gaussian)
    pair; for the backward, ``pair_slot`` (each pair's slot, pairs grouped by Gaussian) and ``offset_end``
    (inclusive prefix sum of the pairs per Gaussian)."""

    tile_start: np.ndarray
    tile_count: np.ndarray
    gauss_ids: np.ndarray
    pairs: int
    pair_slot: np.ndarray
    offset_end: np.ndarray


@dataclass
class RenderContext:
    """What a render keeps for its backward, its surface depth and its callers' counts: the Gaussians and
    camera, their projection (``w2c``, ``conic``, ``radius``), the bins and the packed per-slot rows the
    compositing read, its final transmittance ``T``, each pixel's last slot, and the median's slot."""

    g: "GaussianParams"
    cam: Camera
    w2c: np.ndarray
    conic: np.ndarray
    radius: np.ndarray
    packed: np.ndarray
    bins: TileBins
    tiles_x: int
    tiles_y: int
    T: np.ndarray
    last: np.ndarray
    median_slot: np.ndarray

    @property
    def pairs(self) -> int:
        """(bin, Gaussian) pairs the render listed and composited."""
        return self.bins.pairs


@dataclass
class RenderOutput:
    color: np.ndarray  # (H, W, 3)
    depth: np.ndarray  # (H, W) expected depth sum w_i z_i
    alpha: np.ndarray  # (H, W) 1 - final T
    features: Optional[np.ndarray] = None  # (H, W, F)
    median: Optional[np.ndarray] = None  # (H, W) depth of the Gaussian taking T across MEDIAN_T; 0 = none
    surface: Optional[np.ndarray] = None  # (H, W) Rasterizer.surface_depth, where asked for; 0 = no median
    ctx: Optional[RenderContext] = field(default=None, repr=False)  # saved for backward (Rasterizer.render)


@dataclass
class Gradients:
    means: np.ndarray
    log_scales: np.ndarray
    quats: np.ndarray
    opacity_logits: np.ndarray
    colors: np.ndarray
    mean2d: np.ndarray  # screen-space, for densification heuristics
    # the (N, NGEO) and (N, NGRAD) arrays the fields above are column views of, when they are (``packed``)
    packed: Optional[Tuple[np.ndarray, np.ndarray]] = field(default=None, repr=False)

    @staticmethod
    def from_packed(g_geo: np.ndarray, g_screen: np.ndarray) -> "Gradients":
        """Fields as views of the projection backward's (N, NGEO) geometry gradients (mean 0:3, log-scale 3:6,
        quaternion 6:10) and the compositing's (N, NGRAD) screen gradients (mean2d 0:2, conic 2:5, logit 5,
        colour 6:9, z 9), which it keeps as ``packed`` (for a scatter-add of whole rows)."""
        return Gradients(g_geo[:, 0:3], g_geo[:, 3:6], g_geo[:, 6:10], g_screen[:, 5], g_screen[:, 6:9],
                         g_screen[:, 0:2], (g_geo, g_screen))


def _w2c(cam: Camera) -> np.ndarray:
    R, t = cam.world_to_camera()
    return np.ascontiguousarray(np.concatenate([R, t[:, None]], 1), dtype=np.float32)


def depth_order(depth: np.ndarray, vis: np.ndarray) -> np.ndarray:
    """The Gaussians ``vis`` (ascending indices) front to back: a stable argsort of ``depth[vis]`` (ties keep index
    order), as int32. For positive float32 depths it sorts one 64-bit key per Gaussian, the depth's bits over the
    index (positive floats order as their bit patterns; the keys are distinct, so any sort is stable), which
    numpy's SIMD sort does about 3x faster than the argsort it replaces; anything else takes the argsort."""
    d = depth[vis]
    if d.dtype == np.float32 and len(d) and bool(np.all(d > 0)) and int(vis[-1]) < 2**31:
        key = d.view(np.uint32).astype(np.uint64)
        key <<= np.uint64(32)
        key |= vis.astype(np.uint64)
        key.sort()
        return key.astype(np.uint32).view(np.int32)  # the low 32 bits: the index
    return vis[np.argsort(d, kind="stable")].astype(np.int32)


def bin_gaussians(rect: np.ndarray, depth: np.ndarray, n: int, tiles_x: int, tiles_y: int, sort: str = "heap",
                  ellipse: Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]] = None):
    """Per-tile lists of Gaussian indices sorted by depth (see kernels/binning.py for the scheme).

    Returns the ``TileBins`` (its docstring says what each array holds). With ``ellipse`` = (mean2d, conic, lim)
    (``RasterConfig.bin_cull = "ellipse"``), a Gaussian gets only the bins of its rectangle where
    ``bin_meets_ellipse``: the bins the others would list hold no pixel it reaches with alpha >= 1/255.
    """
    from onlinepg_ti.kernels.binning import (bin_cull_kernel, fill_kernel, finish_kernel, pair_count_kernel,
                                             pair_tiles_kernel, sort_tiles_kernel, tile_count_kernel)

    n_tiles = tiles_x * tiles_y
    tile_count = np.zeros(n_tiles, np.int32)
    tile_start = np.zeros(n_tiles, np.int32)
    empty = TileBins(tile_start, tile_count, np.zeros(1, np.int32), 0, np.zeros(1, np.int32),
                     np.zeros(max(n, 1), np.int32))
    if n == 0:
        return empty
    per_gauss = np.empty(n, np.int32)
    pair_count_kernel(rect, n, per_gauss)
    cull = ellipse is not None
    box_end, keep = np.zeros(1, np.int32), np.zeros(1, np.int32)  # read only with the cull
    if cull:
        box_end = np.cumsum(per_gauss, dtype=np.int64)
        if box_end[-1] >= 2**31:
            raise OverflowError(f"{int(box_end[-1])} tile-Gaussian pairs exceed int32 indexing")
        box_end = box_end.astype(np.int32)
        keep = np.empty(max(int(box_end[-1]), 1), np.int32)
        bin_cull_kernel(rect, n, *ellipse, box_end, keep, per_gauss)
    ell = (box_end, keep)
    offset_end = np.cumsum(per_gauss, dtype=np.int64)
    pairs = int(offset_end[-1])
    if pairs == 0:
        return empty
    if pairs >= 2**31:
        raise OverflowError(f"{pairs} tile-Gaussian pairs exceed int32 indexing")
    offset_end = offset_end.astype(np.int32)
    if sort == "ordered":
        from onlinepg_ti.kernels.binning import bin_count_kernel, fill_ordered_kernel

        bin_count_kernel(rect, n, tiles_x, tile_count, cull, *ell)
        tile_start[1:] = np.cumsum(tile_count)[:-1]
        order = depth_order(depth, np.nonzero(per_gauss)[0])
        gauss_ids = np.empty(pairs, np.int32)
        pair_slot = np.empty(pairs, np.int32)
        fill_ordered_kernel(order, len(order), rect, tiles_x, offset_end, tile_start.copy(), gauss_ids, pair_slot,
                            cull, *ell)
        return TileBins(tile_start, tile_count, gauss_ids, pairs, pair_slot, offset_end)
    pair_gauss = np.empty(pairs, np.int32)
    pair_tile = np.empty(pairs, np.int32)
    pair_tiles_kernel(rect, n, tiles_x, offset_end, pair_gauss, pair_tile, cull, *ell)
    tile_count_kernel(pairs, pair_tile, tile_count)
    tile_start[1:] = np.cumsum(tile_count)[:-1]
    gauss_ids = np.empty(pairs, np.int32)
    keys = np.empty(pairs, np.float32)
    fill_kernel(pairs, pair_gauss, pair_tile, depth, tile_start, np.zeros(n_tiles, np.int32), gauss_ids, keys)
    sort_tiles_kernel(tile_start, tile_count, gauss_ids, keys)
    pair_slot = np.empty(pairs, np.int32)
    finish_kernel(pairs, pair_gauss, gauss_ids, pair_slot)
    return TileBins(tile_start, tile_count, gauss_ids, pairs, pair_slot, offset_end)


class Rasterizer:
    """Renders and differentiates on the Taichi arch chosen by ``onlinepg_ti.backend.init``."""

    def __init__(self, config: Optional[RasterConfig] = None):
        self.config = config or RasterConfig()

    def _project(self, g: GaussianParams, cam: Camera, w2c: np.ndarray):
        """Stage 1 (``kernels/project.py``): mean2d, conic, depth, radius, rect, depth slope, with one row at
        least."""
        from onlinepg_ti.kernels.project import project_kernel

        n = len(g)
        nb = max(n, 1)
        alloc = np.empty if n else np.zeros  # project_kernel writes every row
        mean2d = alloc((nb, 2), np.float32)
        conic = alloc((nb, 3), np.float32)
        depth = alloc(nb, np.float32)
        radius = alloc(nb, np.int32)
        rect = alloc((nb, 4), np.int32)
        slope = (alloc if self.config.affine else np.zeros)((nb, 2), np.float32)  # read only where affine
        if n:
            project_kernel(g.means, g.log_scales, g.quats, g.opacity_logits, w2c, cam.fx, cam.fy, cam.cx, cam.cy,
                           cam.width, cam.height, self.config.near, n, mean2d, conic, depth, radius, rect, slope,
                           self.config.affine)
        return mean2d, conic, depth, radius, rect, slope

    def touches(self, g: GaussianParams, cam: Camera) -> np.ndarray:
        """Which Gaussians cover at least one tile of ``cam``'s image (the projection stage only): the ones a
        render of ``cam`` can composite, so every Gaussian it sends a gradient to (with bin_cull=ellipse, one
        whose ellipse reaches no pixel centre is among them and gets none)."""
        rect = self._project(g, cam, _w2c(cam))[4][:len(g)]
        return (rect[:, 2] > rect[:, 0]) & (rect[:, 3] > rect[:, 1])

    @staticmethod
    def walked(out: RenderOutput) -> np.ndarray:
        """Which Gaussians of a render some pixel's compositing reached: those with a slot before the last
        contributor of some pixel of its bin. The others lie behind what the pixels had saturated on (or
        reach them with alpha < 1/255): they add nothing and their gradients are exactly zero. A render
        without them is the same image but where a pixel's compositing stopped on one of them (it stops
        without adding the Gaussian that would take T below 1e-4): that pixel then goes on, and can add at
        most the T < 1 / (1 - ALPHA_MAX) x 1e-4 = 0.01 it had left."""
        c = out.ctx
        n = len(c.g)
        walked = np.zeros(n, bool)
        if not c.pairs:
            return walked
        ty, tx = c.tiles_y, c.tiles_x
        H, W = c.last.shape
        last = np.zeros((ty * BIN, tx * BIN), np.int32)
        last[:H, :W] = c.last
        bin_last = last.reshape(ty, BIN, tx, BIN).max(axis=(1, 3)).ravel()  # slots any pixel of the bin walked
        count = c.bins.tile_count
        slot_bin = np.repeat(np.arange(len(count)), count)
        rank = np.arange(c.pairs) - c.bins.tile_start[slot_bin]
        walked[c.bins.gauss_ids[:c.pairs][rank < bin_last[slot_bin]]] = True
        return walked

    def render(self, g: GaussianParams, cam: Camera, features: Optional[np.ndarray] = None,
               median: bool = False, surface: Optional[Tuple[float, float]] = None,
               cull_limit: Optional[np.ndarray] = None) -> RenderOutput:
        """Colour, expected depth, silhouette, ``features`` (N, F) composited if given, with ``median`` the
        median depth (``RenderOutput.median``; None otherwise: it slows the CPU forward by about a fifth), and
        with ``surface`` = (band, band_rel) (which needs ``median``) the surface depth (``surface_depth``).
        ``cull_limit``: ``bin_cull_limit(g.opacity_logits)`` where the caller already has it (the mapper computes
        it once per optimisation step for all the step's views); computed here when None."""
        if surface is not None and not median:
            raise ValueError("render(surface=...) needs median=True: the surface depth is found around the median")
        if cull_limit is not None and (cull_limit.shape != (len(g),) or cull_limit.dtype != np.float32):
            raise ValueError(f"cull_limit must be float32 of shape ({len(g)},), got {cull_limit.dtype} "
                             f"{cull_limit.shape}")
        from onlinepg_ti.kernels.raster_forward import ForwardSpec, forward_kernel

        n = len(g)
        H, W = cam.height, cam.width
        tiles_x, tiles_y = (W + BIN - 1) // BIN, (H + BIN - 1) // BIN  # list bins
        nb = max(n, 1)
        w2c = _w2c(cam)
        mean2d, conic, depth, radius, rect, slope = self._project(g, cam, w2c)
        ellipse = None
        if self.config.bin_cull == "ellipse" and n:
            ellipse = (mean2d, conic, bin_cull_limit(g.opacity_logits) if cull_limit is None else cull_limit)
        bins = bin_gaussians(rect, depth, n, tiles_x, tiles_y, self.config.resolved_sort(), ellipse)
        tile_start, tile_count, gauss_ids, pairs = bins.tile_start, bins.tile_count, bins.gauss_ids, bins.pairs
        from onlinepg_ti.kernels.raster_forward import PACK, pack_gauss_kernel, pack_kernel

        packed = np.zeros((1, PACK), np.float32)
        if pairs:
            packed = np.empty((pairs, PACK), np.float32)  # pack_kernel writes every row
            rows = np.empty((nb, PACK), np.float32)
            pack_gauss_kernel(n, mean2d, conic, depth, g.opacity_logits, g.colors, slope, rows)
            pack_kernel(pairs, gauss_ids, rows, packed)
        nf = 0 if features is None else features.shape[1]
        feats = np.ascontiguousarray(features, np.float32) if nf else np.zeros((1, 1), np.float32)
        color = np.empty((H, W, 3), np.float32)
        dimg = np.empty((H, W), np.float32)
        T = np.empty((H, W), np.float32)
        last = np.empty((H, W), np.int32)
        fimg = np.empty((H, W, max(nf, 1)), np.float32)
        mshape = (H, W) if median else (1, 1)
        median_img = np.empty(mshape, np.float32)
        median_slot = np.full(mshape, -1, np.int32)
        spec = ForwardSpec(self.config.resolved_forward(), bool(median), self.config.affine,
                           tuple(self.config.background))
        forward_kernel(spec)(packed, gauss_ids, feats, nf, tile_start, tile_count, color, dimg, T, last, fimg,
                             median_img, median_slot)
        ctx = RenderContext(g, cam, w2c, conic, radius, packed, bins, tiles_x, tiles_y, T, last, median_slot)
        out = RenderOutput(color, dimg, 1.0 - T, fimg[..., :nf] if nf else None, median_img if median else None,
                           ctx=ctx)
        if surface is not None:
            self.surface_depth(out, *surface)
        return out

    def surface_depth(self, out: RenderOutput, band: float = SURFACE_BAND,
                      band_rel: float = SURFACE_BAND_REL) -> np.ndarray:
        """The surface depth of a render with its median (``kernels/surface_depth.py``; oracle:
        ``reference.raster.surface_depth_band``): per pixel, the weighted mean depth of the Gaussians it
        composites within max(band, band_rel x median) of its median depth; 0 where it has no median. Also
        kept as ``out.surface``, which ``rendered_depth(out, "surface")`` reads."""
        from onlinepg_ti.kernels.surface_depth import surface_depth_kernel

        if out.median is None:
            raise ValueError("the surface depth needs a render with its median depth (render(..., median=True))")
        c = out.ctx
        surface = np.zeros(out.median.shape, np.float32)
        if c.pairs:
            surface_depth_kernel(c.packed, c.bins.tile_start, c.last,
                                 np.ascontiguousarray(out.median, np.float32), float(band), float(band_rel), surface,
                                 self.config.affine)
        out.surface = surface
        return surface

    def backward(self, out: RenderOutput, grad_color: np.ndarray, grad_depth: np.ndarray,
                 grad_alpha: Optional[np.ndarray] = None, grad_median: Optional[np.ndarray] = None) -> Gradients:
        """Gradients of a scalar loss given dL/dcolor (H, W, 3), dL/ddepth (H, W) and, optionally, dL/dalpha
        (H, W; the silhouette 1 - T_final) and dL/dmedian (H, W; the median depth) of ``out``."""
        from onlinepg_ti.kernels.project_backward import NGEO, project_backward_kernel
        from onlinepg_ti.kernels.raster_backward import (NGRAD, BackwardSpec, backward_kernel, backward_scratch,
                                                         median_backward_kernel, reduce_kernel)

        c = out.ctx
        g: GaussianParams = c.g
        cam: Camera = c.cam
        n = len(g)
        nb = max(n, 1)
        schedule = self.config.resolved_schedule()
        affine = self.config.affine
        # mean2d 0:2, conic 2:5, logit 5, colour 6:9, z 9, slope 10:12; reduce_kernel writes every row
        g_screen = (np.empty if c.pairs else np.zeros)((nb, NGRAD), np.float32)
        if c.pairs:
            H, W = cam.height, cam.width
            # the per-bin kernels write every slot; the atomics of "pixels" need zeros
            grad_slot = (np.zeros if schedule == "pixels" else np.empty)((c.pairs, NGRAD), np.float32)
            gc = np.ascontiguousarray(grad_color, np.float32)
            gd = np.ascontiguousarray(grad_depth, np.float32)
            ga = (np.zeros((H, W), np.float32) if grad_alpha is None
                  else np.ascontiguousarray(grad_alpha, np.float32))
            kernel = backward_kernel(BackwardSpec(schedule, affine, tuple(self.config.background)))
            kernel(c.packed, c.bins.tile_start, c.T, c.last, gc, gd, ga,
                   *backward_scratch(schedule, c.tiles_x * c.tiles_y), grad_slot)
            if grad_median is not None:
                if out.median is None:
                    raise ValueError("grad_median given for a render without its median (render(..., median=True))")
                median_backward_kernel(c.median_slot, np.ascontiguousarray(grad_median, np.float32), c.packed,
                                       grad_slot, affine)
            reduce_kernel(n, c.bins.offset_end, c.bins.pair_slot, grad_slot, g_screen)
        g_geo = (np.empty if n else np.zeros)((nb, NGEO), np.float32)  # mean 0:3, log-scale 3:6, quaternion 6:10
        if n:
            project_backward_kernel(g.means, g.log_scales, g.quats, c.w2c, cam.fx, cam.fy, cam.width,
                                    cam.height, n, c.radius, c.conic, g_screen, g_geo, affine)
        return Gradients.from_packed(g_geo[:n], g_screen[:n])


DEPTH_RENDERS = ("expected", "normalized", "median")  # the readings a loss can train on
DEPTH_READS = DEPTH_RENDERS + ("surface",)  # ... and those a map's outputs can give (no backward for surface)


def rendered_depth(out: RenderOutput, mode: str = "expected", alpha_floor: float = 0.5) -> np.ndarray:
    """The depth a view's loss and metrics read from a render (H, W).

    ``expected``: the expected depth sum w_i z_i, as SplaTAM and MonoGS render it; where the Gaussians do not
    saturate a pixel it falls short of the surface by T_final x depth. ``normalized``: that sum divided by
    max(silhouette, alpha_floor), the weighted mean depth of what the pixel composites (as 2DGS renders it),
    unbiased wherever the silhouette reaches alpha_floor; below it the division stops growing, so a hole's
    depth still reads short and its loss still asks for more opacity (and the gradient stays bounded).
    ``median``: the depth of the Gaussian that takes the pixel's transmittance across MEDIAN_T = 0.5 (2DGS's
    and RaDe-GS's median depth), so a pixel that blends a near and a far surface at a depth edge reads one
    of them rather than a depth between the two that neither has; where the silhouette stays below 0.5 the
    pixel has no median and reads ``normalized`` (our choice: the hole's loss then still asks for opacity).
    ``surface`` (outputs only): the weighted mean depth of the Gaussians within a band around the median
    depth (``Rasterizer.surface_depth``, which must have been run on ``out``), ``normalized`` where there is
    no median: one surface, as the median, with several Gaussians' noise averaged, as the normalized reading.
    """
    if mode == "expected":
        return out.depth
    if mode not in DEPTH_READS:
        raise ValueError(f"depth render must be one of {DEPTH_READS}, got {mode!r}")
    normalized = out.depth / np.maximum(out.alpha, alpha_floor)
    if mode == "normalized":
        return normalized
    if mode == "surface":
        if out.surface is None:
            raise ValueError("this render has no surface depth (RenderOutput.surface is None: "
                             "Rasterizer.surface_depth(out) computes it)")
        return np.where(out.surface > 0, out.surface, normalized)
    if out.median is None:
        raise ValueError("this render has no median depth (RenderOutput.median is None: render(..., median=True))")
    return np.where(out.median > 0, out.median, normalized)


def loss_and_backward(rasterizer: "Rasterizer", out: RenderOutput, rgb: np.ndarray, depth: np.ndarray,
                      alpha: float = 0.9, depth_render: str = "expected",
                      alpha_floor: float = 0.5) -> Tuple[float, Gradients]:
    """Eq. 2 on a rendered view and the gradients of every parameter group: (loss, gradients)."""
    loss, *image_grads = l1_rgbd_loss(out, rgb, depth, alpha, depth_render, alpha_floor)
    return loss, rasterizer.backward(out, *image_grads)


def l1_rgbd_loss(out: RenderOutput, rgb: np.ndarray, depth: np.ndarray, alpha: float = 0.9,
                 depth_render: str = "expected", alpha_floor: float = 0.5):
    """Eq. 2, L = alpha * L1(colour) + (1 - alpha) * L1(depth), and its gradients w.r.t. the rendered images:
    (loss, dL/dcolor, dL/ddepth, dL/dalpha, dL/dmedian), the last two None where the depth read does not
    depend on the silhouette or the median (``Rasterizer.backward`` takes the four in this order).

    Colour L1 is the mean over H x W x 3; depth L1 the mean over pixels whose observed depth is valid (> 0),
    so invalid depth never pulls the geometry. The L1 subgradient at 0 is taken as 0. The rendered depth is
    ``rendered_depth(out, depth_render, alpha_floor)``; for "normalized", D = N / max(A, floor) with N the
    depth sum and A the silhouette, so dL/dN = dL/dD / max(A, floor) and dL/dA = -dL/dD D / A where A > floor;
    for "median", dL/dmedian = dL/dD where the pixel has a median and the normalized terms elsewhere.
    """
    if depth_render not in DEPTH_RENDERS:
        raise ValueError(f"a loss can read the depth as one of {DEPTH_RENDERS}, got {depth_render!r}")
    dc = out.color - rgb
    valid = depth > 0
    nv = max(int(valid.sum()), 1)
    d = rendered_depth(out, depth_render, alpha_floor)
    dd = np.where(valid, d - depth, 0.0)
    loss = alpha * float(np.abs(dc).mean()) + (1 - alpha) * float(np.abs(dd).sum() / nv)
    g_color = ((alpha / dc.size) * np.sign(dc)).astype(np.float32)
    g_d = ((1 - alpha) / nv) * np.sign(dd)
    if depth_render == "expected":
        return loss, g_color, g_d.astype(np.float32), None, None
    g_median = None
    if depth_render == "median":
        has = out.median > 0
        g_median = np.where(has, g_d, 0.0).astype(np.float32)
        g_d = np.where(has, 0.0, g_d)
    den = np.maximum(out.alpha, alpha_floor)
    g_alpha = np.where(out.alpha > alpha_floor, -g_d * d / den, 0.0)
    return loss, g_color, (g_d / den).astype(np.float32), g_alpha.astype(np.float32), g_median
