"""ScanNet layout: ``color/<i>.jpg``, ``depth/<i>.png`` (mm), ``pose/<i>.txt`` (4x4 c2w), ``intrinsic/``.

The exported frames may sit directly in the scene folder or under ``frames/``. Poses of ``-inf`` (ScanNet's
tracking failures) make the frame skipped, with a warning, when it is loaded.
"""
from __future__ import annotations

from pathlib import Path
from typing import List


from ..errors import DataError
from .frame import (FrameRef, Intrinsics, SequenceReader, checked_intrinsics, common_depth_size, numeric_stem_key,
                    read_matrix)

COLOR_EXTS = (".jpg", ".png", ".jpeg")


def scannet_base(root: Path) -> Path:
    """The folder holding ``color/``, ``depth/`` and ``pose/``: the scene itself or its ``frames/``."""
    for base in (root, root / "frames"):
        if (base / "depth").is_dir() and (base / "pose").is_dir():
            return base
    return root


class ScanNetReader(SequenceReader):
    format = "scannet"

    def _read_intrinsics(self) -> Intrinsics:
        base = scannet_base(self.root)
        path = base / "intrinsic" / "intrinsic_depth.txt"
        if not path.exists():
            path = self.root / "intrinsic" / "intrinsic_depth.txt"
        K = read_matrix(path, (4, 4))
        # Resolution is not in the file: the sequence's depth size (kept, so loading does not read them again).
        depth_files = sorted((base / "depth").glob("*.png"), key=numeric_stem_key)
        if not depth_files:
            raise DataError(base / "depth", "no depth PNGs found")
        self._size = common_depth_size(depth_files[:3])
        if self._size is None:
            raise DataError(depth_files[0], "depth image could not be decoded")
        h, w = self._size
        return checked_intrinsics(path, K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h)

    def _list_frames(self) -> List[FrameRef]:
        base = scannet_base(self.root)
        refs = []
        for depth in sorted((base / "depth").glob("*.png"), key=numeric_stem_key):
            stem = depth.stem
            color = next((base / "color" / (stem + e) for e in COLOR_EXTS
                          if (base / "color" / (stem + e)).exists()), base / "color" / (stem + ".jpg"))
            pose_path = base / "pose" / f"{stem}.txt"
            pose = None
            if pose_path.exists():
                try:
                    pose = read_matrix(pose_path, (4, 4))
                except DataError:
                    pose = None
            refs.append(FrameRef(stem=stem, color=color, depth=depth, pose=pose, pose_source=str(pose_path)))
        return refs
