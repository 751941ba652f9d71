"""``onlinepg-ti batch``: many scenes, one Ray task each (the optional ``[batch]`` extra, ``ray``).

Each scene runs as ``onlinepg-ti run SCENE --out OUT/NAME`` in a fresh Ray worker process (``max_calls=1``),
so every scene has its own Taichi runtime and gives its memory back when it ends; a task asks for
``--cpus-per-scene`` CPUs (Taichi's CPU threads are held to that many) and ``--gpus-per-scene`` GPUs. Without
``--address`` a local Ray is started on this machine and stopped at the end; with it the batch joins that
cluster (every node needs the package installed and OUT on a shared filesystem).

A scene whose folder already holds a finished run of it with the same settings is skipped (its figures are
read back); a scene that fails (bad data, a crash) is reported with its one-line error and the others go on;
a worker that dies is retried ``max_retries`` times. At the end ``OUT/summary.json`` and ``summary.csv`` hold
one row per scene and the mean over the scenes with figures, the table ``eval`` prints.
"""
from __future__ import annotations

import contextlib
import io
import os
from pathlib import Path
from typing import Callable, List, Optional, Sequence

from .errors import DataError, OnlinePGError

KEYS = ("mIoU", "mAcc", "PRQ_T", "PRQ_S")
MAX_RETRIES = 2  # a worker killed (out of memory, node lost) is retried; an error in the run is not


def _import_ray():
    try:
        import ray
    except ImportError:
        raise OnlinePGError("batch needs the batch extra: pip install 'onlinepg-ti[batch]' (ray)") from None
    return ray


def read_scene_list(path) -> List[str]:
    """Scenes from a text file, one per line; blank lines and ``#`` comments skipped, relative paths taken
    from the file's folder."""
    from .io.frame import read_text

    path = Path(path)
    out = []
    for line in read_text(path, "scene list").splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            p = Path(line)
            out.append(str(p if p.is_absolute() else path.parent / p))
    if not out:
        raise DataError(path, "lists no scenes")
    return out


def scene_names(scenes: Sequence[str]) -> List[str]:
    """A run folder name per scene: its folder name, with ``-2``, ``-3`` ... where two scenes share one."""
    seen: dict = {}
    names = []
    for s in scenes:
        base = Path(s).resolve().name or "scene"
        seen[base] = seen.get(base, 0) + 1
        names.append(base if seen[base] == 1 else f"{base}-{seen[base]}")
    return names


def run_figures(run_dir: Path) -> dict:
    """What a finished run folder holds for the summary: the mean metrics (if evaluated), FPS and wall time."""
    import json

    row = {}
    t = run_dir / "timings.json"
    if t.exists():
        tj = json.loads(t.read_text())
        row.update(fps=tj.get("fps"), wall_s=tj.get("wall_s"))
    m = run_dir / "metrics.json"
    if m.exists():
        mean = json.loads(m.read_text()).get("mean") or {}
        row.update({k: mean.get(k) for k in KEYS})
    return row


def run_one(scene: str, run_dir: str, argv: Sequence[str], threads: int, main: Callable[[List[str]], int]) -> dict:
    """One scene, in the worker: the CLI's ``run`` (``main``, the CLI entry the caller passes, so this layer does
    not import the CLI above it); returns its status, figures or its one-line error."""
    os.environ["ONLINEPG_TI_THREADS"] = str(max(1, int(threads)))
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            code = main(["run", scene, "--out", run_dir, *argv])
        except SystemExit as exc:  # argparse
            code = int(exc.code or 2)
        except Exception as exc:  # a crash: reported, the other scenes go on
            return {"status": "failed", "error": f"{type(exc).__name__}: {exc}".splitlines()[0]}
    if code != 0:
        lines = [l for l in err.getvalue().splitlines() if l.strip().startswith("error")]
        last = lines[-1] if lines else (err.getvalue().strip().splitlines() or [f"exit {code}"])[-1]
        return {"status": "failed", "error": last.strip()}
    return {"status": "done", **run_figures(Path(run_dir))}


def mean_row(rows: List[dict]) -> dict:
    out = {"scene": "mean", "status": f"{sum(r['status'] != 'failed' for r in rows)} of {len(rows)}"}
    for k in KEYS + ("fps",):
        v = [r[k] for r in rows if r.get(k) is not None]
        out[k] = round(sum(v) / len(v), 2) if v else None
    return out


