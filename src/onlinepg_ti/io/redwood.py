"""Redwood / Open3D reconstruction-system layout: ``image/`` or ``color/``, ``depth/``, ``trajectory.log``.

``trajectory.log`` holds, per frame, a line ``i i i+1`` and four lines of the 4x4 camera-to-world matrix.
``camera_intrinsic.json`` is Open3D's PinholeCameraIntrinsic (``intrinsic_matrix`` in column-major order).
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List

import numpy as np

from ..errors import DataError
from .frame import FrameRef, Intrinsics, SequenceReader, checked_intrinsics, log, numeric_stem_key, read_json, read_text

# Open3D's PrimeSense default, used (with a warning) when camera_intrinsic.json is absent.
PRIMESENSE_DEFAULT = (525.0, 525.0, 319.5, 239.5, 640, 480)


def read_trajectory_log(path: Path) -> Dict[int, np.ndarray]:
    """Parse a Redwood ``.log``: frame id -> 4x4 pose. Errors name the file and line."""
    lines = [ln for ln in read_text(path, "trajectory file").splitlines() if ln.strip()]
    if len(lines) % 5:
        raise DataError(path, f"expected blocks of 5 lines (header + 4x4), found {len(lines)} lines")
    poses = {}
    for b in range(0, len(lines), 5):
        try:
            frame_id = int(lines[b].split()[0])
            rows = [[float(v) for v in ln.split()] for ln in lines[b + 1:b + 5]]
            m = np.array(rows, dtype=np.float64)
        except (ValueError, IndexError):
            raise DataError(path, f"block at line {b + 1} is not 'i j k' + a 4x4 matrix") from None
        if m.shape != (4, 4):
            raise DataError(path, f"block at line {b + 1} is not a 4x4 matrix")
        poses[frame_id] = m
    return poses


class RedwoodReader(SequenceReader):
    format = "redwood"

    def _read_intrinsics(self) -> Intrinsics:
        path = self.root / "camera_intrinsic.json"
        if not path.exists():
            log.warning("%s not found: using the PrimeSense default 525/525/319.5/239.5", path)
            return Intrinsics(*PRIMESENSE_DEFAULT)
        data = read_json(path, "camera intrinsics")
        try:
            m = np.array(data["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T  # column-major
            w, h = float(data["width"]), float(data["height"])
        except (KeyError, ValueError, TypeError) as exc:
            raise DataError(path, f"not an Open3D PinholeCameraIntrinsic JSON ({exc})") from None
        return checked_intrinsics(path, m[0, 0], m[1, 1], m[0, 2], m[1, 2], w, h)

    def _list_frames(self) -> List[FrameRef]:
        color_dir = next((self.root / d for d in ("image", "color") if (self.root / d).is_dir()), None)
        if color_dir is None:
            raise DataError(self.root, "neither image/ nor color/ found")
        poses = read_trajectory_log(self.root / "trajectory.log")
        colors = sorted([p for p in color_dir.iterdir() if p.suffix.lower() in (".jpg", ".png")],
                        key=numeric_stem_key)
        refs = []
        for k, color in enumerate(colors):
            depth = self.root / "depth" / f"{color.stem}.png"
            # The log's ids count frames from 0 in stream order.
            pose = poses.get(k)
            refs.append(FrameRef(stem=color.stem, color=color, depth=depth, pose=pose,
                                 pose_source=f"{self.root / 'trajectory.log'} (frame {k})"))
        return refs
