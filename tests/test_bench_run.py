"""``onlinepg-ti bench run``: whole runs in fresh processes, sides in turn, summarised per side."""
from __future__ import annotations

import json

from fixtures import run_cli

TINY = ["--set", "mapping.keyframe_every=10", "--set", "mapping.iterations=2", "--set", "mapping.insert.stride=8",
        "--set", "mapping.quality_views=1"]


def test_bench_run_alternates_the_sides_and_reports_each(clean_small, tmp_path, capsys):
    out = tmp_path / "bench.json"
    code, text, err = run_cli(["bench", "run", "--scene", clean_small, "--work", tmp_path / "runs", "--repeat", "1",
                               *TINY, "--against", "mapping.render_scale=0.25", "--json", out], capsys)
    assert code == 0, err
    rows = json.loads(out.read_text())
    assert list(rows) == ["defaults", "mapping.render_scale=0.25"]
    d, q = rows["defaults"], rows["mapping.render_scale=0.25"]
    # each side ran as asked, the defaults at the CPU's auto scale; the runs' own timings.json are the source
    assert d["render_scale"] == 0.5 and q["render_scale"] == 0.25
    for i, s in enumerate((d, q)):
        t = json.loads((tmp_path / "runs" / f"side{i}_0" / "timings.json").read_text())
        assert s["fps"] == [t["fps"]] and s["peak_rss_mb"] == [t["peak_rss_mb"]] and s["memory_mb"] == t["memory_mb"]
        assert s["stages_s_median"]["optimize"] == t["stages_s"]["optimize"] > 0
        assert s["metrics"]["mIoU"] > 50 and s["quality"]["keyframes"]["views"] == 1 and s["ns_per_pair_median"] > 0
    # a quarter of the pixels of the defaults' scale: fewer pairs composited per render
    pairs = lambda i: json.loads((tmp_path / "runs" / f"side{i}_0" / "timings.json").read_text())["per_keyframe"][0]
    assert pairs(1)["pairs_per_render"] < pairs(0)["pairs_per_render"]
    assert "| defaults | 0.5 |" in text and "| mapping.render_scale=0.25 | 0.25 |" in text


def test_bench_run_names_a_failing_run(tmp_path, capsys):
    code, _, err = run_cli(["bench", "run", "--scene", tmp_path / "missing", "--work", tmp_path / "runs",
                            "--repeat", "1"], capsys)
    assert code != 0 and "bench run" in err and "exited" in err
