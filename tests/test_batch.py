"""``onlinepg-ti batch`` on a local Ray: three tiny scenes, one broken; the summary; a rerun skips the two
finished ones and tries the broken one again."""
from __future__ import annotations

import csv
import json
import shutil

import pytest

from fixtures import run_cli

SETS = ["--set", "mapping.enabled=false", "--set", "mapping.keyframe_every=10"]


def test_batch_three_scenes_one_broken(realistic_small, tmp_path, capsys):
    pytest.importorskip("ray")
    scenes = []
    for name in ("a", "b", "bad"):
        shutil.copytree(realistic_small, tmp_path / "data" / name)
        scenes.append(tmp_path / "data" / name)
    bad_intr = next((tmp_path / "data" / "bad").rglob("intrinsic_depth.txt"))
    bad_intr.write_text("not a matrix\n")
    (tmp_path / "scenes.txt").write_text("# the benchmark\ndata/a\ndata/b\n\ndata/bad\n")
    out = tmp_path / "runs"
    code, text, err = run_cli(["batch", "--list", tmp_path / "scenes.txt", "--out", out, *SETS], capsys)
    assert code == 1, err  # a scene failed; the others finished
    summary = json.loads((out / "summary.json").read_text())
    rows = {r["scene"]: r for r in summary["scenes"]}
    assert [rows[n]["status"] for n in ("a", "b", "bad")] == ["done", "done", "failed"]
    assert "intrinsic_depth.txt" in rows["bad"]["error"] and "\n" not in rows["bad"]["error"]
    for n in ("a", "b"):  # the figures eval gives, per scene
        m = json.loads((out / n / "metrics.json").read_text())["mean"]
        assert rows[n]["PRQ_T"] == m["PRQ_T"] and rows[n]["mIoU"] == m["mIoU"] and rows[n]["fps"] > 0
    assert rows["a"]["mIoU"] == rows["b"]["mIoU"]  # the same scene twice, in two workers
    assert summary["mean"]["mIoU"] == pytest.approx(rows["a"]["mIoU"], abs=0.01)
    assert summary["mean"]["status"] == "2 of 3"
    with open(out / "summary.csv") as fh:
        table = list(csv.DictReader(fh))
    assert [r["scene"] for r in table] == ["a", "b", "bad", "mean"]
    assert "mean" in text and "bad:" in text

    # the rerun skips the finished scenes (same settings) and retries the broken one, fixed now
    shutil.copyfile(next((tmp_path / "data" / "a").rglob("intrinsic_depth.txt")), bad_intr)
    code, text, err = run_cli(["batch", "--list", tmp_path / "scenes.txt", "--out", out, *SETS], capsys)
    assert code == 0, err
    rows2 = {r["scene"]: r for r in json.loads((out / "summary.json").read_text())["scenes"]}
    assert [rows2[n]["status"] for n in ("a", "b", "bad")] == ["skipped", "skipped", "done"]
    assert rows2["a"]["mIoU"] == rows["a"]["mIoU"]
    # other settings: the finished runs are not reused (a different config fails on the existing folders)
    code, _, err = run_cli(["batch", *scenes[:1], "--out", out, *SETS, "--set", "grid.voxel_size=0.05"], capsys)
    rows3 = json.loads((out / "summary.json").read_text())["scenes"]
    assert code == 1 and rows3[0]["status"] == "failed" and "--overwrite" in rows3[0]["error"]


def test_batch_needs_scenes_and_the_extra(tmp_path, capsys, monkeypatch):
    import sys

    code, _, err = run_cli(["batch", "--out", tmp_path / "o"], capsys)
    assert code == 2 and "--list" in err
    monkeypatch.setitem(sys.modules, "ray", None)  # as if ray were not installed
    (tmp_path / "s").mkdir()
    code, _, err = run_cli(["batch", tmp_path / "s", "--out", tmp_path / "o"], capsys)
    assert code == 2 and "pip install 'onlinepg-ti[batch]'" in err
