"""TUM RGB-D layout: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` (``t tx ty tz qx qy qz qw``, c2w).

Colour, depth and pose are associated by nearest timestamp (within ``max_dt`` seconds, 0.02 as TUM's
associate.py). Depth is uint16 / 5000. Intrinsics: ``input.intrinsics``, else the fr1/fr2/fr3 defaults
read off the folder name, else the ROS default with a warning.
"""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np

from ..errors import DataError
from .frame import FrameRef, Intrinsics, SequenceReader, checked_intrinsics, log, read_text

TUM_DEFAULTS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
ROS_DEFAULT = (525.0, 525.0, 319.5, 239.5)


def read_tum_list(path: Path, fields: Optional[int] = 1) -> List[Tuple[float, List[str]]]:
    """Rows ``stamp field...`` of a TUM list; a row without a finite stamp (and ``fields`` fields, unless None)
    is an error naming the file and line."""
    out = []
    for n, line in enumerate(read_text(path).splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            t = float(parts[0])
        except ValueError:
            raise DataError(path, f"line {n}: timestamp is not a number: {parts[0]!r}") from None
        if not np.isfinite(t) or (fields is not None and len(parts) - 1 != fields):
            raise DataError(path, f"line {n}: expected a timestamp and {fields} field(s), got {line[:60]!r}")
        out.append((t, parts[1:]))
    return out


def quat_to_pose(t: Sequence[float], q: Sequence[float]) -> np.ndarray:
    """Pose from translation and unit quaternion (x, y, z, w)."""
    x, y, z, w = q
    n = np.sqrt(x * x + y * y + z * z + w * w)
    if not np.isfinite(n) or n == 0:
        return np.full((4, 4), np.nan)
    x, y, z, w = x / n, y / n, z / n, w / n
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _nearest(times: np.ndarray, t: float) -> int:
    i = int(np.searchsorted(times, t))
    cands = [j for j in (i - 1, i) if 0 <= j < len(times)]
    return min(cands, key=lambda j: abs(times[j] - t))


class TUMReader(SequenceReader):
    format = "tum"

    def __init__(self, root, stride: int = 1, max_frames: int = 0, intrinsics: Optional[Sequence[float]] = None,
                 max_dt: float = 0.02):
        self._given = intrinsics
        self.max_dt = max_dt
        super().__init__(root, stride, max_frames)

    def _read_intrinsics(self) -> Intrinsics:
        if self._given is not None:
            fx, fy, cx, cy = (float(v) for v in self._given)
        else:
            name = self.root.name.lower().replace("fr", "freiburg", 1) if "freiburg" not in self.root.name else \
                self.root.name.lower()
            key = next((k for k in TUM_DEFAULTS if k in name), None)
            if key is None:
                log.warning("%s: no --intrinsics and no fr1/fr2/fr3 in the folder name: using 525/525/319.5/239.5",
                            self.root)
                fx, fy, cx, cy = ROS_DEFAULT
            else:
                fx, fy, cx, cy = TUM_DEFAULTS[key]
        return checked_intrinsics("--intrinsics" if self._given is not None else self.root, fx, fy, cx, cy, 640, 480)

    def _depth_scale(self) -> float:
        return 5000.0

    def _list_frames(self) -> List[FrameRef]:
        rgb_path, depth_path = self.root / "rgb.txt", self.root / "depth.txt"
        rgb = read_tum_list(rgb_path)
        depth = read_tum_list(depth_path)
        gt_path = self.root / "groundtruth.txt"
        gt = read_tum_list(gt_path, fields=None)  # a bad pose row leaves its frames without a pose
        if not rgb:
            raise DataError(rgb_path, "lists no colour frames")
        if not depth:
            raise DataError(depth_path, "no depth entries")
        d_times = np.array([t for t, _ in depth])
        g_times = np.array([t for t, _ in gt]) if gt else np.zeros(0)
        refs, unmatched = [], []
        for t, parts in rgb:
            j = _nearest(d_times, t)
            if abs(d_times[j] - t) > self.max_dt:
                unmatched.append(t)
                continue
            pose = None
            if len(g_times):
                k = _nearest(g_times, t)
                vals = gt[k][1]
                if abs(g_times[k] - t) <= self.max_dt and len(vals) == 7:
                    try:
                        v = [float(x) for x in vals]
                        pose = quat_to_pose(v[:3], v[3:])
                    except ValueError:
                        pose = None
            color, dpath = self.root / parts[0], self.root / depth[j][1][0]
            gone = next((p for p in (color, dpath) if not p.is_file()), None)
            if gone is not None:  # the list is the likelier culprit than the folder: say both (loading skips it)
                log.warning("%s: frame t=%.6f lists %s, which is not a file",
                            rgb_path if gone is color else depth_path, t, gone)
            refs.append(FrameRef(stem=color.stem, color=color, depth=dpath, pose=pose,
                                 pose_source=f"{gt_path} (t={t:.6f})"))
        if unmatched:  # as TUM's associate.py, but said: a list cut short or a wrong stamp shows here
            log.warning("%s: %d of %d colour frames have no depth within %.3f s in %s (first t=%.6f): skipped",
                        rgb_path, len(unmatched), len(rgb), self.max_dt, depth_path, unmatched[0])
        return refs
