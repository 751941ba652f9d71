"""A run as a session: the stages (``stages.py``) driven keyframe by keyframe, checkpointed as the dict of
their states, and the outputs and timings written at the end (``outputs.py``)."""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Callable, Dict, Optional

import numpy as np

from ..config import Config, dump_config, upgraded
from ..errors import DataError
from ..io.groundtruth import find_ground_truth
from .checkpoint import CHECKPOINT, nest, part, read_checkpoint, write_checkpoint
from .records import RunLog, RunResult
from .stages import GlobalMapStage, MapperStage, Readers

log = logging.getLogger("onlinepg_ti")


class StoppedAtPrior(Exception):
    """A keyframe's prior file is bad and ``input.bad_priors = stop``: ``error`` names it."""

    def __init__(self, error: DataError):
        super().__init__(str(error))
        self.error = error


class Session:
    """One run's stages and log. ``keyframe(step)`` runs stages #1-#4 for a keyframe; ``state_dict`` /
    ``load_state`` are the checkpoint; ``finish`` flushes the last window (the outputs are ``outputs.py``'s)."""

    def __init__(self, dataset: str, out_dir: Path, cfg: Config, gt: Optional[str], evaluate: bool, viewer=None):
        self.cfg, self.out_dir, self.viewer = cfg, out_dir, viewer
        self.t_start = time.perf_counter()
        self.readers = Readers(dataset, cfg, out_dir)
        self.method = cfg.fusion.method
        if self.method == "onlinepg" and not self.readers.priors.exists:
            log.info("no priors in %s: the grid is fused from the depth alone (fusion.method = reference)",
                     self.readers.priors_dir)
            self.method = "reference"
        self.global_map = GlobalMapStage(cfg, self.method)
        self.mapper = MapperStage(cfg) if cfg.mapping.enabled else None
        self.gt_dir = gt or (dataset if find_ground_truth(dataset) else None)
        self.log = RunLog()
        self.gt_things = None
        self.local = self._local_map(evaluate) if self.readers.priors.exists else None

    def _local_map(self, evaluate: bool):
        """Stage #3, whose windows go to stage #4 (``_on_window``); with a GT, scored per window (not timed)."""
        from ..panoptic.local_map import LocalMapStage

        gt_vox = None
        if self.gt_dir and evaluate:
            from ..eval.local import gt_voxel_instances
            from ..io.groundtruth import read_ground_truth

            vs = self.cfg.grid.voxel_size
            try:
                g = read_ground_truth(self.gt_dir)
                gt_vox = gt_voxel_instances(g.points, g.instance, vs)
                thing = (g.semantic >= 0) & ~g.stuff[np.maximum(g.semantic, 0)]
                self.gt_things = gt_voxel_instances(g.points, np.where(thing, g.instance, -1), vs)
            except DataError as exc:  # reported again (and decided on) by the evaluation at the end
                log.warning("window scores skipped: %s", exc)
        score_window = None
        if gt_vox is not None:
            from ..eval.local import window_scores

            score_window = lambda inst: window_scores(inst, *gt_vox)  # noqa: E731
        m = self.mapper.mapper if self.mapper is not None else None
        tags = (lambda: (m.store.tag("keyframe"), m.store.tag("mask_id"))) if m is not None else None
        return LocalMapStage(self.cfg, score_window, on_local_map=self._on_window if self.method == "onlinepg" else None,
                             gaussian_tags=tags)

    def _on_window(self, win, inst, grid) -> dict:
        """Stage #4, once per window (called by stage #3 when its window moves)."""
        gm = self.global_map
        row = gm.fuse_window(win, grid)
        if self.viewer is not None:
            from .outputs import view_window

            view_window(self.viewer, gm.fusion, self.readers.text, win)
        self.log.timer.add("fuse", row["fuse_s"])
        if self.gt_things is not None:  # the global instances so far against the GT objects (not timed)
            from ..eval.local import global_map_diagnostics

            f = gm.fusion
            r = f.sorted_rows[:f.n]
            row["global_instances"] = global_map_diagnostics(f.sorted_keys[:f.n], f.T[r], *self.gt_things)
        return row

    @property
    def keyframes(self):
        return self.readers.keyframes

    def elapsed(self) -> float:
        return self.log.wall_before + time.perf_counter() - self.t_start

    # -- one keyframe ------------------------------------------------------------------------------------
    def keyframe(self, step: int) -> None:
        """Stages #1-#4 for keyframe ``step``. A bad prior file (``input.bad_priors = error``) raises its
        DataError (as ``StoppedAtPrior``) before the keyframe changes anything."""
        rd, lg, timer, mp = self.readers, self.log, self.log.timer, self.mapper
        i = rd.keyframes[step]
        if self.viewer is not None:
            from .outputs import view_frames

            view_frames(self.viewer, rd.seq, i)
        t0 = time.perf_counter()
        frame = rd.frame(i, "keyframe", lg)
        if frame is not None:
            try:
                pri = rd.read_priors(frame, lg)
            except DataError as exc:
                raise StoppedAtPrior(exc) from None
            if step + 1 < len(rd.keyframes):
                rd.prefetch(rd.keyframes[step + 1])  # read while this keyframe is optimised
            t_ins = time.perf_counter()
            if mp is not None:
                mp.insert(frame, pri)
            t1 = time.perf_counter()
            timer.add("preprocess", t1 - t0)
            if mp is not None:
                mp.optimize()
            t2 = time.perf_counter()
            timer.add("optimize", t2 - t1)
            self.global_map.observe(frame, pri)
            t3 = time.perf_counter()
            timer.add("fuse", t3 - t2)
            if self.local is not None:
                obs = self.local.observe(lg.n_kf, frame, pri)  # 3D segment initialisation: stage #1
                timer.add("preprocess", time.perf_counter() - t3)
                timer.add("cluster", self.local.push(obs))
            if mp is not None:
                lg.keyframes.append(mp.record(i, t1 - t_ins, t2 - t1))
            lg.n_kf += 1
            lg.n_kf_priors += pri is not None and pri.dim is not None
            if self.viewer is not None:
                self.viewer.frame(frame, pri.masks if pri is not None else None)
                if mp is not None:
                    m = mp.mapper
                    prm = m.store.params()
                    self.viewer.gaussians(frame.index, prm.means, prm.colors,
                                          m.store.tag("keyframe") == len(m.keyframes) - 1)
        if mp is not None and self.cfg.mapping.insert.every > 0:
            with timer("preprocess"):
                mp.insert_gap_frames(rd, i, lg)
        lg.next_step = step + 1

    def frames_through(self, step: int) -> int:
        """Frames of the stream up to the next keyframe after ``step`` (what FPS counts)."""
        return min(self.keyframes[step] + self.cfg.mapping.keyframe_every, len(self.readers.seq))

    def finish(self) -> None:
        """The last window (its fusion is counted in #4 by the callback) and windows.json; a warning when a
        priors folder had nothing for the keyframes."""
        from ..io.outputs import write_json

        lg, rd = self.log, self.readers
        if self.local is not None:
            lg.timer.add("cluster", self.local.flush())
            self.local.release()
            write_json(self.out_dir / "windows.json", self.local.windows)
        if rd.priors.exists and lg.n_kf and not lg.n_kf_priors:
            have = sorted(rd.priors.available_stems())[:3]
            want = [rd.seq.refs[i].stem for i in rd.keyframes[:3]]
            msg = (f"{rd.priors_dir} has priors, but none for the keyframes: keyframe stems look like {want}, "
                   f"prior files like {have}; everything was mapped for geometry only")
            log.warning(msg)
            lg.warnings.append(msg)

    # -- checkpoints -------------------------------------------------------------------------------------
    def state_dict(self) -> Dict[str, np.ndarray]:
        d = {**self.global_map.state_dict(), **nest("loop", self.log.state_dict(self.elapsed()))}
        if self.local is not None:
            d.update(nest("local", self.local.state_dict()))
        if self.mapper is not None:
            d.update(nest("mapper", self.mapper.state_dict()))
        return d

    def load_state(self, d: Dict[str, np.ndarray]) -> None:
        """Restore ``state_dict``; the keyframe images are re-read from the stream."""
        self.global_map.load_state(d)
        if self.mapper is not None:
            self.mapper.load_state(part(d, "mapper"), self.readers.seq)
        if self.local is not None:
            rd = self.readers

            def observe_again(i: int, kf: int):
                f = rd.seq.load(i)
                return self.local.observe(kf, f, rd.priors_of(f, *f.depth.shape))

            self.local.load_state(part(d, "local"), observe_again)
        self.log = RunLog.from_state(part(d, "loop"))

    def save(self, path: Path) -> None:
        write_checkpoint(path, self.cfg, self.state_dict())

    def resume(self, path: Path) -> None:
        self.load_state(read_checkpoint(path, self.cfg))


