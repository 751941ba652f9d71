"""Helpers of tools/make_results.py, tools/depth_ghosts.py and tools/depth_error_split.py that shape published
figures."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))


def test_depth_edges_marks_jumps_not_slopes():
    from make_results import depth_edges

    d = np.ones((6, 12))
    d[:, 6:] = 2.0  # a 1 m jump between columns 5 and 6
    d[:, :4] += (3 - np.arange(4)) * 0.02  # a 2 cm/px slope into the flat part: below max(5 cm, 3 %)
    got = depth_edges(d, margin=1)
    want = np.zeros((6, 12), bool)
    want[:, 4:8] = True  # the two columns of the jump, widened by one
    np.testing.assert_array_equal(got, want)
    assert not depth_edges(np.full((5, 5), 3.0)).any()


def test_pose_motion_measures_a_known_turn():
    """A camera turning 1.5 degrees about a random axis and moving 3 cm per frame: the per-frame figures, and
    30 degrees per 20-frame keyframe interval (only whole intervals count)."""
    from make_results import pose_motion

    rng = np.random.default_rng()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    step = np.radians(1.5)
    kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    r = np.eye(3) + np.sin(step) * kx + (1 - np.cos(step)) * kx @ kx  # Rodrigues
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    poses, R = [], np.linalg.qr(rng.normal(size=(3, 3)))[0]
    for i in range(47):
        p = np.eye(4)
        p[:3, :3], p[:3, 3] = R, direction * 0.03 * i
        poses.append(p)
        R = R @ r
    m = pose_motion(poses, 20)
    assert m["deg_per_frame"] == pytest.approx(1.5, abs=1e-6)
    assert m["cm_per_frame"] == pytest.approx(3.0, abs=1e-6)
    assert m["deg_per_keyframe_interval"] == pytest.approx(30.0, abs=1e-5)


def test_keyframe_cost_fit_recovers_a_known_law():
    """Per-keyframe rows made from ms per render = 4 + 40 pairs/1e5 + 3 G/1e5 (plus noise): the fit finds the
    law, and keyframes with fewer renders (a short history) stay out of it."""
    from make_results import keyframe_cost_fit

    rng = np.random.default_rng()
    per = []
    for k in range(40):
        g = 5e4 + 8e3 * k
        pairs = 1.5e5 + 0.3 * g + rng.uniform(-3e4, 3e4)
        ms = 4 + 40 * pairs / 1e5 + 3 * g / 1e5 + rng.normal(0, 0.1)
        per.append({"gaussians": g, "pairs_per_render": pairs, "renders": 120, "optimize_s": ms * 120 / 1000})
    per.insert(0, {"gaussians": 1e4, "pairs_per_render": 9e5, "renders": 20, "optimize_s": 99.0})
    fit = keyframe_cost_fit(per)
    assert fit["keyframes"] == 40 and fit["renders"] == 120
    assert abs(fit["ms_per_1e5_pairs"] - 40) < 1 and abs(fit["ms_per_1e5_gaussians"] - 3) < 1
    assert abs(fit["a_ms"] - 4) < 2 and fit["residual_ms"] < 0.2
    assert abs(fit["pairs_per_1e5_gaussians"] - 3e4) < 1e4 and abs(fit["opt_s_per_1e5_gaussians"] - 1.8) < 0.6  # (40 x 0.3 + 3) ms x 120


def test_arch_gaps_compare_each_arch_with_the_cpu_map():
    from make_results import arch_gaps

    def run(kf_psnr, nkf_psnr, kf_cm, nkf_cm, n):
        return {"quality": {"keyframes": {"psnr": kf_psnr, "depth_l1_cm_median": kf_cm},
                            "non_keyframes": {"psnr": nkf_psnr, "depth_l1_cm_median": nkf_cm}},
                "timings": {"gaussians": n}}

    rows = {"room/cpu": run(34.0, 19.0, 2.0, 20.0, 1000), "room/vulkan": run(34.1, 18.7, 2.05, 19.9, 996),
            "redwood/vulkan": run(26.0, 25.0, 1.9, 2.1, 50)}  # no cpu run of redwood: nothing to compare with
    gaps = arch_gaps(rows)
    assert list(gaps) == [("room", "vulkan")]
    g = gaps[("room", "vulkan")]
    assert abs(g["psnr_db"] - 0.3) < 1e-9 and abs(g["depth_cm"] - 0.1) < 1e-9 and g["gaussians"] == -4


def test_depth_ghosts_projects_centres_back_to_their_pixels():
    """tools/depth_ghosts.py's projection inverts a back-projection through a random camera-to-world pose."""
    from depth_ghosts import project
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng()
    K = np.array([[577.6, 0, 318.9], [0, 578.7, 242.7], [0, 0, 1.0]])
    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    c2w[:3, 3] = rng.uniform(-5, 5, 3)
    u = rng.integers(0, 640, 50)
    v = rng.integers(0, 480, 50)
    z = rng.uniform(0.5, 8.0, 50)
    cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
    world = cam @ c2w[:3, :3].T + c2w[:3, 3]
    behind = world[:5] - 2 * z[:5, None] * c2w[:3, 2]  # pushed behind the camera along its axis
    pu, pv, pz, inside = project(np.concatenate([world, behind]), c2w, K, (480, 640))
    np.testing.assert_array_equal(pu[:50], u)
    np.testing.assert_array_equal(pv[:50], v)
    np.testing.assert_allclose(pz[:50], z, rtol=1e-9)
    assert inside[:50].all() and not inside[50:].any()


