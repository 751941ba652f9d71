"""Local-to-global fusion: the eq. 12-15 kernels against numpy, the instance-feature kernel, the global map on
constructed windows (matching modes, eq. 13-15 cases, the instance-feature ablation, outputs, checkpoints)."""
import numpy as np
import pytest

from fixtures import constructed_grid as grid
from onlinepg_ti.config import FusionConfig
from onlinepg_ti.panoptic.global_map import GlobalMap
from onlinepg_ti.panoptic.matching import instance_feature_sums, match_instances
from onlinepg_ti.reference.global_fusion import (fuse_features_numpy, fuse_features_reference, update_labels_numpy,
                                                 update_labels_reference)


def test_feature_fusion_kernels_vs_numpy(arch):
    from onlinepg_ti.kernels.global_fuse import add_confidence_kernel, fuse_features_kernel

    rng = np.random.default_rng()
    M, n, D = 500, 300, 32
    F_g = rng.normal(size=(M, D)).astype(np.float16)
    C_g = np.where(rng.random(M) < 0.3, 0, rng.uniform(0.1, 5, M)).astype(np.float32)  # some rows new
    rows = rng.choice(M, n, replace=False).astype(np.int32)
    F_l = rng.normal(size=(n, D)).astype(np.float16)
    C_l = np.where(rng.random(n) < 0.1, 0, rng.uniform(0.1, 5, n)).astype(np.float32)
    want_F, want_C = fuse_features_reference(rows, F_l, C_l, F_g, C_g)
    F, C = F_g.reshape(-1).copy(), C_g.copy()
    fuse_features_kernel(rows, F_l.reshape(n, D // 16, 16), C_l, F.reshape(M, D // 16, 16), C)
    add_confidence_kernel(rows, C_l, C)
    assert np.allclose(C, want_C, rtol=1e-6)
    assert np.allclose(F.reshape(M, D).astype(np.float64), want_F, atol=4e-3)  # float16 storage
    untouched = np.setdiff1d(np.arange(M), rows)
    assert np.array_equal(F.reshape(M, D)[untouched], F_g[untouched])


def test_global_features_follow_eq12_over_windows_with_new_and_old_voxels():
    """The map's F and C after several random windows (rows new to the map take the copy path, the others
    the weighted mean) against a float64 dictionary of running sums."""
    from onlinepg_ti.panoptic.grids import LocalGrid

    rng = np.random.default_rng()
    D = 20
    g = GlobalMap(0.03)
    sums, confs = {}, {}
    for _ in range(4):
        keys = np.sort(rng.choice(300, 120, replace=False)).astype(np.int64)
        F = rng.normal(size=(len(keys), D)).astype(np.float16)
        C = np.where(rng.random(len(keys)) < 0.1, 0, rng.uniform(0.2, 3, len(keys))).astype(np.float32)
        g.fuse(LocalGrid(0.03, keys, F, C, np.full(len(keys), -1, np.int32), np.zeros(len(keys), np.float32)))
        for k, f, c in zip(keys.tolist(), F.astype(np.float64), C.astype(np.float64)):
            if c > 0:  # eq. 12 as a running mean: the map's mean is rounded to float16 after each window
                old = sums.get(k, np.zeros(D)) / max(confs.get(k, 0.0), 1e-30)
                confs[k] = confs.get(k, 0.0) + c
                sums[k] = (old * (confs[k] - c) + f * c)
    keys = np.array(sorted(sums))
    rows = g.lookup(keys)
    want = np.stack([sums[k] / confs[k] for k in keys.tolist()])
    assert np.allclose(g.C[rows], [confs[k] for k in keys.tolist()], rtol=1e-5)
    assert np.allclose(g.F.reshape(-1, g.Dp)[rows, :D].astype(np.float64), want, atol=6e-3)
    assert not g.F.reshape(-1, g.Dp)[rows, D:].any()  # padding stays zero


def test_instance_sums_ignore_labels_outside_the_ids():
    rng = np.random.default_rng()
    F = rng.normal(size=(50, 16)).astype(np.float16)
    C = np.ones(50, np.float32)
    T = np.repeat(np.array([-1, 3, 40, 7, 3]), 10).astype(np.int32)
    got = instance_feature_sums(F, C, T, np.array([3, 5]))
    assert np.allclose(got[0], F[T == 3].astype(np.float64).sum(0), atol=1e-2) and not got[1].any()


def test_label_update_kernel_vs_numpy(arch):
    from onlinepg_ti.kernels.global_fuse import update_labels_kernel

    rng = np.random.default_rng()
    M, n = 400, 250
    T_g = rng.integers(-1, 5, M).astype(np.int32)
    K_g = rng.integers(0, 8, M).astype(np.float32)
    rows = rng.choice(M, n, replace=False).astype(np.int32)
    T_l = rng.integers(-1, 5, n).astype(np.int32)
    K_l = rng.integers(1, 8, n).astype(np.float32)
    want_T, want_K = update_labels_reference(rows, T_l, K_l, T_g, K_g)
    T, K = T_g.copy(), K_g.copy()
    update_labels_kernel(rows, T_l, K_l, T, K)
    assert np.array_equal(T, want_T) and np.array_equal(K, want_K.astype(np.float32))
    # every branch of eq. 13-15 happened on these inputs
    t, tg, kl, kg = T_l, T_g[rows], K_l, K_g[rows]
    on = t >= 0
    assert np.any(on & (tg < 0)) and np.any(on & (tg == t)) and np.any(on & (tg >= 0) & (tg != t) & (kl <= kg))
    assert np.any(on & (tg >= 0) & (tg != t) & (kl > kg))


@pytest.mark.parametrize("max_voxels", [0, 7])
def test_instance_feature_kernel_vs_numpy(arch, max_voxels):
    rng = np.random.default_rng()
    N, D = 700, 40  # D not a multiple of 16: the padding path
    F = rng.normal(size=(N, D)).astype(np.float16)
    C = rng.uniform(0, 2, N).astype(np.float32)
    T = rng.integers(-1, 9, N).astype(np.int32)
    ids = np.array([0, 2, 3, 8, 20])  # 20 has no voxels
    got = instance_feature_sums(F, C, T, ids, max_voxels)
    want = np.zeros((len(ids), D))
    for k, t in enumerate(ids):
        rows = np.nonzero(T == t)[0]
        if max_voxels and len(rows) > max_voxels:  # evenly spaced, in row order
            rows = rows[(np.arange(max_voxels) * len(rows)) // max_voxels]
        want[k] = (C[rows, None].astype(np.float64) * F[rows].astype(np.float64)).sum(0)
    assert np.allclose(got, want, rtol=1e-4, atol=1e-3) and not got[-1].any()


def labels_at(g: GlobalMap, keys) -> np.ndarray:
    return g.T[g.lookup(np.asarray(list(keys), np.int64))]


def test_windows_match_grow_and_take_over():
    g = GlobalMap(0.03)
    # window 1: A (keys 0-99, feature 0) and B (100-199, feature 1)
    r1 = g.fuse(grid([(range(0, 100), 0, 0, 3.0), (range(100, 200), 1, 1, 3.0)]))
    assert r1["new_instances"] == 2 and r1["matched"] == 0 and len(g) == 200
    a, b = labels_at(g, [0])[0], labels_at(g, [150])[0]
    # window 2: A seen again and extended into new space (200-249); a new instance C (300-349)
    r2 = g.fuse(grid([(list(range(50, 100)) + list(range(200, 250)), 4, 0, 2.0), (range(300, 350), 5, 2, 2.0)]))
    assert r2["matched"] == 1 and r2["new_instances"] == 1 and len(g) == 300
    assert set(labels_at(g, range(200, 250))) == {a}  # new voxels take the matched global id
    rows = g.lookup(np.arange(50, 100))
    assert np.all(g.K[rows] == 5.0)  # eq. 13: 3 + 2
    assert np.all(g.C[rows] == 2.0)  # eq. 12's confidence sum
    c = labels_at(g, [300])[0]
    assert c not in (a, b)
    # window 3: B's other half matches B (its feature); a local instance over B's first half with another
    # feature stays unmatched (one-to-one): weaker than B there -> B kept, weakened (eq. 14) ...
    r3 = g.fuse(grid([(range(100, 150), 7, 3, 1.0), (range(150, 200), 9, 1, 1.0)]))
    assert r3["matched"] == 1 and r3["new_instances"] == 1
    rows = g.lookup(np.arange(100, 150))
    assert set(g.T[rows]) == {b} and np.all(g.K[rows] == 2.0)
    # ... stronger than B -> taken by the new instance with the difference as weight (eq. 15)
    g.fuse(grid([(range(100, 150), 8, 3, 6.0), (range(150, 200), 9, 1, 1.0)]))
    new = set(g.T[rows].tolist())
    assert len(new) == 1 and new.isdisjoint({a, b, c}) and np.all(g.K[rows] == 4.0)


def test_feature_fusion_is_the_confidence_weighted_mean():
    g = GlobalMap(0.03)
    g.fuse(grid([(range(0, 20), 0, 0)], C=3.0))
    g.fuse(grid([(range(0, 20), 0, 1)], C=1.0))
    F = g.F.reshape(-1, g.Dp)[g.lookup(np.arange(20)), :16].astype(np.float64)
    assert np.allclose(F[:, 0], 0.75, atol=1e-3) and np.allclose(F[:, 1], 0.25, atol=1e-3)
    assert np.allclose(g.C[g.lookup(np.arange(20))], 4.0)


def test_feature_voxels_instances_fuses_only_instance_voxels():
    g = GlobalMap(0.03, feature_voxels="instances")
    g.fuse(grid([(range(0, 20), 0, 0), (range(20, 40), -1, 1)]))
    assert np.all(g.C[g.lookup(np.arange(20, 40))] == 0) and np.all(g.C[g.lookup(np.arange(20))] == 1)


def fragments():
    """Global: one object split in a big part G0 (0-89) and a fragment G1 (90-99); the window sees the whole
    object as local 0 and a small piece of G0 as local 1 (a fragment of its own)."""
    g = GlobalMap(0.03)
    g.fuse(grid([(range(0, 90), 0, 0), (range(90, 100), 1, 0)]))
    local = grid([(list(range(0, 80)) + list(range(90, 100)), 0, 0), (range(80, 90), 1, 0)])
    return g, local


@pytest.mark.parametrize("mode", ["nn", "forward", "backward", "bidirectional"])
def test_matching_modes(mode):
    g, local = fragments()
    m = match_instances(local, g.region(local.keys), mode)
    if mode == "nn":  # many-to-one allowed: both local instances take a global one
        assert len(m.pairs) == 2
    else:  # one-to-one
        assert len({b for _, b in m.pairs}) == len(m.pairs) and len({a for a, _ in m.pairs}) == len(m.pairs)
    if mode == "bidirectional":  # only pairs both Hungarians chose
        f = set(match_instances(local, g.region(local.keys), "forward").pairs)
        b = set(match_instances(local, g.region(local.keys), "backward").pairs)
        assert set(m.pairs) <= f & b


def test_instance_feature_ablation_keeps_one_feature_per_instance():
    g = GlobalMap(0.03, feature_grid=False)
    loc = grid([(range(0, 20), 0, 0), (range(20, 30), 0, 1), (range(30, 40), -1, 2)])
    g.fuse(loc)
    out = g.grid(None, FusionConfig(min_instance_voxels=1, split_instances="none", instances="paper"))
    F = out.F.astype(np.float32)
    inst = out.T >= 0
    assert np.allclose(F[inst], F[inst][0]) and np.isclose(F[inst][0, 0], 2 / 3, atol=1e-3)
    assert np.all(out.C[~inst] == 0)  # voxels of no instance have no feature


class _Text:
    def __init__(self, E):
        self.embeddings = E.astype(np.float32)
        self.names = [f"c{i}" for i in range(len(E))]


PAPER4 = FusionConfig(min_instance_voxels=4, instances="paper")
# the completed layer's steps without views and without step 4's floor: what this small grid can show
COMPLETED4 = FusionConfig(min_instance_voxels=4, instances="completed", min_new_instance_voxels=0)


def test_output_grid_one_class_per_instance_and_small_ones_dropped():
    g = GlobalMap(0.03)
    # one instance over 30 voxels of class 0 and 5 of class 1 (their features say so); a 3-voxel instance
    g.fuse(grid([(range(0, 30), 0, 0), (range(30, 35), 0, 1), (range(50, 53), 1, 0)]))
    text = _Text(np.eye(16)[:3])
    out = g.grid(text, PAPER4)
    by_key = dict(zip(np.arange(len(out.T)), out.T))
    assert len(by_key) == 38
    t = out.T[out.semantic == 0]
    assert len(set(t[:30])) == 1 and t[0] >= 0  # the class-0 part is the instance
    assert np.all(out.T[out.semantic == 1] == -1)  # the class-1 voxels left it
    assert np.all(out.T[-3:] == -1)  # the 3-voxel instance is too small
    none = g.grid(text, FusionConfig(min_instance_voxels=4, split_instances="none", instances="paper"))
    assert np.all(none.T[out.semantic == 1] >= 0)
    # the default output layer (panoptic/output.py): the 5 class-1 voxels lie inside the instance and are
    # small beside it, a class flip: they stay, and read as the instance's class
    done = g.grid(text, COMPLETED4)
    assert len(set(done.T[:35].tolist())) == 1 and done.T[0] >= 0 and np.all(done.semantic[:35] == 0)
    assert np.all(done.T[-3:] == -1) and g.last_output.absorbed == 5
    # the end of a run: the same grid, bit for bit, and the map's feature rows freed; it takes no more windows
    again = g.grid(text, COMPLETED4)  # completion is inplace
    assert np.array_equal(again.F, done.F) and np.array_equal(again.T, done.T)
    last = g.grid(text, COMPLETED4, release=True)
    assert all(np.array_equal(getattr(last, k), getattr(done, k)) for k in ("F", "C", "T", "K", "semantic"))
    assert g.released and g.F.size == 0
    with pytest.raises(RuntimeError, match="release"):
        g.fuse(grid([(range(0, 5), 0, 0)]))


def three_windows():
    return [grid([(range(0, 100), 0, 0), (range(100, 200), 1, 1)]),
            grid([(range(50, 250), 0, 0), (range(300, 340), 1, 2)], K=2.0),
            grid([(range(0, 60), 0, 3), (range(200, 320), 1, 2)], K=4.0)]


def assert_continue_alike(a, b, windows):
    """``a`` and ``b`` fuse ``windows`` and end with the same grids."""
    for w in windows:
        a.fuse(w)
        b.fuse(w)
    out = FusionConfig(min_instance_voxels=1, instances="paper")
    ga, gb = a.grid(None, out), b.grid(None, out)
    for k in ("coords", "F", "C", "T", "K"):
        assert np.array_equal(getattr(ga, k), getattr(gb, k)), k


def test_state_dict_roundtrip_continues_identically():
    windows = three_windows()
    a = GlobalMap(0.03)
    a.fuse(windows[0])
    b = GlobalMap(0.03)
    b.load_state(a.state_dict())
    assert_continue_alike(a, b, windows[1:])


def test_vectorised_numpy_update_matches_the_loops():
    """The benchmark's numpy baseline does the same work as the obviously-right loops."""
    rng = np.random.default_rng()
    M, n, D = 300, 200, 8
    F_g = rng.normal(size=(M, D)).astype(np.float16)
    C_g = np.where(rng.random(M) < 0.3, 0, rng.uniform(0.1, 5, M)).astype(np.float32)
    T_g = rng.integers(-1, 5, M).astype(np.int32)
    K_g = rng.integers(0, 8, M).astype(np.float32)
    rows = rng.choice(M, n, replace=False)
    F_l = rng.normal(size=(n, D)).astype(np.float16)
    C_l = np.where(rng.random(n) < 0.1, 0, rng.uniform(0.1, 5, n)).astype(np.float32)
    T_l = rng.integers(-1, 5, n).astype(np.int32)
    K_l = rng.integers(1, 8, n).astype(np.float32)
    want_F, want_C = fuse_features_reference(rows, F_l, C_l, F_g, C_g)
    want_T, want_K = update_labels_reference(rows, T_l, K_l, T_g, K_g)
    F, C, T, K = F_g.copy(), C_g.copy(), T_g.copy(), K_g.copy()
    fuse_features_numpy(rows, F_l, C_l, F, C)
    update_labels_numpy(rows, T_l, K_l, T, K)
    assert np.allclose(F.astype(np.float64), want_F, atol=4e-3) and np.allclose(C, want_C, rtol=1e-6)
    assert np.array_equal(T, want_T) and np.array_equal(K, want_K.astype(np.float32))


def test_bench_fuse_prints_windows_and_ratio(clean_small, capsys):
    from onlinepg_ti.cli import main

    assert main(["bench", "fuse", "--scene", str(clean_small), "--archs", "cpu", "--repeat", "1"]) == 0
    out = capsys.readouterr().out
    assert "window 0" in out and "numpy update" in out and "matched" in out
    assert main(["bench", "fuse", "--archs", "cpu"]) == 2


def _run_grid(scene, out, capsys, *sets):
    from onlinepg_ti.cli import main
    from onlinepg_ti.io.outputs import read_grid

    args = ["run", str(scene), "--out", str(out), "--set", "mapping.enabled=false", "--set", "mapping.keyframe_every=5",
            "--set", "window.size=6", "--set", "window.step=4", "--set", "fusion.instances=paper"]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 0, capsys.readouterr().err
    g = read_grid(out / "grid.npz")
    from onlinepg_ti.panoptic.voxels import pack_keys

    keys = pack_keys(g["coords"])
    order = np.argsort(keys)
    return keys[order], g["F"][order].astype(np.float32), g["C"][order]


def test_each_keyframe_enters_the_global_features_once(realistic_small, tmp_path, capsys):
    """``fusion.feature_keyframes=new``: over two windows that share keyframes, the global F and C are the
    reference fusion's (every keyframe once); ``window`` (eq. 12 as written) counts the shared ones twice."""
    rk, rF, rC = _run_grid(realistic_small, tmp_path / "ref", capsys, "fusion.method=reference")
    nk, nF, nC = _run_grid(realistic_small, tmp_path / "new", capsys, "fusion.feature_keyframes=new")
    wk, wF, wC = _run_grid(realistic_small, tmp_path / "win", capsys, "fusion.feature_keyframes=window")
    assert np.array_equal(rk, nk) and np.array_equal(rk, wk)
    seen = rC > 0
    assert np.allclose(nC[seen], rC[seen], rtol=1e-4)
    assert np.abs(nF[seen] - rF[seen]).max() < 4e-3  # float16 storage of the window means and the map
    # the keyframes both windows hold (10, 15) weigh twice: C grows and F moves at their voxels
    assert (wC[seen] > rC[seen] * 1.05).mean() > 0.2
    assert np.abs(wF[seen] - rF[seen]).max() > 2e-2


def test_feature_rows_grow_in_place_and_keep_their_values():
    """F grows without holding old and new rows at once (a resized private mmap where the OS has one); the rows
    survive every growth, also the one that must copy because a view of F is alive."""
    rng = np.random.default_rng(0)
    g = GlobalMap(0.03)
    g.D = 16
    g._grow(10)
    first = rng.standard_normal(10 * 16).astype(np.float16)
    g.F[:len(first)] = first
    for need in (5000, 20000, 70000):
        view = g.F[:16] if need == 20000 else None  # a live view: this growth takes the copying path
        g._grow(need)
        assert len(g.F) >= need * 16 and np.array_equal(g.F[:len(first)], first) and not g.F[len(first):].any()
        assert g.F.flags.writeable and g.F.flags.c_contiguous
        if view is not None:
            assert np.array_equal(view, first[:16])
    if hasattr(__import__("mmap"), "MAP_PRIVATE"):
        assert g._F_map is not None and np.shares_memory(g.F, np.frombuffer(g._F_map, np.float16))


def test_a_grown_map_pickles_and_continues_identically():
    """tools/instance_variants.py pickles the map: the mmap-backed rows travel as a plain array."""
    import pickle

    windows = three_windows()
    a = GlobalMap(0.03)
    a.fuse(windows[0])
    a._grow(5000)  # past the first capacity, so F lives in the mmap where the OS has one
    b = pickle.loads(pickle.dumps(a))
    assert b._F_map is None and np.array_equal(b.F, a.F)
    assert_continue_alike(a, b, windows[1:])


def test_permute_rows_inplace_is_a_gather():
    from onlinepg_ti.panoptic.global_map import permute_rows_inplace

    seed = int(np.random.SeedSequence().entropy % 2**31)
    rng = np.random.default_rng(seed)
    for n, w in ((1, 3), (2, 1), (57, 5), (3000, 8)):
        for _ in range(4):
            A = rng.standard_normal((n, w)).astype(np.float16)
            perm = rng.permutation(n) if rng.random() < 0.75 else np.arange(n)
            want = A[perm]
            permute_rows_inplace(A, perm, chunk=int(rng.integers(1, 2 * n + 2)))
            assert np.array_equal(A, want), f"seed {seed}, n {n}"
    with pytest.raises(ValueError, match="permutation"):
        permute_rows_inplace(np.zeros((3, 2)), np.array([0, 0, 2]))


@pytest.mark.parametrize("D", [16, 24])
def test_the_released_grid_is_the_grid(D):
    """grid(release=True) moves the map's rows into key order in its own buffer (dropping the padding where
    D is not a multiple of 16): the same grid, bit for bit, as a gather, after windows that interleave keys."""
    import pickle

    rng = np.random.default_rng(7)
    g = GlobalMap(0.03)
    for w in range(4):
        keys = np.sort(rng.choice(3000, 400, replace=False))
        parts = [(keys[i:i + 100], int(rng.integers(-1, 3)), int(rng.integers(0, D))) for i in range(0, 400, 100)]
        g.fuse(grid(parts, D=D))
    text = _Text(np.eye(D)[:3])
    kept = pickle.loads(pickle.dumps(g))
    for out in (PAPER4, COMPLETED4):
        a = pickle.loads(pickle.dumps(kept)).grid(text, out)
        b = pickle.loads(pickle.dumps(kept))
        rel = b.grid(text, out, release=True)
        assert b.released and b.F.size == 0
        assert rel.F.shape == (len(kept), D) and rel.F.flags.c_contiguous
        for k in ("coords", "F", "C", "T", "K", "semantic"):
            assert np.array_equal(getattr(a, k), getattr(rel, k)), (out.instances, k)
