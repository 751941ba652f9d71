"""The stages a run's session drives: the readers (the stream and its priors, stateless), and with
``state_dict`` / ``load_state`` (a checkpoint is the dict of their states) the mapper (#1 insertion, #2
optimisation), the local map (#3, ``panoptic.local_map.LocalMapStage``) and the global map (#4, with the output
layer as its flush)."""
from __future__ import annotations

import logging
import shutil
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from ..config import Config
from ..errors import DataError
from ..io.detect import open_sequence
from ..io.priors import PriorsReader, read_text_embeddings
from ..memory import array_mb
from ..panoptic.baseline import ReferenceFusion
from .checkpoint import nest, part
from .quality import gap_frames
from .records import KeyframeRecord, RunLog

log = logging.getLogger("onlinepg_ti")


class Readers:
    """The stream (``input.*``), its priors and text embeddings, and the keyframes: every
    ``mapping.keyframe_every``-th frame. It has no state to checkpoint: a resumed run re-reads its frames.

    ``prefetch(i)`` reads and decodes frame i and its priors on a background thread while the caller works
    (the optimiser, on the keyframe before); ``frame`` and ``read_priors`` then take that read and raise what
    it raised, in the caller's thread, as if they had read the files themselves."""

    def __init__(self, dataset: str, cfg: Config, out_dir: Path):
        self.cfg = cfg
        self.seq = open_sequence(dataset, cfg.input.format, cfg.input.stride, cfg.input.max_frames,
                                 cfg.input.intrinsics)
        self.priors_dir = Path(cfg.input.priors) if cfg.input.priors else Path(dataset) / "priors"
        self.priors = PriorsReader(self.priors_dir)
        self.text = None
        tpath = self.priors_dir / "text_embeddings.npz"
        if tpath.exists():
            self.text = read_text_embeddings(tpath)
            shutil.copyfile(tpath, out_dir / "text_embeddings.npz")
        elif self.priors.exists:
            log.warning("%s not found: voxels get features but no class", tpath)
        self.keyframes = list(range(0, len(self.seq), cfg.mapping.keyframe_every))
        self._pool: Optional[ThreadPoolExecutor] = None
        self._ahead: Dict[int, Future] = {}
        self._priors_read: Dict[int, tuple] = {}  # frame index -> (priors, DataError or None), from a prefetch

    def _read(self, i: int) -> tuple:
        """What ``prefetch`` does on its thread: (frame, priors, the priors' DataError or None)."""
        frame = self.seq.load(i)
        pri, err = None, None
        if self.priors.exists:
            try:
                pri = self.priors.read(frame.stem, *frame.depth.shape)
            except DataError as exc:
                err = exc
        return frame, pri, err

    def prefetch(self, i: int) -> None:
        """Start reading frame ``i`` (and its priors) in the background, for a later ``frame(i)``."""
        if i in self._ahead or not 0 <= i < len(self.seq):
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="onlinepg-prefetch")
        self._ahead[i] = self._pool.submit(self._read, i)

    def close(self) -> None:
        """Stop the prefetch thread (what it was reading is dropped)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._ahead.clear()
        self._priors_read.clear()

    def _load(self, i: int):
        ahead = self._ahead.pop(i, None)
        if ahead is None:
            return self.seq.load(i)
        frame, pri, err = ahead.result()  # a DataError of the frame's own files is raised here
        if self.priors.exists:
            self._priors_read[i] = (pri, err)
        return frame

    def frame(self, i: int, kind: str, runlog: RunLog):
        """Frame ``i``, or None (named in ``runlog.degraded``) if it cannot be read or has no valid depth."""
        seq = self.seq
        try:
            frame = self._load(i)
        except DataError as exc:
            runlog.warnings.append(str(exc))
            runlog.degrade(i, exc.path or seq.refs[i].depth, f"{kind} skipped: {exc.problem}")
            return None
        if not np.any(frame.depth > 0):
            runlog.warnings.append(f"{seq.refs[i].depth}: no valid depth")
            runlog.degrade(i, seq.refs[i].depth, f"{kind} skipped: no valid depth")
            return None
        return frame

    def read_priors(self, frame, runlog: RunLog):
        """The keyframe's priors (None without), named in ``runlog.degraded`` when it gets less than both. A
        bad prior file raises its DataError unless ``input.bad_priors = skip`` (then: geometry only)."""
        if not self.priors.exists:
            return None
        H, W = frame.depth.shape
        try:
            if frame.index in self._priors_read:
                pri, err = self._priors_read.pop(frame.index)
                if err is not None:
                    raise err
            else:
                pri = self.priors.read(frame.stem, H, W)
        except DataError as exc:
            if self.cfg.input.bad_priors != "skip":
                raise
            runlog.warnings.append(str(exc))
            runlog.degrade(frame.index, exc.path, f"bad prior skipped ({exc.problem}): mapped for geometry only")
            return None
        root, stem = self.priors.root, frame.stem
        if pri is None:
            runlog.degrade(frame.index, root / "masks" / f"{stem}.png",
                           "no priors (no mask, no features): mapped for geometry only")
        elif pri.masks is None:
            runlog.degrade(frame.index, root / "masks" / f"{stem}.png",
                           "features without a mask: no segments from this keyframe")
        elif pri.dim is None:
            runlog.degrade(frame.index, root / "features" / f"{stem}.npy",
                           "mask without features: its segments get no language features")
        return pri

    def priors_of(self, frame, H: int, W: int):
        """A keyframe's priors as a resumed run re-observes them (already checked when first read)."""
        return self.priors.read(frame.stem, H, W) if self.priors.exists else None


