"""What a run accumulates besides its stages' maps: seconds per stage, one record per mapped keyframe,
warnings and degraded frames, and where the keyframe loop stands (all checkpointed with the stages)."""
from __future__ import annotations

import json
import logging
import resource
import time
from contextlib import contextmanager
from dataclasses import astuple, dataclass, field, fields
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

log = logging.getLogger("onlinepg_ti")
STAGES = ("preprocess", "optimize", "cluster", "fuse")


def peak_rss_mb() -> float:
    """This process's peak resident memory in MiB. Linux: VmHWM of /proc/self/status, because getrusage's
    ru_maxrss of a process started by fork + exec also counts the parent's resident memory at the fork
    (a run launched by a 5 GB parent reported 5 GB)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class StageTimer:
    """Seconds per stage (``STAGES``) over the run: ``with timer("optimize"): ...`` adds a block's time,
    ``add`` a time measured elsewhere (a window's fusion inside the clustering's callback)."""

    def __init__(self, seconds: Dict[str, float] = None):
        self.seconds = {s: 0.0 for s in STAGES}
        self.seconds.update(seconds or {})

    def add(self, stage: str, seconds: float) -> None:
        self.seconds[stage] += seconds

    @contextmanager
    def __call__(self, stage: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(stage, time.perf_counter() - t0)


@dataclass
class KeyframeRecord:
    """One mapped keyframe, a row of timings.json's ``per_keyframe``."""

    frame: int
    insert_s: float
    optimize_s: float
    gaussians: int
    touching: int  # Gaussians touching one of the keyframe's views
    optimised: int  # those its iterations after the first worked on (mapping.cull.occlusion)
    pairs_per_render: float  # the mean tile-Gaussian pairs of its renders (the compositing load)
    renders: int
    behind: int  # Gaussians a view left out as hidden behind its observed depth (mean over its views)
    map_wide_s: float  # seconds of its optimisation in the steps that walk the whole map (-1 if unknown)

    @classmethod
    def from_row(cls, row: Sequence[float]) -> "KeyframeRecord":
        """From a checkpoint's float row; an older checkpoint's missing columns read as unknown (-1)."""
        row = list(row) + [-1.0] * (len(fields(cls)) - len(row))
        return cls(*row)

    def row(self) -> List[float]:
        return [float(v) for v in astuple(self)]

    def summary(self) -> dict:
        return {"frame": int(self.frame), "insert_s": round(self.insert_s, 4), "optimize_s": round(self.optimize_s, 4),
                "gaussians": int(self.gaussians), "touching": int(self.touching), "optimised": int(self.optimised),
                "pairs_per_render": round(self.pairs_per_render), "renders": int(self.renders),
                "behind": int(self.behind), "map_wide_s": round(self.map_wide_s, 4)}


@dataclass
class RunLog:
    """The keyframe loop's own state: the next keyframe (step), keyframes mapped and with priors, the wall time
    of earlier (interrupted) processes of this run, stage seconds, records, warnings and degraded frames."""

    next_step: int = 0
    n_kf: int = 0
    n_kf_priors: int = 0
    wall_before: float = 0.0
    timer: StageTimer = field(default_factory=StageTimer)
    warnings: List[str] = field(default_factory=list)
    keyframes: List[KeyframeRecord] = field(default_factory=list)
    # frames mapped with less than they should have (no priors, half of them, skipped): frame, file, reason
    degraded: List[dict] = field(default_factory=list)

    @property
    def stages(self) -> Dict[str, float]:
        return self.timer.seconds

    def degrade(self, frame: int, path, reason: str) -> None:
        """Name a degraded frame: a warning now, a row of ``timings.json``'s ``degraded`` at the end."""
        log.warning("frame %d degraded: %s: %s", frame, path, reason)
        self.degraded.append({"frame": int(frame), "file": str(path), "reason": reason})

    def state_dict(self, wall: float) -> Dict[str, np.ndarray]:
        return {"ints": np.array([self.next_step, self.n_kf, self.n_kf_priors], np.int64),
                "stages": np.array([self.stages[s] for s in STAGES], np.float64),
                "wall": np.array(wall, np.float64), "warnings": np.array(self.warnings, dtype=str),
                "degraded": np.array(json.dumps(self.degraded)),
                "kf_times": np.array([k.row() for k in self.keyframes], np.float64).reshape(-1, len(fields(KeyframeRecord)))}

    @classmethod
    def from_state(cls, d: Dict[str, np.ndarray]) -> "RunLog":
        ints = d["ints"]
        out = cls(int(ints[0]), int(ints[1]), int(ints[2]), float(d["wall"]),
                  StageTimer({s: float(v) for s, v in zip(STAGES, d["stages"])}))
        out.warnings = [str(w) for w in d["warnings"]]
        out.degraded = json.loads(str(d["degraded"])) if "degraded" in d else []
        out.keyframes = [KeyframeRecord.from_row(r) for r in np.asarray(d["kf_times"]).tolist()]
        return out


@dataclass
class RunResult:
    out: Path
    frames: int
    keyframes: int
    keyframes_with_priors: int
    voxels: int
    instances: int
    timings: dict
    metrics: Optional[dict] = None
    partial: bool = False
    warnings: list = field(default_factory=list)
    quality: Optional[dict] = None
    degraded: list = field(default_factory=list)  # timings.json's ``degraded``
