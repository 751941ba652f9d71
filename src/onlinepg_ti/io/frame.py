"""The one frame record every reader yields, and the file loaders they share.

Readers list their frames cheaply (paths, poses) and load images lazily, so ``--stride``/``--max-frames``
cost nothing and a broken frame is found, warned about and skipped only when it is reached.
"""
from __future__ import annotations

import abc
import io
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, List, Optional, Sequence

import numpy as np

from ..errors import DataError
from ..raster.camera import Intrinsics

log = logging.getLogger("onlinepg_ti")


def checked_intrinsics(source: os.PathLike | str, fx, fy, cx, cy, width, height) -> Intrinsics:
    """Intrinsics read from ``source``; non-finite or non-positive focal lengths or sizes are a DataError."""
    vals = np.array([fx, fy, cx, cy, width, height], np.float64)
    if not np.all(np.isfinite(vals)):
        raise DataError(source, f"intrinsics must be finite, got fx fy cx cy w h = {vals.tolist()}")
    if fx <= 0 or fy <= 0 or width < 1 or height < 1:
        raise DataError(source, f"intrinsics need fx, fy > 0 and a size of at least 1x1, got fx fy cx cy w h = "
                                f"{vals.tolist()}")
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), int(width), int(height))


@dataclass
class Frame:
    """One RGB-D frame: colour at depth resolution, metric depth (0 = invalid), camera-to-world pose."""

    index: int  # position in the (strided) sequence
    stem: str  # colour file stem; priors are found by it
    rgb: np.ndarray  # uint8 (H, W, 3), RGB
    depth: np.ndarray  # float32 (H, W), metres
    pose: np.ndarray  # float64 (4, 4), camera-to-world, OpenCV camera axes (x right, y down, z forward)
    intrinsics: Intrinsics


@dataclass
class FrameRef:
    """What a reader knows about a frame before loading it."""

    stem: str
    color: Path
    depth: Path
    pose: Optional[np.ndarray]  # None or non-finite: the frame is skipped
    pose_source: str = ""


def require_file(path: os.PathLike | str, what: str = "file") -> Path:
    """``path``, which must be a file: a missing one or a directory in its place is a DataError naming it."""
    path = Path(path)
    if path.is_dir():
        raise DataError(path, f"{what} is a directory, expected a file")
    if not path.exists():
        raise DataError(path, f"{what} not found")
    return path


def read_text(path: os.PathLike | str, what: str = "file") -> str:
    """The text of ``path``; a missing file, a directory, an unreadable or non-UTF-8 file is a DataError naming it."""
    path = require_file(path, what)
    try:
        return path.read_text()
    except UnicodeDecodeError as exc:
        raise DataError(path, f"{what} is not text (byte {exc.start} is not UTF-8)") from None
    except OSError as exc:
        raise DataError(path, f"{what} could not be read ({exc.strerror or exc})") from None


def read_json(path: os.PathLike | str, what: str = "file"):
    """Parsed JSON of ``path``; errors name the file."""
    try:
        return json.loads(read_text(path, what))
    except ValueError as exc:
        raise DataError(path, f"{what} is not valid JSON ({exc})") from None


def read_color(path: Path, size: Optional[tuple] = None) -> np.ndarray:
    """Load an RGB uint8 image, resized (bilinear) to ``size = (W, H)`` if given."""
    import cv2

    require_file(path, "colour image")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(path, "colour image could not be decoded (truncated or not an image)")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        img = cv2.resize(img, tuple(size), interpolation=cv2.INTER_LINEAR)
    return img


def read_depth(path: Path, scale: float) -> np.ndarray:
    """Load a uint16 depth PNG and divide by ``scale`` (1000 for mm); 0 stays invalid."""
    import cv2

    require_file(path, "depth image")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DataError(path, "depth image could not be decoded (truncated or not an image)")
    if raw.ndim != 2:
        raise DataError(path, f"depth image must have one channel, got shape {raw.shape}")
    if raw.dtype not in (np.uint16, np.float32):  # 8 bits cannot hold metric depth
        raise DataError(path, f"depth image must be 16-bit (uint16), got {raw.dtype}")
    depth = raw.astype(np.float32) / np.float32(scale)
    depth[~np.isfinite(depth)] = 0.0
    return depth


