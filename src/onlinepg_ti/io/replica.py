"""Replica as exported by NICE-SLAM: ``results/frame%06d.jpg``, ``results/depth%06d.png``, ``traj.txt``.

Depth is uint16 / 6553.5 unless ``cam_params.json`` (in the scene or its parent) gives another ``scale``.
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import List

import numpy as np

from ..errors import DataError
from .frame import FrameRef, Intrinsics, SequenceReader, checked_intrinsics, numeric_stem_key, read_json, read_text

REPLICA_DEFAULT = dict(w=1200, h=680, fx=600.0, fy=600.0, cx=599.5, cy=339.5, scale=6553.5)


def read_cam_params(root: Path) -> dict:
    for cand in (root / "cam_params.json", root.parent / "cam_params.json"):
        if cand.exists():
            data = read_json(cand, "camera file")
            try:
                cam = data["camera"]
                c = {k: float(cam[k]) for k in ("w", "h", "fx", "fy", "cx", "cy", "scale")}
            except (KeyError, ValueError, TypeError) as exc:
                raise DataError(cand, f"expected {{'camera': {{w h fx fy cx cy scale}}}} ({exc})") from None
            if not (c["scale"] > 0 and c["scale"] < float("inf")):
                raise DataError(cand, f"depth scale must be a positive number, got {c['scale']}")
            c["source"] = str(cand)
            return c
    return dict(REPLICA_DEFAULT, source="the Replica default")


class ReplicaReader(SequenceReader):
    format = "replica"

    def _read_intrinsics(self) -> Intrinsics:
        c = read_cam_params(self.root)
        self._scale = c["scale"]
        return checked_intrinsics(c["source"], c["fx"], c["fy"], c["cx"], c["cy"], c["w"], c["h"])

    def _depth_scale(self) -> float:
        return self._scale

    def _list_frames(self) -> List[FrameRef]:
        results = self.root / "results"
        colors = sorted(results.glob("frame*.jpg"), key=numeric_stem_key) or sorted(
            results.glob("frame*.png"), key=numeric_stem_key)
        traj = self.root / "traj.txt"
        text = read_text(traj, "trajectory file")
        try:
            rows = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2)
        except ValueError as exc:
            raise DataError(traj, f"not a numeric trajectory ({exc})") from None
        if rows.shape[1] != 16:
            raise DataError(traj, f"each line must hold a row-major 4x4 pose (16 numbers), found {rows.shape[1]}")
        refs = []
        for color in colors:
            idx = int(color.stem[len("frame"):])
            depth = results / f"depth{idx:06d}.png"
            pose = rows[idx].reshape(4, 4) if idx < len(rows) else None
            refs.append(FrameRef(stem=color.stem, color=color, depth=depth, pose=pose,
                                 pose_source=f"{traj} (line {idx + 1})"))
        return refs
