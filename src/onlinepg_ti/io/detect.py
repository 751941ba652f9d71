"""Layout auto-detection and the one entry point ``open_sequence``."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Sequence

from ..errors import DataError
from .frame import SequenceReader
from .redwood import RedwoodReader
from .replica import ReplicaReader
from .scannet import ScanNetReader, scannet_base
from .tum import TUMReader

READERS = {"scannet": ScanNetReader, "replica": ReplicaReader, "redwood": RedwoodReader, "tum": TUMReader}


def detect_format(root: os.PathLike | str) -> str:
    """Name the layout of ``root`` from the files it holds (docs/data.md)."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(root, "not a folder")
    base = scannet_base(root)
    if (base / "depth").is_dir() and (base / "pose").is_dir():
        return "scannet"
    if (root / "results").is_dir() and (root / "traj.txt").exists():
        return "replica"
    if (root / "trajectory.log").exists() and (root / "depth").is_dir():
        return "redwood"
    if (root / "rgb.txt").exists() and (root / "depth.txt").exists():
        return "tum"
    raise DataError(root, "unknown layout: expected scannet (depth/ + pose/), replica (results/ + traj.txt), "
                          "redwood (depth/ + trajectory.log) or tum (rgb.txt + depth.txt); see docs/data.md")


def open_sequence(root: os.PathLike | str, format: str = "auto", stride: int = 1, max_frames: int = 0,
                  intrinsics: Optional[Sequence[float]] = None) -> SequenceReader:
    """Open an RGB-D sequence in any supported layout (``format='auto'`` detects it)."""
    fmt = detect_format(root) if format == "auto" else format
    if fmt not in READERS:
        raise DataError(root, f"unknown format {fmt!r}; choose one of {', '.join(READERS)}")
    if fmt == "tum":
        return TUMReader(root, stride, max_frames, intrinsics=intrinsics)
    return READERS[fmt](root, stride, max_frames)