class MapperStage:
    """Stages #1 (insertion) and #2 (optimisation) of the 3DGS map (``mapping.mapper``)."""

    def __init__(self, cfg: Config):
        from ..mapping.mapper import GaussianMapper
        from ..raster.rasterizer import RasterConfig

        self.cfg = cfg
        self.mapper = GaussianMapper(cfg.mapping, cfg.runtime.seed, raster=RasterConfig.from_settings(cfg.raster),
                                     max_depth=cfg.grid.max_depth)

    def insert(self, frame, pri) -> None:
        self.mapper.add_keyframe(frame.index, frame.stem, frame.rgb, frame.depth, frame.pose, frame.intrinsics,
                                 pri.masks if pri is not None else None)

    def optimize(self) -> None:
        self.mapper.optimize()

    def record(self, frame_index: int, insert_s: float, optimize_s: float) -> KeyframeRecord:
        m, s = self.mapper, self.mapper.stats
        return KeyframeRecord(frame_index, insert_s, optimize_s, len(m), s.touching, s.optimised,
                              s.pairs_per_render, s.renders, s.behind, s.map_wide_s)

    def insert_gap_frames(self, readers: Readers, keyframe: int, runlog: RunLog) -> None:
        """Stage #1 for the ``gap_frames`` after ``keyframe`` (``mapping.insert.every``): each inserts what the
        map misses; a frame that fails to load or has no valid depth is skipped."""
        m = self.cfg.mapping
        for j in gap_frames(keyframe, m.keyframe_every, m.insert.every, len(readers.seq)):
            f = readers.frame(j, "frame", runlog)
            if f is not None:
                self.mapper.add_gap_frame(f.rgb, f.depth, f.pose, f.intrinsics, f.index, f.stem)

    def state_dict(self) -> Dict[str, np.ndarray]:
        return self.mapper.state_dict()

    def load_state(self, d: Dict[str, np.ndarray], seq) -> None:
        """Restore, re-reading the keyframes' (and ``gap_history``'s) views from ``seq``."""
        mapper = self.mapper

        def reread(indices, make) -> list:
            return [make(f.index, f.stem, f.rgb, f.depth, f.pose, f.intrinsics)
                    for f in map(seq.load, map(int, indices))]

        mapper.load_state(d, reread(d["kf/index"], mapper.view), reread(d.get("gap/index", []), mapper.gap_view))