def test_depth_error_split_bins_by_key():
    """tools/depth_error_split.py's bins: each row's share and column means are those of the entries whose key
    falls in [lo, hi); bins with too few entries are left out."""
    from depth_error_split import binned

    rng = np.random.default_rng()
    key = rng.uniform(0, 3, 1000)
    val = rng.standard_normal(1000)
    rows = binned(key, np.array([0.0, 1.0, 2.0, 3.0, 4.0]), 10, v=val, twice=2 * val)
    assert [r[:2] for r in rows] == [(0.0, 1.0), (1.0, 2.0), (2.0, 3.0)]  # [3, 4) is empty
    for lo, hi, share, m in rows:
        inside = (key >= lo) & (key < hi)
        assert share == pytest.approx(inside.mean())
        assert m["v"] == pytest.approx(val[inside].mean()) and m["twice"] == pytest.approx(2 * m["v"])


def test_replay_spread_is_max_over_min_of_each_probe_s_rounds():
    from make_results import replay_spread

    rows = [dict(optimize_full_all_s=[2.0, 2.2, 2.1], optimize_cut_all_s=[1.0, 1.5]),
            dict(optimize_full_all_s=[4.0, 4.0], optimize_cut_all_s=[3.0, 3.3])]
    assert replay_spread(rows) == "0-50 %"


def test_speed_summary_over_rounds():
    """Three room rounds (one below the 2 FPS target) building the same map, two Redwood rounds building
    different ones; ns per pair = optimise time over the pairs every keyframe's renders composited."""
    from make_results import speed_summary

    def run(fps, gaussians, optimize_s):
        per = [dict(renders=20, pairs_per_render=1000), dict(renders=120, pairs_per_render=500),
               dict(renders=0, pairs_per_render=-1)]  # a keyframe skipped: no renders, no pairs
        return dict(fps=fps, gaussians=gaussians, stages_s=dict(optimize=optimize_s), per_keyframe=per)

    rows = {"room/0": run(1.6, 90874, 8e-5), "redwood/0": run(2.5, 33000, 4e-5),
            "room/1": run(2.6, 90874, 8e-5), "redwood/1": run(2.7, 33001, 4e-5), "room/2": run(2.1, 90874, 1.6e-4)}
    s = speed_summary(rows)
    room, red = s["room"], s["redwood"]
    assert (room["median"], room["min"], room["max"], room["rounds"], room["reach"]) == (2.1, 1.6, 2.6, 3, 2)
    assert room["gaussians"] == [90874] and red["gaussians"] == [33000, 33001]
    assert (red["median"], red["reach"]) == (2.6, 2)
    # 20 x 1000 + 120 x 500 = 80,000 pairs
    np.testing.assert_allclose(room["ns_per_pair"], [1.0, 1.0, 2.0])
    np.testing.assert_allclose(red["ns_per_pair"], [0.5, 0.5])
    assert speed_summary(rows, target=2.65)["room"]["reach"] == 0


def test_speed_section_runs_the_scenes_in_alternation_and_prints_every_round(monkeypatch, tmp_path):
    """The section's commands and table, with the runs themselves replaced by recorded timings."""
    import make_results as mr

    calls = []

    def fake_run(src, run, *extra):
        calls.append((Path(src).name, Path(run).name, extra))
        fps = 1.5 + 0.5 * len(calls)
        per = [dict(renders=20, pairs_per_render=1000)]
        return {"timings": dict(frames=300, keyframes=15, gaussians=90874, wall_s=300 / fps, fps=fps, per_keyframe=per,
                                stages_s=dict(preprocess=1.0, optimize=2e-5 * len(calls), cluster=3.0, fuse=4.0)),
                "quality": None}

    (tmp_path / "redwood").mkdir()
    monkeypatch.setattr(mr, "_mapping_run", fake_run)
    monkeypatch.setattr(mr, "ensure_scene", lambda *a: (tmp_path / "room", None))
    monkeypatch.setattr(mr, "REDWOOD", tmp_path / "redwood")
    (tmp_path / "room").mkdir()
    md, rows = mr.speed_section(tmp_path, 512, False)
    assert [c[:2] for c in calls] == [("room", "speed_room_0"), ("redwood", "speed_redwood_0"),
                                      ("room", "speed_room_1"), ("redwood", "speed_redwood_1"),
                                      ("room", "speed_room_2"), ("redwood", "speed_redwood_2")]
    assert all(c[2] == ("--set", "mapping.quality_views=0") for c in calls)
    assert sorted(rows) == ["redwood/0", "redwood/1", "redwood/2", "room/0", "room/1", "room/2"]
    table = [l for l in md.splitlines() if l.startswith("| room |") or l.startswith("| Redwood |")]
    assert len(table) == 6
    assert table[0].split(" | ")[6] == "2.00" and table[0].split(" | ")[-1] == "1 |"  # fps, ns per pair
    # room rounds ran at 2.0, 3.0 and 4.0 FPS: all reach the target
    assert "room: 3.00 FPS median (2.00 - 4.00), >= 2 FPS in 3 of 3 runs, the same map every round" in md