def run(dataset: str, out: str, cfg: Config, gt: Optional[str] = None, evaluate: bool = True,
        progress: Optional[Callable[[int, int, dict], None]] = None, command: Optional[list] = None,
        checkpoint_every: int = 0, resume: bool = False, overwrite: bool = False, viewer=None) -> RunResult:
    """Map ``dataset`` into ``out``. Bad priors either stop the run (after saving what was mapped) or are
    skipped (``input.bad_priors = skip``); unreadable frames are always skipped with a warning. The run holds
    ``out``'s lock; a folder with a finished run of another dataset or config needs ``overwrite``. ``viewer``:
    a ``viewer.RerunViewer`` the run logs into as it goes (it reads the run's state, changes nothing)."""
    import yaml

    from ..io.run_folder import check_replace, run_lock

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    with run_lock(out_dir):
        if not resume:
            check_replace(out_dir, dataset, yaml.safe_load(yaml.safe_dump(cfg.to_dict())), overwrite, upgraded)
        try:
            return _run(dataset, out_dir, cfg, gt, evaluate, progress, command, checkpoint_every, resume, viewer)
        finally:
            if viewer is not None:
                viewer.close()


def _run(dataset: str, out_dir: Path, cfg: Config, gt: Optional[str], evaluate: bool,
         progress: Optional[Callable[[int, int, dict], None]], command: Optional[list], checkpoint_every: int,
         resume: bool, viewer=None) -> RunResult:
    from .outputs import evaluate_outputs, write_outputs

    (out_dir / "PARTIAL.json").unlink(missing_ok=True)
    ck_path = out_dir / CHECKPOINT
    dump_config(cfg, out_dir / "config.yaml", extra={"run": {"dataset": str(Path(dataset).resolve()),
                                                            "command": command or []}})
    s = Session(dataset, out_dir, cfg, gt, evaluate, viewer)
    n = len(s.keyframes)
    if resume and ck_path.exists():
        s.resume(ck_path)
        log.info("resuming after keyframe %d of %d from %s", s.log.next_step, n, ck_path)
    elif resume:
        log.warning("--resume: no %s in %s, starting from the beginning", CHECKPOINT, out_dir)
    try:
        error, step = _keyframes(s, n, ck_path, checkpoint_every, progress, viewer)
    finally:
        s.readers.close()
    if error is None:
        s.finish()
    result = write_outputs(s, error, step)
    if error is not None:
        raise error
    ck_path.unlink(missing_ok=True)  # the outputs are complete; the checkpoint is large and now stale
    return evaluate_outputs(s, result, evaluate)


