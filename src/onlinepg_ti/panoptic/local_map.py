"""The local consistent map stage of a run: keyframes -> segments -> window clustering -> local grids.

``observe`` (stage #1, with the keyframe's preprocessing) lifts a keyframe's masks to 3D segments and pools
its pixels; when the sliding window moves, ``LocalMapStage`` clusters the window and builds its local grids
(stage #3). Each window's figures go to ``windows`` (written as windows.json): segments, instances, dropped
masks, seconds per step, voxels, and what ``score_window`` adds (the run's: with ground truth, the purity and
coverage of the raw segments and of the clustered instances, ``eval/local.py``). ``on_local_map`` receives each
window's local grids: the run fuses them into the global map there (``global_map.py``).
"""
from __future__ import annotations

import json
import time
from typing import Callable, Dict, List, Optional

import numpy as np

from ..config import Config
from ..memory import array_mb
from .clustering import LocalInstances, cluster_window
from .grids import LocalGrid, build_local_grid
from .segments import KeyframeObservation, observe_keyframe
from .window import SlidingWindow


def attach_gaussians(segments: List, keyframe_tag: np.ndarray, mask_tag: np.ndarray) -> None:
    """Give each segment the indices of the Gaussians the mapper inserted from its (keyframe, mask id)."""
    code = (keyframe_tag.astype(np.int64) << 32) | (mask_tag.astype(np.int64) & 0xFFFFFFFF)
    order = np.argsort(code, kind="stable")
    sorted_code = code[order]
    for s in segments:
        c = (np.int64(s.keyframe) << 32) | np.int64(s.mask_id)
        a, b = np.searchsorted(sorted_code, c), np.searchsorted(sorted_code, c, side="right")
        s.gaussians = order[a:b]


class LocalMapStage:
    def __init__(self, cfg: Config, score_window: Optional[Callable[[LocalInstances], dict]] = None,
                 on_local_map: Optional[Callable[[List[KeyframeObservation], LocalInstances, LocalGrid],
                                                 Optional[dict]]] = None,
                 gaussian_tags: Optional[Callable[[], tuple]] = None):
        self.clustering, self.grid = cfg.clustering, cfg.grid
        self.window = SlidingWindow(cfg.window.size, cfg.window.step)
        self.score_window = score_window
        self.on_local_map = on_local_map
        self.gaussian_tags = gaussian_tags  # () -> (keyframe tag, mask id tag) of the live Gaussians
        self.windows: List[dict] = []
        self.once = cfg.fusion.feature_keyframes == "new"
        self.feature_samples = cfg.matching.feature_samples  # z's voxels: all F_l is read for, with ``once``
        self.fused_upto = -1  # the last keyframe (ordinal) a window's grids carried to the global map

    def observe(self, keyframe: int, frame, priors) -> KeyframeObservation:
        return observe_keyframe(keyframe, frame, priors, self.clustering, self.grid)

    def push(self, obs: KeyframeObservation) -> float:
        """Add a keyframe's observation; clusters when the window moves. Returns the seconds spent clustering."""
        win = self.window.push(obs)
        return self._build(win) if win is not None else 0.0

    def flush(self) -> float:
        win = self.window.flush()
        return self._build(win) if win is not None else 0.0

    def release(self) -> None:
        """Free the window's observations (their per-keyframe features) once its last window is built: the end
        of a run, whose output layer then has their memory."""
        self.window.items.clear()

    def _build(self, win: List[KeyframeObservation]) -> float:
        t0 = time.perf_counter()
        if self.gaussian_tags is not None:
            attach_gaussians([s for o in win for s in o.segments], *self.gaussian_tags())
        inst = cluster_window(win, self.clustering, self.grid.voxel_size)
        t1 = time.perf_counter()
        new = sum(o.keyframe > self.fused_upto for o in win) if self.once else 0
        grid = build_local_grid(win, inst, self.grid.voxel_size, new, self.feature_samples if self.once else None)
        self.fused_upto = max(self.fused_upto, max(o.keyframe for o in win))
        t2 = time.perf_counter()
        row = {"window": len(self.windows), "keyframes": [o.frame_index for o in win],
               "segments": len(inst.segments), "instances": inst.n_instances, "dropped": int(inst.dropped.sum()),
               "voxels": len(grid), "cluster_s": round(t1 - t0, 4), "local_grid_s": round(t2 - t1, 4),
               "steps_s": {k: round(v, 4) for k, v in inst.seconds.items()},
               "memory_mb": {"observations": array_mb(win), "local_grid": array_mb(grid)}}
        if self.gaussian_tags is not None:
            row["gaussians"] = int(sum(len(s.gaussians) for s in inst.segments))
        if self.score_window is not None:
            row.update(self.score_window(inst))
        if self.on_local_map is not None:  # the local-to-global fusion; its figures join the window's row
            row.update(self.on_local_map(win, inst, grid) or {})
        self.windows.append(row)
        return t2 - t0

    # -- checkpoints: the window is rebuilt by re-observing its keyframes --------------------------------
    def state(self) -> dict:
        w = self.window
        return {"frames": [o.frame_index for o in w.items], "keyframes": [o.keyframe for o in w.items],
                "added": w.added, "since_move": w.since_move, "windows": self.windows,
                "fused_upto": self.fused_upto}

    def restore(self, state: dict, observations: List[KeyframeObservation]) -> None:
        w = self.window
        w.items.clear()
        w.items.extend(observations)
        w.added, w.since_move = int(state["added"]), int(state["since_move"])
        self.windows = list(state["windows"])
        self.fused_upto = int(state.get("fused_upto", -1))

    def state_dict(self) -> Dict[str, np.ndarray]:
        return {"state": np.array(json.dumps(self.state()))}

    def load_state(self, d: Dict[str, np.ndarray], observe_again: Callable[[int, int], KeyframeObservation]) -> None:
        """Restore a ``state_dict``; ``observe_again(frame index, keyframe)`` observes a window keyframe again."""
        if "state" not in d:
            return
        st = json.loads(str(d["state"]))
        self.restore(st, [observe_again(int(i), int(kf)) for i, kf in zip(st["frames"], st["keyframes"])])
