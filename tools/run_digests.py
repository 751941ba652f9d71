"""Digests of one small run's outputs, to show that a change of structure changes no output bit.

    python tools/run_digests.py [--out tests/run_digests.json]

renders the test suite's small `realistic` scene, runs ``onlinepg-ti run`` on it with mapping (``RUN_ARGS``:
a short schedule, several windows), and records SHA-256 digests of the arrays of grid.npz, map_tags.npz and
instance_features.npz, of the Gaussian map (map.ply) and of instances.json and the metrics, with the
machine and packages they were made on (float sums may differ in the last bit elsewhere).
``tests/test_run_digests.py`` reruns the same run and compares. Regenerate the file at the commit before a
refactor; after it, the test proves the outputs are the same bit for bit.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import platform
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

RUN_ARGS = ["--set", "mapping.keyframe_every=5", "--set", "mapping.render_scale=0.25", "--set", "mapping.iterations=6",
            "--set", "mapping.history_keyframes=2", "--set", "mapping.quality_views=0", "--set", "window.size=4",
            "--set", "window.step=2"]
SCENE = dict(scene="small", noise="realistic", seed=3, frames=40, dim=24, prior_every=5)


def fingerprint() -> dict:
    import numpy
    import scipy
    import taichi

    cpu = ""
    try:
        cpu = next(l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"machine": platform.machine(), "cpu": cpu, "python": platform.python_version(),
            "numpy": numpy.__version__, "scipy": scipy.__version__, "taichi": ".".join(map(str, taichi.__version__))}


def digests(run: Path) -> dict:
    import numpy as np

    out = {}
    for name in ("grid.npz", "map_tags.npz", "instance_features.npz"):
        with np.load(run / name) as z:
            for k in sorted(z.files):
                a = np.ascontiguousarray(z[k])
                out[f"{name}:{k}"] = hashlib.sha256(str((a.dtype.str, a.shape)).encode() + a.tobytes()).hexdigest()
    out["map.ply"] = hashlib.sha256((run / "map.ply").read_bytes()).hexdigest()
    out["instances.json"] = hashlib.sha256((run / "instances.json").read_bytes()).hexdigest()
    metrics = json.loads((run / "metrics.json").read_text())
    out["metrics"] = hashlib.sha256(json.dumps(metrics, sort_keys=True).encode()).hexdigest()
    return out


def render_scene(dest: Path) -> Path:
    from onlinepg_ti import backend
    from onlinepg_ti.synth import SynthOptions, synthesize

    backend.init("cpu")
    synthesize(dest, SynthOptions(**SCENE))
    return dest


def run_once(scene: Path, out: Path) -> dict:
    from onlinepg_ti.cli import main

    code = main(["run", str(scene), "--out", str(out), "--overwrite", *RUN_ARGS])
    if code != 0:
        raise SystemExit(f"run exited {code}")
    return digests(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "tests" / "run_digests.json"))
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        scene = render_scene(Path(tmp) / "scene")
        got = run_once(scene, Path(tmp) / "run")
    import subprocess

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    Path(args.out).write_text(json.dumps({"commit": commit, "fingerprint": fingerprint(), "digests": got},
                                         indent=1) + "\n")
    print(f"wrote {args.out}: {len(got)} digests at {commit[:10]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
