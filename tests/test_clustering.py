"""Window clustering: the overlap, visibility and grid-fusion kernels against numpy, and constructed windows."""
import numpy as np
import pytest

from onlinepg_ti.io.frame import Frame, Intrinsics
from onlinepg_ti.io.priors import Priors
from onlinepg_ti.config import ClusteringConfig, GridConfig, SegmentSettings, VisibilitySettings
from onlinepg_ti.panoptic.clustering import cluster_window, count_overlaps, segment_visibility
from onlinepg_ti.panoptic.grids import build_local_grid
from onlinepg_ti.panoptic.segments import Segment, observe_keyframe
from onlinepg_ti.panoptic.window import SlidingWindow
from onlinepg_ti.reference.clustering import overlap_reference, overlap_sparse, visibility_reference
from onlinepg_ti.synth.trajectory import look_at


def random_key_sets(rng, S=40, universe=3000):
    sets = []
    for _ in range(S):
        n = int(rng.integers(0, 300))
        base = int(rng.integers(0, universe))
        keys = np.unique((base + rng.integers(-200, 200, n)) % universe).astype(np.int64) * 7919 - 12345
        sets.append(keys)
    return sets


def seg(keys):
    return Segment(0, 1, 1, keys, np.ones(len(keys), np.int32), len(keys), None)


def test_overlap_kernel_vs_numpy(arch):
    rng = np.random.default_rng()
    sets = random_key_sets(rng)
    got = count_overlaps([seg(k) for k in sets])
    want = overlap_reference(sets)
    assert want.sum() > 0 and np.array_equal(got, want)
    assert np.array_equal(overlap_sparse(sets), want)