def _keyframes(s: "Session", n: int, ck_path: Path, checkpoint_every: int, progress, viewer):
    """The keyframe loop from ``s.log.next_step``: (the DataError that stopped it or None, the last step)."""
    error: Optional[DataError] = None
    step = s.log.next_step
    for step in range(s.log.next_step, n):
        try:
            s.keyframe(step)
        except StoppedAtPrior as stop:  # checkpointed where it stopped, to retry this keyframe on --resume
            s.save(ck_path)
            exc = stop.error
            error = DataError(exc.path, f"{exc.problem}. The run stopped at keyframe {step + 1} of {n} and saved "
                                        "its state: fix the file and rerun with --resume to continue from there "
                                        "(or add --set input.bad_priors=skip to map that keyframe for geometry only)")
            break
        if checkpoint_every and s.log.next_step % checkpoint_every == 0 and s.log.next_step < n:
            s.save(ck_path)
        fps = s.frames_through(step) / max(s.elapsed(), 1e-9)
        if viewer is not None:
            viewer.stats(s.keyframes[step], s.log.stages, fps)
        if progress:
            info = {"FPS": f"{fps:.2f}", "voxels": s.global_map.fusion.n}
            if s.mapper is not None:
                info["Gaussians"] = len(s.mapper.mapper)
            progress(step + 1, n, info)
    return error, step