def common_depth_size(paths: Sequence[Path]) -> Optional[tuple]:
    """The most common (H, W) among the depth images ``paths`` that decode (None if none does), so that one
    broken or resized image is found when its frame is loaded instead of setting the size for the rest."""
    sizes = []
    for p in paths:
        try:
            sizes.append(read_depth(p, 1.0).shape)
        except DataError:
            continue  # reported when its frame is loaded
    return max(sizes, key=sizes.count) if sizes else None


def read_matrix(path: Path, shape=(4, 4)) -> np.ndarray:
    """Read a whitespace-separated text matrix of ``shape``; errors name the file."""
    text = read_text(path)
    try:
        m = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DataError(path, f"not a numeric matrix ({exc})") from None
    if m.size != int(np.prod(shape)):
        raise DataError(path, f"expected a {shape[0]}x{shape[1]} matrix, found {m.size} numbers")
    return m.reshape(shape)


def valid_pose(pose: Optional[np.ndarray]) -> bool:
    return pose is not None and pose.shape == (4, 4) and bool(np.all(np.isfinite(pose)))


class SequenceReader(abc.ABC):
    """Base of all layout readers: a list of FrameRefs, strided and truncated, loaded lazily."""

    format: str = "?"

    def __init__(self, root: os.PathLike | str, stride: int = 1, max_frames: int = 0):
        self.root = Path(root)
        if stride < 1:
            raise ValueError("stride must be >= 1")
        self.stride = stride
        self.max_frames = max_frames
        self.intrinsics: Intrinsics = self._read_intrinsics()
        self.depth_scale: float = self._depth_scale()
        refs = self._list_frames()
        if not refs:
            raise DataError(self.root, f"no frames found in the {self.format} layout")
        refs = refs[::stride]
        if max_frames:
            refs = refs[:max_frames]
        self.refs: List[FrameRef] = refs

    # -- layout-specific -------------------------------------------------------------------------
    @abc.abstractmethod
    def _read_intrinsics(self) -> Intrinsics:
        """Intrinsics of the depth camera."""

    def _depth_scale(self) -> float:
        return 1000.0

    @abc.abstractmethod
    def _list_frames(self) -> List[FrameRef]:
        """Every frame of the layout, in stream order, with its pose (None when missing)."""

    # -- shared ------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.refs)

    @property
    def stems(self) -> List[str]:
        return [r.stem for r in self.refs]

    def load(self, i: int) -> Frame:
        """Load frame ``i``; raises DataError for a missing/broken file or a missing/non-finite pose."""
        ref = self.refs[i]
        if not valid_pose(ref.pose):
            raise DataError(ref.pose_source or ref.color, "pose is missing or not finite (e.g. -inf)")
        depth = read_depth(ref.depth, self.depth_scale)
        K = self.intrinsics
        h, w = self.sequence_size()
        if depth.shape != (h, w):  # one camera per sequence: a frame of another size is broken, not rescaled
            raise DataError(ref.depth, f"depth image of {depth.shape[1]}x{depth.shape[0]} differs from the "
                                       f"sequence's depth images ({w}x{h})")
        if depth.shape != (K.height, K.width):
            # The depth image wins: rescale intrinsics given for another resolution.
            K = K.scaled(depth.shape[1], depth.shape[0])
        rgb = read_color(ref.color, size=(depth.shape[1], depth.shape[0]))
        return Frame(index=i, stem=ref.stem, rgb=rgb, depth=depth, pose=ref.pose.copy(), intrinsics=K)

    def sequence_size(self) -> tuple:
        """(H, W) of the sequence's depth images (``common_depth_size`` of its first three; a reader that read
        them for its intrinsics sets ``_size`` there)."""
        if getattr(self, "_size", None) is None:
            size = common_depth_size([ref.depth for ref in self.refs[:3]])
            self._size = size or (self.intrinsics.height, self.intrinsics.width)
        return self._size

    def frames(self, indices: Optional[Sequence[int]] = None) -> Iterator[Frame]:
        """Yield loadable frames; a broken frame is skipped with a warning naming the file."""
        for i in range(len(self)) if indices is None else indices:
            try:
                yield self.load(i)
            except DataError as exc:
                log.warning("skipping frame %s: %s", self.refs[i].stem, exc)

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()

    def valid_pose_count(self) -> int:
        return sum(valid_pose(r.pose) for r in self.refs)


def numeric_stem_key(path: Path):
    """Sort key: numeric stems numerically (ScanNet's 0, 1, ..., 10), others lexically after."""
    digits = "".join(ch for ch in path.stem if ch.isdigit())
    return (0, int(digits), path.stem) if digits else (1, 0, path.stem)
