"""``run --viewer``: a tiny run recorded to an .rrd and read back with Rerun's own reader (entities, their
counts, the frame timeline), the outputs unchanged by logging, and viewers that cannot start."""
from __future__ import annotations

import collections
import json
import os
import stat
import time

import numpy as np
import pytest

from fixtures import run_cli

FAST = ["--set", "mapping.keyframe_every=5", "--set", "mapping.render_scale=0.25", "--set", "mapping.iterations=4",
        "--set", "mapping.history_keyframes=2", "--set", "mapping.quality_views=0", "--set", "window.size=4",
        "--set", "window.step=3"]


def _read_rrd(path):
    """entity -> (rows, frame timeline values) from the recording's chunks."""
    from rerun.chunk import RrdReader

    rows, frames = collections.Counter(), collections.defaultdict(list)
    for c in RrdReader(str(path)).stream():
        e = str(c.entity_path)
        rows[e] += c.num_rows
        if "frame" in c.timeline_names:
            rb = c.to_record_batch()
            frames[e] += rb.column(rb.schema.names.index("frame")).to_pylist()
    return rows, frames


@pytest.fixture(scope="module")
def recorded(realistic_small, tmp_path_factory):
    pytest.importorskip("rerun")
    from onlinepg_ti.cli import main

    base = tmp_path_factory.mktemp("viewer")
    assert main(["run", str(realistic_small), "--out", str(base / "plain"), *FAST]) == 0
    assert main(["run", str(realistic_small), "--out", str(base / "viewed"), *FAST,
                 "--viewer", f"rerun:{base / 'rec.rrd'}"]) == 0
    return base


def test_recording_holds_the_run(recorded, realistic_small):
    rows, frames = _read_rrd(recorded / "rec.rrd")
    t = json.loads((recorded / "viewed" / "timings.json").read_text())
    windows = json.loads((recorded / "viewed" / "windows.json").read_text())
    n, kf = t["frames"], t["keyframes"]
    assert n == 40 and kf == 8
    for e in ("world/camera", "world/camera/image", "world/camera/image/rgb", "world/camera/image/depth"):
        assert rows["/" + e] == n and sorted(frames["/" + e]) == list(range(n)), e  # every frame, once
    assert rows["/world/camera/image/masks"] == kf  # the scene has priors every 5th frame: every keyframe
    assert sorted(frames["/world/gaussians"]) == list(range(0, n, 5)) == sorted(frames["/world/gaussians/new"])
    for k in ("preprocess_s", "optimize_s", "cluster_s", "fuse_s", "fps"):
        assert sorted(frames[f"/stats/{k}"]) == list(range(0, n, 5)), k
    # one panoptic state per window move, then the written one at the last frame
    want = sorted([w["keyframes"][-1] for w in windows] + [n - 1])
    assert sorted(frames["/world/panoptic/voxels"]) == want == sorted(frames["/world/panoptic/boxes"])
    assert sorted(frames["/world/window"]) == sorted(w["keyframes"][-1] for w in windows)
    assert t["viewer_s"] > 0


def test_logging_changes_no_output(recorded):
    a, b = recorded / "plain", recorded / "viewed"
    for name in ("map.ply", "panoptic.ply", "instances.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    ga, gb = np.load(a / "grid.npz"), np.load(b / "grid.npz")
    for k in ga.files:
        assert np.array_equal(ga[k], gb[k]), k
    ma, mb = (json.loads((d / "metrics.json").read_text())["mean"] for d in (a, b))
    assert ma == mb


def test_viewer_that_cannot_start(realistic_small, tmp_path, capsys, monkeypatch):
    pytest.importorskip("rerun")
    out = str(tmp_path / "run")
    # nothing listens on this port: one line, at once
    code, _, err = run_cli(["run", realistic_small, "--out", out, "--viewer", "rerun+connect:127.0.0.1:9"], capsys)
    assert code == 2 and "no Rerun viewer listens at 127.0.0.1:9" in err and err.count("\n") <= 2
    assert not (tmp_path / "run" / "grid.npz").exists()
    # a viewer executable that exits at once (as one does without a display), or one that never listens
    from onlinepg_ti import viewer

    if viewer._listening("127.0.0.1", viewer.DEFAULT_PORT, 0.5):
        pytest.skip("a Rerun viewer is running on this machine")
    fake = tmp_path / "bin"
    fake.mkdir()
    monkeypatch.setenv("PATH", f"{fake}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("ONLINEPG_VIEWER_TIMEOUT", "2")
    for script, words in (("exit 1", "exited with code 1"), ("exec sleep 30", "did not start within 2 s")):
        (fake / "rerun").write_text(f"#!/bin/sh\n{script}\n")
        (fake / "rerun").chmod(stat.S_IRWXU)
        t0 = time.monotonic()
        code, _, err = run_cli(["run", realistic_small, "--out", out, "--viewer", "rerun"], capsys)
        assert code == 2 and words in err and time.monotonic() - t0 < 30, err
    for spec, words in (("rerun:rec.txt", "must end in .rrd"), ("rerun+connect:nohost", "HOST:PORT"),
                        ("bokeh", "use rerun")):
        code, _, err = run_cli(["run", realistic_small, "--out", out, "--viewer", spec], capsys)
        assert code == 2 and words in err, (spec, err)


def test_viewer_extra_missing_is_named(realistic_small, tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    code, _, err = run_cli(["run", realistic_small, "--out", tmp_path / "run", "--viewer", "rerun:x.rrd"], capsys)
    assert code == 2 and "pip install 'onlinepg-ti[viewer]'" in err
