"""One run per output folder: a lock a live run holds, recognised as stale once its process is gone, and the
check that a folder holding a finished run of another dataset or config is replaced only on request."""
from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import time
from pathlib import Path
from typing import Callable, Iterator, Optional

import yaml

from ..errors import DataError

LOCK = "run.lock"
log = logging.getLogger("onlinepg_ti")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def _holder(path: Path) -> Optional[dict]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # torn or unreadable: the writer died while writing it


@contextlib.contextmanager
def run_lock(out_dir: Path) -> Iterator[None]:
    """Hold ``out_dir/run.lock`` for the body. A lock whose process is gone on this host is taken over with a
    warning; a live one, or one from another host (its process cannot be checked), is a DataError."""
    path = Path(out_dir) / LOCK
    me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            h = _holder(path)
            if h is not None and h.get("host") != me["host"]:
                raise DataError(path, f"a run on host {h.get('host')} (pid {h.get('pid')}, started "
                                      f"{h.get('started')}) holds this folder; if it is no longer running, "
                                      f"delete {path}") from None
            if h is not None and isinstance(h.get("pid"), int) and _alive(h["pid"]) and h["pid"] != me["pid"]:
                raise DataError(path, f"another run (pid {h['pid']}, started {h.get('started')}) is writing "
                                      "this folder; wait for it or choose another --out") from None
            log.warning("%s: taking over the lock of a run that is gone (%s)", path,
                        f"pid {h.get('pid')}" if h else "unreadable")
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        break
    else:
        raise DataError(path, "could not take the lock (another run took it first)")
    try:
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            if (_holder(path) or {}).get("pid") == me["pid"]:
                path.unlink()


def finished_run(out_dir: Path, dataset: str, settings: dict,
                 upgrade: Optional[Callable[[dict], dict]] = None) -> Optional[str]:
    """None where ``out_dir`` holds no finished run (config.yaml and timings.json, no PARTIAL.json); else ""
    for a finished run of ``dataset`` with ``settings``, or what differs. ``upgrade`` rewrites the saved
    settings as the running version writes them (``config.upgraded``: renamed keys), before they are compared."""
    out_dir = Path(out_dir)
    cfg_path = out_dir / "config.yaml"
    if not cfg_path.exists() or not (out_dir / "timings.json").exists() or (out_dir / "PARTIAL.json").exists():
        return None
    try:
        old = yaml.safe_load(cfg_path.read_text()) or {}
    except (OSError, yaml.YAMLError):
        old = {}
    was = (old.pop("run", None) or {}).get("dataset")
    if upgrade is not None:
        old = upgrade(old)
    now = str(Path(dataset).resolve())
    changed = sorted(f"{sec}.{k}" for sec in set(settings) | set(old)
                     for k in set((settings.get(sec) or {})) | set((old.get(sec) or {}))
                     if (settings.get(sec) or {}).get(k) != (old.get(sec) or {}).get(k))
    if was != now:
        return f"a finished run of another dataset ({was})"
    if changed:
        more = ", ..." if len(changed) > 5 else ""
        return "a finished run with other settings (" + ", ".join(changed[:5]) + more + ")"
    return ""


def check_replace(out_dir: Path, dataset: str, settings: dict, overwrite: bool,
                  upgrade: Optional[Callable[[dict], dict]] = None) -> None:
    """A folder holding a finished run of another dataset or other settings is replaced only with
    ``overwrite``; the same run again, or a partial one, goes ahead."""
    why = None if overwrite else finished_run(out_dir, dataset, settings, upgrade)
    if why:
        raise DataError(Path(out_dir), f"holds {why}; pass --overwrite to replace it, or choose another --out")
