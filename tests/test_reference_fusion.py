"""The numpy reference fusion against a per-pixel Python loop (obviously right) on random inputs."""
from collections import defaultdict

import numpy as np
import pytest

from onlinepg_ti.io.frame import Frame, Intrinsics
from onlinepg_ti.io.priors import Priors, TextEmbeddings
from onlinepg_ti.panoptic.baseline import ReferenceFusion
from onlinepg_ti.panoptic.voxels import pack_keys, same_class_components, unpack_keys


def random_frame(rng, i, H=12, W=16):
    depth = rng.uniform(0.5, 1.5, (H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.1] = 0
    yaw = rng.uniform(-0.3, 0.3)
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:3, 3] = rng.uniform(-0.1, 0.1, 3)
    K = Intrinsics(14.0, 14.0, 7.5, 5.5, W, H)
    return Frame(i, str(i), np.zeros((H, W, 3), np.uint8), depth, pose, K)


def brute_force(frames, priors, vs, max_depth):
    F = defaultdict(lambda: 0.0)
    C = defaultdict(float)
    for fr, pr in zip(frames, priors):
        H, W = fr.depth.shape
        fh, fw, _ = pr.features.shape
        K = fr.intrinsics
        for v in range(H):
            for u in range(W):
                z = float(fr.depth[v, u])
                if not (0 < z < max_depth):
                    continue
                p = fr.pose[:3, :3] @ [(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z] + fr.pose[:3, 3]
                key = tuple(np.floor(p / vs).astype(int))
                f = pr.features[v * fh // H, u * fw // W].astype(np.float64)
                c = float(pr.confidence[v * fh // H, u * fw // W])
                F[key] = F[key] + c * f
                C[key] += c
    return F, C


def test_matches_brute_force():
    rng = np.random.default_rng()
    frames = [random_frame(rng, i) for i in range(3)]
    priors = [Priors(str(i), None, rng.standard_normal((6, 8, 5)).astype(np.float32),
                     rng.uniform(0.1, 1.0, (6, 8)).astype(np.float32)) for i in range(3)]
    vs = 0.05
    fus = ReferenceFusion(vs, max_depth=1.4)
    for fr, pr in zip(frames, priors):
        fus.integrate(fr, pr)
    F_ref, C_ref = brute_force(frames, priors, vs, 1.4)
    g = fus.grid(None)
    assert len(g.coords) == len(C_ref)
    for row, key in enumerate(map(tuple, g.coords)):
        assert g.C[row] == pytest.approx(C_ref[key], rel=1e-5)
        # F is stored as float16 (grid.npz's type): 11 significant bits
        np.testing.assert_allclose(g.F[row].astype(np.float64), F_ref[key] / C_ref[key], rtol=2e-3, atol=1e-3)


def test_confidence_weighted_average_by_hand():
    H, W = 2, 2
    K = Intrinsics(1.0, 1.0, 0.5, 0.5, W, H)
    depth = np.full((H, W), 0.001, np.float32)  # all four pixels land in voxel (0, 0, 0) or its neighbours
    fr = Frame(0, "0", np.zeros((H, W, 3), np.uint8), depth, np.eye(4), K)
    a = Priors("0", None, np.array([[[1.0, 0.0]]], np.float32), np.array([[1.0]], np.float32))
    b = Priors("1", None, np.array([[[0.0, 1.0]]], np.float32), np.array([[3.0 / 3.0 * 0.75]], np.float32))
    fus = ReferenceFusion(voxel_size=1.0, max_depth=1.0)
    fus.integrate(fr, a)
    fus.integrate(fr, b)
    g = fus.grid(None)
    # every voxel saw feature a with c = 1 and b with c = 0.75 the same number of times
    np.testing.assert_allclose(g.F.astype(np.float64), np.tile([1 / 1.75, 0.75 / 1.75], (len(g.F), 1)), rtol=1e-3)  # float16


def test_geometry_only_frames():
    rng = np.random.default_rng()
    fus = ReferenceFusion(0.05)
    fus.integrate(random_frame(rng, 0), None)
    g = fus.grid(None)
    assert len(g.coords) > 0 and g.F.shape[1] == 0 and np.all(g.T == -1) and np.all(g.C == 0)


def test_keys_roundtrip():
    rng = np.random.default_rng()
    ijk = rng.integers(-(1 << 19), 1 << 19, (1000, 3))
    np.testing.assert_array_equal(unpack_keys(pack_keys(ijk)), ijk)
    k = np.sort(pack_keys(ijk))
    assert np.all(np.diff(k) >= 0)


def test_components():
    # two separate blobs of class 0, one blob of class 1 touching the first diagonally
    ijk = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [5, 5, 5], [5, 5, 6], [2, 2, 1]])
    label = np.array([0, 0, 0, 0, 0, 1])
    keys = pack_keys(ijk)
    order = np.argsort(keys)
    comp = same_class_components(keys[order], label[order])
    comp = comp[np.argsort(order)]
    assert comp[0] == comp[1] == comp[2]
    assert comp[3] == comp[4] != comp[0]
    assert comp[5] not in (comp[0], comp[3])


def test_grid_classes_and_instances():
    """Two planes of different classes: classes by argmax cosine, one instance each."""
    H, W = 20, 20
    K = Intrinsics(20.0, 20.0, 9.5, 9.5, W, H)
    depth = np.full((H, W), 1.0, np.float32)
    fr = Frame(0, "0", np.zeros((H, W, 3), np.uint8), depth, np.eye(4), K)
    feats = np.zeros((2, 2, 3), np.float32)
    feats[:, 0] = [1, 0.1, 0]
    feats[:, 1] = [0, 1, 0.1]
    fus = ReferenceFusion(0.06)  # pixels are 5 cm apart at 1 m: 6 cm voxels form connected planes
    fus.integrate(fr, Priors("0", None, feats, None))
    text = TextEmbeddings(["a", "b", "c"], np.eye(3, dtype=np.float32))
    g = fus.grid(text, min_instance_voxels=5)
    left = g.centers[:, 0] < -0.06
    right = g.centers[:, 0] > 0.06
    assert np.all(g.semantic[left] == 0) and np.all(g.semantic[right] == 1)
    assert len(set(g.T[left])) == 1 and len(set(g.T[right])) == 1 and g.T[left][0] != g.T[right][0]
