"""``onlinepg-ti bench keyframe``: the probe choice, the cut map's equivalence, the benchmark end to end."""
import json

import numpy as np
import pytest

from fixtures import run_cli
from onlinepg_ti.bench.keyframe import _cut_to_views, bench_keyframe, expected_pairs_per_view, probe_numbers
from onlinepg_ti.config import load_config
from onlinepg_ti.mapping.gaussians import GaussianStore
from onlinepg_ti.raster.rasterizer import GaussianParams
from test_mapping import behind_the_wall, small_mapper

TINY = ["mapping.keyframe_every=8", "mapping.iterations=2", "mapping.render_scale=0.25", "mapping.insert.stride=8",
        "mapping.history_keyframes=2", "mapping.quality_views=0"]


def test_probe_numbers_span_the_full_history_keyframes():
    assert probe_numbers(50, 5, 5) == [5, 16, 27, 38, 49]
    assert probe_numbers(50, 5, 1) == [5]
    assert probe_numbers(4, 5, 3) == [3]  # fewer keyframes than a full history: the last one
    assert probe_numbers(10, 5, 20) == [5, 6, 7, 8, 9]  # no repeats


def test_cut_map_optimises_exactly_as_the_full_map(arch):
    """The benchmark's premise: with visible_only, iterations on the map cut to what the views touch give
    the touched Gaussians bit-identical parameters and moments, and the same loss (on every arch: the cut
    changes no kernel's inputs, only which Gaussians sit outside the copy it optimises)."""
    rng = np.random.default_rng()
    m, *_ = small_mapper(rng, iterations=4)
    m.optimize()
    n_seen = len(m)
    k = int(rng.integers(5, 50))
    far = GaussianParams.cast(rng.uniform(-40, 40, (k, 3)) + np.array([0.0, -60.0, 0.0]),  # behind the camera
                              np.full((k, 3), -3.0), np.tile([1.0, 0, 0, 0], (k, 1)), np.zeros(k),
                              rng.uniform(0, 1, (k, 3)))
    m.store.append(far)
    state = m.store.state_dict()
    loss_full = m.optimize()
    full = m.store.state_dict()
    m.store = GaussianStore.from_state(state)
    assert _cut_to_views(m) == n_seen and len(m) == n_seen
    loss_cut = m.optimize()
    cut = m.store.state_dict(with_tags=False)
    assert loss_cut == loss_full
    for key in cut:
        if key != "step_count":
            assert np.array_equal(cut[key], full[key][:n_seen]), key
    assert np.array_equal(full["p/means"][n_seen:], state["p/means"][n_seen:])  # the rest untouched


def test_bench_keyframe_replays_each_probe(realistic_small):
    cfg = load_config([], TINY)
    lines = []
    rows = bench_keyframe(str(realistic_small), cfg, ["cpu"], probes=2, rounds=2, log=lines.append)
    assert [r["keyframe"] for r in rows] == [2, 4]  # 5 keyframes, a full history of 2 from keyframe 2
    for r in rows:
        assert r["same_loss"] and r["rounds"] == 2 and len(r["optimize_full_all_s"]) == 2
        assert 0 < r["touching"] <= r["map_gaussians"] and 0 < r["optimised"] <= r["touching"]
        assert r["optimize_full_s"] > 0 and r["optimize_cut_s"] > 0 and r["insert_s"] > 0
        assert r["renders"] == 2 * 3  # 2 iterations x (the keyframe + 2 history keyframes)
        assert r["map_wide_full_s"] > 0 and r["map_wide_cut_s"] > 0
    assert rows[1]["map_gaussians"] > rows[0]["map_gaussians"]  # the later probe sees a bigger map
    assert rows[0]["full_vs_first"] == 1.0
    # each probe's view, measured after it and after every later probe, on a growing map
    assert [v["after"] for v in rows[0]["view_loads"]] == [2, 4] and [v["after"] for v in rows[1]["view_loads"]] == [4]
    for r in rows:
        for v in r["view_loads"]:
            assert 0 < v["kept"] <= v["map"] and v["pairs"] > 0 and 0 <= v["hidden_walked"] <= v["hidden"] <= v["kept"]
            assert 0 <= v["hidden_pairs"] <= v["pairs"] and 0 <= v["off_image_pairs"] <= v["pairs"]
            assert 0 <= v["off_image"] <= v["kept"] - v["hidden"]  # a hidden one's centre is on the image
    assert rows[0]["view_loads"][1]["map"] > rows[0]["view_loads"][0]["map"]
    for r in rows:  # the keyframe's view and its 2 history views, each rendered once before the iterations
        assert len(r["views_first_pairs"]) == 3 and min(r["views_first_pairs"]) > 0
        # every earlier keyframe's view rendered the same way: the draw's pool
        assert len(r["pool_first_pairs"]) == r["keyframe"] and min(r["pool_first_pairs"]) > 0
        assert set(r["views_first_pairs"][1:]) <= set(r["pool_first_pairs"])  # the drawn ones are among them
    assert rows[0]["expected_pairs_per_view"] == pytest.approx(rows[0]["drawn_pairs_per_view"])  # 2 of 2: no choice
    assert any(s.startswith("  keyframe ") and "expected" in s for s in lines)
    assert any(s.startswith("  view ") for s in lines)
    assert any("opt full" in s for s in lines) and sum(s.startswith("cpu ") for s in lines) == 2