def write_summary(out: Path, rows: List[dict]) -> None:
    import csv

    from .io.atomic import atomic_write_text
    from .io.outputs import write_json

    mean = mean_row(rows)
    write_json(out / "summary.json", {"scenes": rows, "mean": mean})
    cols = ["scene", "status", *KEYS, "fps", "wall_s", "error"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for r in rows + [mean]:
        w.writerow(r)
    atomic_write_text(out / "summary.csv", buf.getvalue())


def format_summary(rows: List[dict]) -> str:
    fmt = lambda v: "-" if v is None else f"{v:.2f}"
    lines = [f"{'scene':<28}{'status':>9}" + "".join(f"{k:>9}" for k in KEYS + ("fps",)), "-" * 82]
    for r in rows + [mean_row(rows)]:
        lines.append(f"{str(r['scene'])[:28]:<28}{r['status']:>9}" + "".join(f"{fmt(r.get(k)):>9}"
                                                                         for k in KEYS + ("fps",)))
    for r in rows:
        if r.get("error"):
            lines.append(f"{r['scene']}: {r['error']}")
    return "\n".join(lines)


def batch(scenes: Sequence[str], out: str, config_files: Sequence[str] = (), overrides: Sequence[str] = (),
          address: Optional[str] = None, cpus_per_scene: float = 1, gpus_per_scene: float = 0,
          arch: Optional[str] = None, progress: Optional[Callable[[int, int, dict], None]] = None,
          *, main: Callable[[List[str]], int]) -> List[dict]:
    """Run ``scenes`` (module docstring), each through the CLI entry ``main`` (``onlinepg_ti.cli.main``, passed in
    by the CLI so that this module does not import it); returns the summary rows (also written to OUT)."""
    import yaml

    from .config import load_config, upgraded
    from .io.run_folder import finished_run

    ray = _import_ray()
    if cpus_per_scene <= 0 or gpus_per_scene < 0:
        raise OnlinePGError("--cpus-per-scene must be > 0 and --gpus-per-scene >= 0")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    argv = [a for f in config_files for a in ("--config", f)] + [a for o in overrides for a in ("--set", o)]
    if arch:
        argv += ["--arch", arch]
    cfg = load_config(list(config_files), list(overrides))
    if arch:
        cfg.runtime.arch = arch
    settings = yaml.safe_load(yaml.safe_dump(cfg.to_dict()))
    rows, todo = [], []
    for scene, name in zip(scenes, scene_names(scenes)):
        run_dir = out_dir / name
        row = {"scene": name, "path": str(scene)}
        if not Path(scene).is_dir():
            row.update(status="failed", error=f"{scene}: not a folder")
        elif finished_run(run_dir, scene, settings, upgraded) == "":
            row.update(status="skipped", **run_figures(run_dir))
        else:
            todo.append(len(rows))
        rows.append(row)
    if todo:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=max(os.cpu_count() or 1, int(cpus_per_scene + 0.999)), include_dashboard=False,
                     log_to_driver=False)
    try:
        task = ray.remote(max_calls=1, max_retries=MAX_RETRIES, retry_exceptions=False)(run_one).options(
            num_cpus=cpus_per_scene, num_gpus=gpus_per_scene)
        pending = {task.remote(rows[k]["path"], str(out_dir / rows[k]["scene"]), argv,
                               max(1, int(cpus_per_scene)), main): k for k in todo}
        done = len(rows) - len(todo)
        if progress:
            progress(done, len(rows), {"failed": 0})
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            k = pending.pop(ready[0])
            try:
                rows[k].update(ray.get(ready[0]))
            except ray.exceptions.RayError as exc:  # the worker died MAX_RETRIES + 1 times
                rows[k].update(status="failed", error=f"worker lost: {str(exc).splitlines()[0]}")
            done += 1
            if progress:
                progress(done, len(rows), {"failed": sum(r.get("status") == "failed" for r in rows)})
    finally:
        if todo:
            ray.shutdown()  # stops the local Ray this batch started; leaves a joined cluster running
    for r in rows:
        r.pop("path", None)
    write_summary(out_dir, rows)
    return rows
