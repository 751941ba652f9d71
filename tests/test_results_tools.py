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


def _timings(fps, gaussians, optimize_s, rss=1000.0):
    per = [dict(renders=20, pairs_per_render=1000), dict(renders=120, pairs_per_render=500),
           dict(renders=0, pairs_per_render=-1)]  # a keyframe skipped: no renders, no pairs
    return dict(frames=300, keyframes=15, fps=fps, wall_s=300 / fps, gaussians=gaussians, peak_rss_mb=rss,
                render_scale=0.5, memory_mb={"global_map": 300.0},
                stages_s=dict(preprocess=1.0, optimize=optimize_s, cluster=3.0, fuse=4.0), per_keyframe=per,
                cluster_s_per_window=0.9, local_grid_s_per_window=0.7, fuse_s_per_window=optimize_s)


def test_bench_run_summary_over_rounds():
    """Three rounds of one side: FPS median and range, stage medians, the largest peak RSS, and ns per pair =
    optimise time over the pairs every keyframe's renders composited (20 x 1000 + 120 x 500 = 80,000)."""
    from onlinepg_ti.bench.run import summarise

    runs = [{"timings": _timings(f, 90874, o, r), "quality": {"q": i}, "metrics": {"mIoU": 1.0}}
            for i, (f, o, r) in enumerate([(1.6, 8e-5, 900.0), (2.6, 8e-5, 1100.0), (2.1, 1.6e-4, 1000.0)])]
    s = summarise(runs)
    assert (s["fps_median"], s["fps_min"], s["fps_max"], s["rounds"]) == (2.1, 1.6, 2.6, 3)
    assert s["peak_rss_mb_max"] == 1100.0 and s["gaussians"] == [90874] and s["render_scale"] == 0.5
    assert s["stages_s_median"]["optimize"] == 8e-5 and s["stages_s_median"]["fuse"] == 4.0
    assert s["per_window_s_median"] == {"cluster_s_per_window": 0.9, "local_grid_s_per_window": 0.7,
                                        "fuse_s_per_window": 8e-5}
    np.testing.assert_allclose(s["ns_per_pair_median"], 1.0)
    assert s["quality"] == {"q": 0} and s["memory_mb"] == {"global_map": 300.0}  # the first round's


def test_speed_section_runs_the_sides_in_turn_and_reports_the_targets(monkeypatch, tmp_path):
    """The section's calls and prose, with bench run replaced by recorded sides."""
    import make_results as mr
    import onlinepg_ti.bench.run as br

    calls = []

    def side(fps, rss, psnr):
        t = _timings(fps, 90874, 50.0, rss)
        q = {"keyframes": {"psnr": psnr, "depth_l1_cm": 2.0}, "non_keyframes": {"psnr": psnr - 15, "depth_l1_cm": 20.0}}
        return br.summarise([{"timings": t, "quality": q, "metrics": {"mIoU": 60.0, "PRQ_T": 50.0, "PRQ_S": 55.0}}])

    def fake_bench(scene, work, sets=(), against=(), rounds=3, evaluate=True, **kw):
        calls.append((Path(scene).name, [list(a) for a in against], rounds, evaluate))
        if not against:
            return {"defaults": side(2.4, 2900.0, 34.0)}
        return {"defaults": side(3.3, 1900.0, 35.0), " ".join(against[0]): side(1.6, 2500.0, 36.0)}

    monkeypatch.setattr(br, "bench_run", fake_bench)
    monkeypatch.setattr(mr, "ensure_scene", lambda *a: (tmp_path / "room", None))
    monkeypatch.setattr(mr, "ensure_apartment", lambda *a: tmp_path / "apartment")
    monkeypatch.setattr(mr, "ensure_camera_scene", lambda work, scene, noise, seed, dim, cam, fresh:
                        tmp_path / f"{scene}_{noise}_{cam}_s{seed}")
    opts = mr.parser().parse_args(["--work", str(tmp_path)])
    rows = mr.speed_run(opts)
    md = mr.speed_render(rows, opts)
    assert calls == [("room", [["mapping.render_scale=1.0"]], 3, True), ("apartment", [], 1, False),
                     ("cluttered_hard_replica_s5", [], 3, True)]
    assert set(rows) == {"room", "apartment", "hard"}
    # the stage shares: (cluster 3 + fuse 4) / wall (300 / 3.3 and 300 / 2.4 s), and the per-window seconds
    st = [l.split(" | ") for l in md.splitlines() if l.startswith("| room (realistic)") or l.startswith("| cluttered")]
    assert st[0][7] == f"{700 / (300 / 3.3):.1f} %" and st[1][7] == f"{700 / (300 / 2.4):.1f} %"
    assert st[0][8:11] == ["0.90", "0.70", "50.00 |"]
    assert "3.30 FPS median (3.30 - 3.30), x2.06 the previous default's 1.60; >= 4 FPS in 0 of 1 runs (not reached" in md
    assert "costs 1.00 dB keyframe PSNR" in md and "are identical" in md
    mem = [l for l in md.splitlines() if l.startswith("| room (max") or l.startswith("| apartment")]
    assert mem[0].split(" | ")[4:6] == ["1900", "2048"] and mem[1].split(" | ")[4:6] == ["2900", "3072"]


def test_stored_sections_render_back_to_themselves():
    """Each RESULTS.md section is written from its record (docs/results/NAME.json) and its prose template
    alone: rendering every stored section again gives its stored markdown, and assembling them gives
    RESULTS.md, so the text cannot drift from the figures, and a change of wording re-renders (``--render``)
    without rerunning the experiments."""
    import make_results as mr

    parts = Path(mr.ROOT) / "docs" / "results"
    opts = mr.parser().parse_args([])
    for name in mr.SECTIONS:
        assert mr.rendered(name, parts, opts) == (parts / f"{name}.md").read_text(), name
    assert mr.assembled(parts) == (parts.parent / "RESULTS.md").read_text()