def test_visibility_kernel_vs_numpy(arch):
    rng = np.random.default_rng()
    S, K, h, w, n_mask = 12, 4, 30, 40, 5
    sets = [np.unique(rng.integers(0, 4000, int(rng.integers(1, 200)))).astype(np.int64) for _ in range(S)]
    cfg = ClusteringConfig()
    from onlinepg_ti.panoptic.clustering import voxel_centers
    from onlinepg_ti.panoptic.voxels import pack_keys

    segs = []
    for ks in sets:  # voxels in a 1 m cube 2 m in front of the cameras
        ijk = np.stack([ks % 20 - 10, (ks // 20) % 20 - 10, ks // 400 + 40], 1)
        segs.append(seg(np.unique(pack_keys(ijk))))
    poses = [look_at(np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 0.0]), np.array([0.0, 0.0, 2.2]))
             for _ in range(K)]

    class Obs:  # the fields segment_visibility reads
        def __init__(self, pose):
            self.pose = pose
            self.intrinsics = Intrinsics(80.0, 80.0, 79.5, 59.5, 160, 120)
            self.vis_stride = 4
            self.depth_small = rng.uniform(1.5, 3.0, (h, w)).astype(np.float32) * (rng.random((h, w)) > 0.1)
            self.mask_small = rng.integers(0, n_mask, (h, w)).astype(np.int32)
            self.segments = []

    obs = [Obs(p) for p in poses]
    vis, contain = segment_visibility(segs, obs, cfg, VOX)
    centers = np.concatenate([voxel_centers(s.keys, VOX) for s in segs])
    ent = np.repeat(np.arange(S), [len(s.keys) for s in segs])
    w2c = np.stack([np.concatenate([p[:3, :3].T, (-p[:3, :3].T @ p[:3, 3])[:, None]], 1) for p in poses]).astype(np.float32)
    intr = np.tile(np.array([20.0, 20.0, 79.5 / 4, 59.5 / 4], np.float32), (K, 1))
    vref, href = visibility_reference(centers, ent, S, w2c, intr, np.stack([o.depth_small for o in obs]),
                                      np.stack([o.mask_small for o in obs]), cfg.visibility.occlusion_abs, cfg.visibility.occlusion_rel,
                                      int(max(o.mask_small.max() for o in obs)) + 1)
    assert vref.sum() > 100
    # float32 in both; a projection landing exactly on a pixel border may round differently: allow 0.5 %
    assert np.abs(vis - vref).sum() <= 0.005 * vref.sum() + 1
    best = href[:, :, 1:].argmax(2) + 1
    ok = (vref > 0) & (np.take_along_axis(href, best[..., None], 2)[..., 0] >= 0.8 * vref)
    agree = (contain == np.where(ok, best, -1)).mean()
    assert agree > 0.95


# -- constructed windows -------------------------------------------------------------------------------------
VOX = 0.047  # not a divisor of the box coordinates: no face lies exactly on a voxel boundary
K_SMALL = Intrinsics(120.0, 120.0, 79.5, 59.5, 160, 120)
WALL, CHAIR_A, CHAIR_B, LAMP = 1, 2, 3, 4
FEAT = {WALL: 0, CHAIR_A: 1, CHAIR_B: 1, LAMP: 2}  # chairs share a class feature


def scene_prims():
    from onlinepg_ti.synth.render import BOX

    boxes = [  # (instance, centre, half extents)
        (WALL, (0.0, 3.0, 1.25), (2.5, 0.05, 1.25)),
        (CHAIR_A, (-0.3, 2.0, 0.45), (0.3, 0.3, 0.45)),  # the chairs touch at x = 0
        (CHAIR_B, (0.3, 2.0, 0.45), (0.3, 0.3, 0.45)),
        (LAMP, (-2.2, 1.5, 0.3), (0.15, 0.15, 0.3)),
    ]
    P = len(boxes)
    prims = dict(ptype=np.full(P, BOX, np.int32), center=np.array([b[1] for b in boxes], np.float32),
                 half=np.array([b[2] for b in boxes], np.float32), rot=np.tile([1.0, 0.0], (P, 1)).astype(np.float32),
                 instance=np.array([b[0] for b in boxes], np.int32))
    return prims


def render_view(eye_x, target_x=0.0):
    from onlinepg_ti.synth.render import raycast

    prims = scene_prims()
    pose = look_at(np.array([eye_x, -1.0, 1.0]), np.array([target_x, 3.0, 0.8]))
    depth, prim, _ = raycast(pose, K_SMALL, prims)
    hit = prim >= 0
    inst = np.where(hit, prims["instance"][np.maximum(prim, 0)], 0)
    depth = np.where(hit, depth, 0).astype(np.float32)
    return pose, depth, inst


def make_obs(kf, eye_x, relabel, target_x=0.0, dim=8):
    """A keyframe observation whose mask ids come from ``relabel(inst, u) -> mask`` (0 = none)."""
    pose, depth, inst = render_view(eye_x, target_x)
    masks = relabel(inst, np.arange(K_SMALL.width)[None, :].repeat(K_SMALL.height, 0)).astype(np.int32)
    feats = np.zeros((K_SMALL.height, K_SMALL.width, dim), np.float32)
    for i, c in FEAT.items():
        feats[inst == i, c] = 1.0
    feats[..., dim - 1] = 0.2
    pri = Priors(str(kf), masks, feats, None)
    frame = Frame(kf, str(kf), np.zeros(depth.shape + (3,), np.uint8), depth, pose, K_SMALL)
    return observe_keyframe(kf, frame, pri, ClusteringConfig(segments=SegmentSettings(20, 3), visibility=VisibilitySettings(stride=2)),
                            GridConfig(voxel_size=VOX))


def whole(inst, u):
    return inst.copy()


def instance_of(result, kf, mask_id):
    for s, lab in zip(result.segments, result.labels):
        if s.keyframe == kf and s.mask_id == mask_id:
            return int(lab)
    raise KeyError((kf, mask_id))


CFG = ClusteringConfig()


def test_wall_split_in_one_view_merges(arch):
    def split_wall(inst, u):
        m = inst.copy()
        wall = inst == WALL
        m[wall] = 10 + np.minimum(u[wall] * 3 // K_SMALL.width, 2)  # three vertical strips
        return m

    obs = [make_obs(0, -0.4, whole), make_obs(1, 0.4, split_wall)]
    r = cluster_window(obs, CFG, VOX)
    wall = instance_of(r, 0, WALL)
    assert wall >= 0 and all(instance_of(r, 1, m) == wall for m in (10, 11, 12)), r.labels
    assert r.observations[wall] == 4
    # the chairs are not merged into the wall, and the same chair in both views is one instance
    assert instance_of(r, 0, CHAIR_A) == instance_of(r, 1, CHAIR_A) != wall


def test_touching_chairs_merged_in_one_view_stay_two(arch):
    def merge_chairs(inst, u):
        m = inst.copy()
        m[(inst == CHAIR_A) | (inst == CHAIR_B)] = 7
        return m

    obs = [make_obs(0, 0.0, merge_chairs), make_obs(1, -0.5, whole), make_obs(2, 0.5, whole)]
    r = cluster_window(obs, CFG, VOX)
    a = {instance_of(r, k, CHAIR_A) for k in (1, 2)}
    b = {instance_of(r, k, CHAIR_B) for k in (1, 2)}
    assert len(a) == 1 and len(b) == 1 and a != b, r.labels
    assert instance_of(r, 0, 7) not in a | b  # the merged mask is dropped (or kept apart), never a bridge
    # without the view-consensus and geometry cues the two would only be kept apart by luck; check the
    # cue that does it: the merged mask is split in both other views
    seg_idx = next(i for i, s in enumerate(r.segments) if s.keyframe == 0 and s.mask_id == 7)
    assert r.dropped[seg_idx]


def test_segment_seen_once_is_kept(arch):
    # only the first view turns left far enough to see the lamp
    obs = [make_obs(0, -1.0, whole, target_x=-1.8), make_obs(1, 0.5, whole), make_obs(2, 0.8, whole)]
    r = cluster_window(obs, CFG, VOX)
    lamp = instance_of(r, 0, LAMP)
    assert lamp >= 0 and r.observations[lamp] == 1


def test_clustering_off_gives_one_instance_per_segment():
    obs = [make_obs(0, -0.4, whole), make_obs(1, 0.4, whole)]
    r = cluster_window(obs, ClusteringConfig(enabled=False), VOX)
    assert r.n_instances == len(r.segments) and (r.observations == 1).all() and not r.dropped.any()


def test_cue_switches():
    obs = [make_obs(0, -0.4, whole), make_obs(1, 0.4, whole)]
    full = cluster_window(obs, CFG, VOX)
    only_x = cluster_window(obs, ClusteringConfig(cues=["X"]), VOX)
    # X alone merges by class: the two chairs (one class feature) become one instance
    assert instance_of(only_x, 0, CHAIR_A) == instance_of(only_x, 0, CHAIR_B)
    assert instance_of(full, 0, CHAIR_A) != instance_of(full, 0, CHAIR_B)


def featured_window():
    """Three keyframes of the constructed scene with random features: (observations, [(frame, priors)])."""
    obs, inputs = [], []
    for kf, x in enumerate((-0.4, 0.0, 0.4)):
        pose, depth, inst = render_view(x)
        rng = np.random.default_rng()
        feats = rng.random((30, 40, 6)).astype(np.float32)  # a quarter-resolution feature map
        conf = rng.uniform(0.2, 1.0, (30, 40)).astype(np.float32)
        pri = Priors(str(kf), inst.astype(np.int32), feats, conf)
        frame = Frame(kf, str(kf), np.zeros(depth.shape + (3,), np.uint8), depth, pose, K_SMALL)
        obs.append(observe_keyframe(kf, frame, pri, ClusteringConfig(segments=SegmentSettings(20, 3)),
                                    GridConfig(voxel_size=VOX)))
        inputs.append((frame, pri))
    return obs, inputs


def test_local_grid_matches_reference_fusion(arch):
    from onlinepg_ti.panoptic.baseline import ReferenceFusion

    ref = ReferenceFusion(voxel_size=VOX)
    last = ReferenceFusion(voxel_size=VOX)  # the last keyframe alone: what F_fuse holds with new = 1
    obs, inputs = featured_window()
    for frame, pri in inputs:
        ref.integrate(frame, pri)
    last.integrate(*inputs[-1])
    inst = cluster_window(obs, CFG, VOX)
    grid = build_local_grid(obs, inst, 0.05)
    assert grid.F_fuse is None and grid.C_fuse is None
    rg = ref.grid(None)
    from onlinepg_ti.panoptic.voxels import pack_keys

    rkeys = pack_keys(rg.coords)
    assert np.array_equal(np.sort(rkeys), grid.keys)
    order = np.argsort(rkeys)
    assert np.allclose(grid.C, rg.C[order], rtol=1e-5)
    assert np.allclose(grid.F.astype(np.float32), rg.F[order].astype(np.float32), atol=2e-3)
    # every voxel of a kept segment is labelled with an instance, with its N_i
    labelled = grid.T >= 0
    assert labelled.mean() > 0.9 and (grid.K[labelled] == inst.observations[grid.T[labelled]]).all()
    one = build_local_grid(obs, inst, 0.05, new=1)
    # the window's grids unchanged (the new keyframe summed first: float16 ulps)
    assert np.allclose(one.F.astype(np.float32), grid.F.astype(np.float32), atol=1e-3) and np.array_equal(one.T, grid.T)
    lg = last.grid(None)
    at = np.searchsorted(grid.keys, pack_keys(lg.coords))
    assert np.allclose(one.C_fuse[at], lg.C, rtol=1e-5) and np.isclose(one.C_fuse.sum(), lg.C.sum(), rtol=1e-5)
    assert np.allclose(one.F_fuse[at].astype(np.float32), lg.F.astype(np.float32), atol=2e-3)
    every = build_local_grid(obs, inst, 0.05, new=3)
    assert np.array_equal(every.F_fuse, grid.F) and np.array_equal(every.C_fuse, grid.C)
    # the float32 sums run over blocks of rows: any block size, even one that splits every keyframe's voxels,
    # gives the same bits
    from onlinepg_ti.panoptic.grids import fuse_window_features

    M = len(grid.keys)
    for new in (0, 1, 3):
        whole = fuse_window_features(obs, grid.keys, new, block_rows=M)
        assert M > 2 * 97
        for block in (M // 3 + 1, 97):  # thirds, and blocks that split the rows unevenly
            part = fuse_window_features(obs, grid.keys, new, block_rows=block)
            for a, b in zip(whole, part):
                assert (a is None and b is None) or np.array_equal(a, b), (new, block)


def test_local_grid_keeps_only_z_where_f_l_enters_nothing_else(arch):
    """With the new keyframes' features fused (new > 0), F_l is read only at the voxels z samples: the grid
    keeps z with the same bits as z read from the whole F_l, the same F_fuse, C, T and K, and a global map
    fused from it is the same map; F_l at any set of rows has the bits of the whole F_l there."""
    from onlinepg_ti.panoptic.global_map import GlobalMap
    from onlinepg_ti.panoptic.grids import fuse_window_features
    from onlinepg_ti.panoptic.matching import instance_sums, padded_dim, padded_rows, unit_rows

    obs, _ = featured_window()
    inst = cluster_window(obs, CFG, VOX)
    for new, samples in ((1, 0), (1, 7), (2, 512), (3, 7)):
        full = build_local_grid(obs, inst, 0.05, new=new)
        lean = build_local_grid(obs, inst, 0.05, new=new, feature_samples=samples)
        assert lean.F is None and lean.dim == full.F.shape[1] == 6
        for k in ("keys", "C", "T", "K", "F_fuse", "C_fuse"):
            assert np.array_equal(getattr(lean, k), getattr(full, k)), (new, samples, k)
        ids = np.unique(full.T[full.T >= 0])
        assert len(ids) >= 3 and np.array_equal(lean.Z_ids, ids)
        Dp = padded_dim(6)
        want = unit_rows(instance_sums(padded_rows(full.F), Dp, full.C, np.arange(len(full)), full.T, ids,
                                       samples)[:, :6])
        assert np.array_equal(lean.Z, want), (new, samples)
        maps = []
        for grid in (full, lean):
            g = GlobalMap(0.05, feature_samples=samples)
            g.fuse(grid)
            g.fuse(grid)  # the second window matches the first: z enters the scores
            maps.append(g)
        for k in ("keys", "C", "T", "K", "F"):
            assert np.array_equal(getattr(maps[0], k), getattr(maps[1], k)), (new, samples, k)
    M = len(full)
    rng = np.random.default_rng()
    for new in (0, 2):
        whole = fuse_window_features(obs, full.keys, new)
        rows = np.sort(rng.choice(M, M // 5, replace=False))
        part = fuse_window_features(obs, full.keys, new, block_rows=97, feature_rows=rows)
        Dp = whole[2]
        assert np.array_equal(part[0].reshape(-1, Dp), whole[0].reshape(-1, Dp)[rows])
        for a, b in zip(whole[1:], part[1:]):
            assert (a is None and b is None) or np.array_equal(a, b), new


def test_sorted_unique_is_np_unique():
    from onlinepg_ti.panoptic.voxels import sorted_unique

    rng = np.random.default_rng()
    for x in (np.zeros(0, np.int64), np.array([5]), rng.integers(-2 ** 40, 2 ** 40, 5000),
              np.concatenate([np.unique(rng.integers(0, 300, 200)) for _ in range(8)]), rng.integers(0, 4, 300)):
        got = sorted_unique(x)
        assert np.array_equal(got, np.unique(x)) and got.dtype == x.dtype


def test_sliding_window_schedule():
    w = SlidingWindow(size=12, step=7)
    moves = []
    for k in range(30):
        out = w.push(k)
        if out is not None:
            moves.append((k, list(out)))
    last = w.flush()
    assert [m[0] for m in moves] == [6, 13, 20, 27]
    assert moves[0][1] == list(range(7)) and moves[1][1] == list(range(2, 14)) and moves[3][1] == list(range(16, 28))
    assert last == list(range(18, 30)) and w.flush() is None


@pytest.mark.parametrize("D", [16, 24])
def test_pool_keyframe_kernel_vs_numpy(arch, D):
    from onlinepg_ti.panoptic.segments import pool_keyframe_features

    rng = np.random.default_rng()
    n, n_cells = 5000, 300
    keys = rng.integers(0, 800, n).astype(np.int64) * 1000003 - 7
    cells = rng.integers(0, n_cells, n).astype(np.int64)
    conf = rng.uniform(0.1, 1.0, n).astype(np.float32)
    table = rng.standard_normal((n_cells, D)).astype(np.float32)
    vk, vc, vm = pool_keyframe_features(keys, cells, conf, table)
    uk, inv = np.unique(keys, return_inverse=True)
    want_c = np.bincount(inv, weights=conf)
    want_f = np.zeros((len(uk), D))
    np.add.at(want_f, inv, conf[:, None] * table[cells])
    want_f /= want_c[:, None]
    assert np.array_equal(vk, uk) and np.allclose(vc, want_c, rtol=1e-5)
    assert vm.dtype == np.float16 and vm.shape[1] % 16 == 0 and not vm[:, D:].any()
    assert np.allclose(vm[:, :D].astype(np.float32), want_f, atol=3e-3, rtol=2e-3)


def test_run_writes_windows_and_clustering_helps(realistic_small, tmp_path, capsys):
    import json

    from onlinepg_ti.cli import main

    out = tmp_path / "run"
    code = main([str(a) for a in ["run", realistic_small, "--out", out, "--set", "mapping.enabled=false",
                                  "--set", "mapping.keyframe_every=5", "--set", "window.size=6",
                                  "--set", "window.step=4"]])
    assert code == 0, capsys.readouterr().err
    w = json.loads((out / "windows.json").read_text())
    assert [r["keyframes"] for r in w] == [[0, 5, 10, 15], [10, 15, 20, 25, 30, 35]]  # moves after 4 and 8
    for r in w:
        assert r["instances"] < r["segments"]
        assert r["instances_score"]["coverage"] > r["raw_segments"]["coverage"]
    t = json.loads((out / "timings.json").read_text())
    assert t["windows"] == 2 and t["stages_s"]["cluster"] > 0 and "cluster" in t["stages_run"]


def test_bench_cluster_prints_ratios(clean_small, capsys):
    from onlinepg_ti.cli import main

    assert main(["bench", "cluster", "--scene", str(clean_small), "--archs", "cpu", "--repeat", "1"]) == 0
    out = capsys.readouterr().out
    assert "numpy pairwise" in out and "instances" in out
    assert main(["bench", "cluster", "--archs", "cpu"]) == 2


def test_attach_gaussians_by_keyframe_and_mask():
    from onlinepg_ti.panoptic.local_map import attach_gaussians

    kf = np.array([0, 0, 1, 1, 1, 0, 2], np.int32)
    mid = np.array([3, 5, 3, 3, 0, 3, 7], np.int32)
    segs = [Segment(0, 3, 1, np.zeros(0, np.int64), np.zeros(0, np.int32), 0, None),
            Segment(1, 3, 1, np.zeros(0, np.int64), np.zeros(0, np.int32), 0, None),
            Segment(2, 9, 1, np.zeros(0, np.int64), np.zeros(0, np.int32), 0, None)]
    attach_gaussians(segs, kf, mid)
    assert sorted(segs[0].gaussians) == [0, 5] and sorted(segs[1].gaussians) == [2, 3] and len(segs[2].gaussians) == 0


def test_window_without_masks_or_features():
    """Priors with features but no masks, or no priors at all: no segments, an empty clustering, a grid."""
    pose, depth, inst = render_view(0.0)
    frame = Frame(0, "0", np.zeros(depth.shape + (3,), np.uint8), depth, pose, K_SMALL)
    feats = np.random.default_rng().random((30, 40, 8)).astype(np.float32)
    cfg, grid = ClusteringConfig(), GridConfig(voxel_size=VOX)
    obs = [observe_keyframe(0, frame, Priors("0", None, feats, None), cfg, grid),
           observe_keyframe(1, frame, None, cfg, grid)]
    assert not obs[0].segments and not obs[1].segments and len(obs[0].vox_keys) > 0
    r = cluster_window(obs, CFG, VOX)
    assert r.n_instances == 0 and len(r.labels) == 0
    grid = build_local_grid(obs, r, VOX)
    assert len(grid) == len(obs[0].vox_keys) and (grid.T == -1).all() and grid.F.shape == (len(grid), 8)


def test_view_consensus_min_views_and_visible_only_overlap():
    from onlinepg_ti.panoptic.clustering import geometry_cue, view_consensus

    visible = np.array([[1, 1, 0], [1, 1, 1], [0, 1, 1]], bool)
    contain = np.array([[4, 5, -1], [4, 5, 6], [-1, 7, 6]])
    V1 = view_consensus(visible, contain, 1)
    assert np.isclose(V1[0, 1], 1.0) and np.isclose(V1[1, 2], 0.5)
    V3 = view_consensus(visible, contain, 3)
    assert not V3.any()  # no pair is seen together 3 times
    # two segments from keyframes 0 and 1 sharing 10 voxels; segment 1 barely shows from keyframe 0
    overlap = np.array([[0, 10], [10, 0]])
    vis = np.array([[40, 40], [10, 40]])  # voxels of segment (row) visible from keyframe (column)
    seg_kf = np.array([0, 1])
    vis_ok = np.array([[True, True], [False, True]])
    assert np.isclose(geometry_cue(overlap, vis, seg_kf)[0, 1], 0.5 * (10 / 10 + 10 / 40))
    assert np.isclose(geometry_cue(overlap, vis, seg_kf, vis_ok)[0, 1], 0.5 * (10 / 40))  # the 10/10 term is out


def test_local_map_releases_its_observations_after_the_last_window():
    """The end of a run frees the window's keyframe observations (their features) before the output layer."""
    from onlinepg_ti.config import load_config
    from onlinepg_ti.panoptic.local_map import LocalMapStage

    obs, inputs = featured_window()
    built = []
    stage = LocalMapStage(load_config(), on_local_map=lambda win, inst, grid: built.append(len(win)))
    for o in obs:
        stage.push(o)
    stage.flush()
    assert built and len(stage.window.items) == len(obs)
    stage.release()
    assert len(stage.window.items) == 0 and stage.flush() == 0.0