def test_expected_pairs_per_view_is_the_mean_over_every_draw():
    """The expectation over the history draw against enumerating every draw of k from a small pool."""
    import itertools

    rng = np.random.default_rng()
    own, pool = int(rng.integers(1, 1000)), rng.integers(1, 1000, int(rng.integers(3, 8))).tolist()
    for k in range(0, len(pool) + 1):
        draws = [np.mean([own] + [pool[i] for i in d]) for d in itertools.combinations(range(len(pool)), k)]
        assert expected_pairs_per_view(own, pool, k) == pytest.approx(np.mean(draws))
    assert expected_pairs_per_view(own, [], 5) == own


def test_bench_keyframe_cli(realistic_small, tmp_path, capsys):
    args = ["bench", "keyframe", "--scene", realistic_small, "--at", 3, "--repeat", 1, "--json", tmp_path / "k.json"]
    for s in TINY:
        args += ["--set", s]
    code, text, err = run_cli(args, capsys)
    assert code == 0, err
    rows = json.loads((tmp_path / "k.json").read_text())
    assert [r["keyframe"] for r in rows] == [3] and rows[0]["arch"] == "cpu"  # cpu unless --archs says otherwise
    assert "full-cut" in text
    code, _, err = run_cli(["bench", "keyframe", "--at", 1], capsys)
    assert code == 2 and "--scene" in err
    code, _, err = run_cli(args[:4] + ["--at", 99] + args[6:], capsys)
    assert code == 2 and str(realistic_small) in err and "99" in err


def test_bench_keyframe_skips_a_broken_keyframe_and_says_which_probes_it_missed(realistic_small, tmp_path):
    import shutil

    scene = tmp_path / "scene"
    shutil.copytree(realistic_small, scene)
    (scene / "depth" / "8.png").write_bytes(b"not a png")  # keyframe 1 of 0, 8, 16, 24, 32
    lines = []
    rows = bench_keyframe(str(scene), load_config([], TINY), ["cpu"], probes=2, rounds=1, log=lines.append)
    assert [r["keyframe"] for r in rows] == [2]  # keyframe number 4 never comes: 4 keyframes are mapped
    assert any("8.png" in s for s in lines) and any("probes [4] not reached" in s for s in lines), lines
    (scene / "depth" / "16.png").write_bytes(b"")
    (scene / "depth" / "24.png").write_bytes(b"")  # 2 keyframes left
    with pytest.raises(Exception, match="no probe keyframe"):
        bench_keyframe(str(scene), load_config([], TINY), ["cpu"], probes=1, at=[4], rounds=1, log=lines.append)


def test_view_load_counts_what_sits_behind_the_view_s_surface():
    """A half-transparent wall with Gaussians behind it: with the depth cull off they are composited through
    the wall and counted as hidden (pairs included), with it on they are left out; Gaussians added in front
    of the wall count as load, not as hidden."""
    from onlinepg_ti.bench.keyframe import view_load

    rng = np.random.default_rng()
    m, *_ = small_mapper(rng, iterations=3)
    m.optimize()
    view = m.keyframes[-1]
    n_wall = len(m)
    m.store._p["opacity_logits"][:n_wall] = 0.0  # opacity 0.5: the walk goes on through the wall
    base = view_load(m, view)
    assert base["map"] == n_wall and base["pairs"] > 0 and base["hidden"] == 0 and base["hidden_pairs"] == 0

    k = 30
    m.store.append(behind_the_wall(rng, k))
    m.cfg.cull.depth = False
    seen = view_load(m, view)
    assert seen["kept"] == n_wall + k and seen["hidden"] == k and seen["hidden_walked"] == k
    assert 0 < seen["hidden_pairs"] == seen["pairs"] - base["pairs"]
    m.cfg.cull.depth = True
    culled = view_load(m, view)
    assert culled["kept"] == n_wall and culled["hidden"] == 0 and culled["pairs"] == base["pairs"]
    # one in front of the wall, its centre 3 px left of the image, its footprint reaching in: off the image
    cam = view.camera
    centre = (cam.pose @ np.array([(-3 - cam.cx) / cam.fx, 0.0, 1.0, 1.0]))[:3]
    m.store.append(GaussianParams.cast(centre[None], np.full((1, 3), np.log(0.05)), [[1.0, 0, 0, 0]], [2.0],
                                       [[0.5, 0.5, 0.5]]))
    edge = view_load(m, view)
    assert edge["kept"] == culled["kept"] + 1 and edge["off_image"] == culled["off_image"] + 1
    assert edge["off_image_pairs"] - culled["off_image_pairs"] == edge["pairs"] - culled["pairs"] > 0