class KeyframeViews:
    """The keyframe views (pose, camera, subsampled depth and masks) the output layer's consensus merge and
    split read (``fusion.reads_views``), kept as each window's fusion passes them."""

    def __init__(self):
        self.views: dict = {}  # keyframe -> panoptic.output.KeyframeView

    def add(self, win) -> None:
        from ..panoptic.output import KeyframeView

        for o in win:
            self.views.setdefault(o.keyframe, KeyframeView(o.pose, o.intrinsics, o.vis_stride, o.depth_small,
                                                           o.mask_small))

    def values(self) -> List:
        return list(self.views.values())

    def state_dict(self) -> Dict[str, np.ndarray]:
        if not self.views:
            return {}
        vs = list(self.views.values())
        return {"keyframes": np.array(list(self.views), np.int64), "pose": np.stack([v.pose for v in vs]),
                "intrinsics": np.array([[v.intrinsics.fx, v.intrinsics.fy, v.intrinsics.cx, v.intrinsics.cy,
                                         v.intrinsics.width, v.intrinsics.height, v.vis_stride] for v in vs]),
                "depth": np.stack([v.depth_small for v in vs]), "mask": np.stack([v.mask_small for v in vs])}

    def load_state(self, d: Dict[str, np.ndarray]) -> None:
        from ..io.frame import Intrinsics
        from ..panoptic.output import KeyframeView

        if "keyframes" not in d:
            return
        for k, P, (fx, fy, cx, cy, w, h, st), dep, msk in zip(d["keyframes"], d["pose"], d["intrinsics"],
                                                              d["depth"], d["mask"]):
            self.views[int(k)] = KeyframeView(P, Intrinsics(fx, fy, cx, cy, int(w), int(h)), int(st), dep, msk)


class GlobalMapStage:
    """Stage #4: each window's local map matched and fused into the global map (``fusion.method = onlinepg``),
    or every keyframe fused per voxel (``reference``, also a run without priors); ``flush`` is the output
    layer, the grid the run writes."""

    def __init__(self, cfg: Config, method: str):
        self.cfg, self.method = cfg, method
        if method == "onlinepg":
            from ..panoptic.global_map import GlobalMap

            self.fusion = GlobalMap(cfg.grid.voxel_size, cfg.matching.mode, cfg.fusion.feature_grid,
                                    cfg.fusion.feature_voxels, cfg.matching.feature_samples)
        else:
            self.fusion = ReferenceFusion(cfg.grid.voxel_size, cfg.grid.max_depth, cfg.grid.pixel_stride)
        self.views = KeyframeViews()
        self.keep_views = method == "onlinepg" and cfg.fusion.reads_views

    def observe(self, frame, pri) -> None:
        if self.method == "reference":
            self.fusion.integrate(frame, pri)

    def fuse_window(self, win, grid) -> dict:
        """One window's local grid into the map (eq. 10-15); its figures for windows.json."""
        row = self.fusion.fuse(grid)
        if self.keep_views:
            self.views.add(win)
        return row

    def memory_mb(self) -> float:
        f = self.fusion
        return f.memory_mb() if hasattr(f, "memory_mb") else array_mb(f)

    def flush(self, text):
        """The output grid (``GlobalMap.grid`` with the ``fusion.*`` output settings); frees the map's
        features (a run's end)."""
        fc = self.cfg.fusion
        if self.method == "onlinepg":
            return self.fusion.grid(text, fc, self.views.values(), self.cfg.clustering.visibility, release=True)
        return self.fusion.grid(text, fc.min_instance_voxels)

    def state_dict(self) -> Dict[str, np.ndarray]:
        return {**nest("fusion", self.fusion.state_dict()), **nest("views", self.views.state_dict())}

    def load_state(self, d: Dict[str, np.ndarray]) -> None:
        self.fusion.load_state(part(d, "fusion"))
        self.views.load_state(part(d, "views"))
