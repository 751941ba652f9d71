"""kernels.raycast against the float64 numpy reference, on fresh random scenes, on every arch present."""
import numpy as np
import pytest

from onlinepg_ti.io.frame import Intrinsics
from onlinepg_ti.synth.render import BOX, CYLINDER, NO_HIT, PLANE, raycast, raycast_reference
from onlinepg_ti.synth.trajectory import look_at


def random_scene(rng, n=12):
    ptype = np.array([PLANE] + list(rng.choice([BOX, CYLINDER], n - 1)), np.int32)
    center = np.zeros((n, 3), np.float32)
    half = np.zeros((n, 3), np.float32)
    rot = np.zeros((n, 2), np.float32)
    center[0] = (0, 0, 0)
    half[0] = (0, 0, 1)  # floor plane z = 0
    yaw = rng.uniform(-np.pi, np.pi, n)
    rot[:, 0], rot[:, 1] = np.cos(yaw), np.sin(yaw)
    for i in range(1, n):
        center[i] = (rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(0.2, 1.2))
        if ptype[i] == BOX:
            half[i] = rng.uniform(0.05, 0.5, 3)
        else:
            r = rng.uniform(0.05, 0.4)
            half[i] = (r, r, rng.uniform(0.05, 0.6))
    return dict(ptype=ptype, center=center, half=half, rot=rot)


@pytest.mark.parametrize("trial", range(3))
def test_raycast_matches_reference(arch, trial):
    seed = int(np.random.default_rng().integers(1 << 31))  # fresh inputs every run; a failure names its seed
    rng = np.random.default_rng(seed)
    prims = random_scene(rng)
    K = Intrinsics(80.0, 82.0, 47.5, 35.5, 96, 72)
    eye = np.array([rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(1.5, 2.5)])
    eye[:2] *= 5 / max(np.linalg.norm(eye[:2]), 1e-6)  # outside the object cloud
    pose = look_at(eye, np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), 0.4]))
    d_ref, p_ref, n_ref = raycast_reference(pose, K, prims)
    d, p, n = raycast(pose, K, prims)
    # A pixel whose two nearest hits are within float32 noise may pick either primitive: exclude those.
    agree = p == p_ref
    assert agree.mean() > 0.995, f"{(~agree).sum()} pixels hit a different primitive on {arch} (seed {seed})"
    hit = agree & (p_ref >= 0)
    assert hit.sum() > 0.3 * p.size
    # float32 against float64: rays tangent to a cylinder are ill-conditioned (sqrt of a tiny discriminant),
    # so a handful of pixels may differ by ~1e-3; the rest agree to float32 precision (lavapipe divides less
    # exactly than LLVM on the CPU: up to ~1e-4 relative, 0.3 mm at 3 m, below the 1 mm depth quantisation).
    # Rows near the horizon graze the infinite floor plane and meet it kilometres away, where the float32
    # ray direction sets the error (1e-3 at 90 km, seen in CI): no depth sensor sees that far, and the
    # generator's rooms are closed, so depth is compared within 50 m.
    near = hit & (d_ref < 50.0)
    assert near.sum() > 0.3 * p.size
    rel = np.abs(d[near] - d_ref[near]) / d_ref[near]
    assert np.quantile(rel, 0.999) < 3e-4 and rel.max() < 2e-3, (np.quantile(rel, 0.999), rel.max(), seed)
    # A ray that meets a box or cylinder on an edge between two faces (side and cap) hits both at one depth,
    # and float32 may pick the other face's normal (seen in CI: seed 647372887, a cylinder rim, depths equal to
    # 6e-6, normals -z against horizontal). Such face ties are excluded like primitive ties above, and must be
    # as rare: a wrong normal formula fails on whole faces, not on a pixel or two.
    nerr_all = np.abs(n - n_ref).max(-1)
    rel_all = np.abs(d - d_ref) / np.maximum(d_ref, 1e-6)
    face_tie = hit & (nerr_all > 2e-3) & (rel_all < 1e-4)
    assert face_tie.sum() <= max(2, 0.005 * hit.sum()), f"{face_tie.sum()} pixels with another face's normal ({seed})"
    nerr = nerr_all[hit & ~face_tie]
    assert np.quantile(nerr, 0.999) < 2e-3 and nerr.max() < 5e-2, (np.quantile(nerr, 0.999), nerr.max(), seed)
    assert np.all(d[p < 0] >= NO_HIT * 0.99)


def test_raycast_outputs_are_overwritten(arch):
    """Outputs come from the kernel, not from whatever memory held before (poisoned buffers)."""
    from onlinepg_ti.kernels.raycast import raycast_kernel

    rng = np.random.default_rng()
    prims = random_scene(rng, 6)
    K = Intrinsics(40.0, 40.0, 15.5, 11.5, 32, 24)
    pose = look_at(np.array([5.0, 0.0, 2.0]), np.array([0.0, 0.0, 0.3]))
    d_ref, p_ref, _ = raycast_reference(pose, K, prims)
    depth = np.full((24, 32), np.nan, np.float32)
    prim = np.full((24, 32), -7, np.int32)
    normal = np.full((24, 32, 3), np.nan, np.float32)
    raycast_kernel(pose.astype(np.float32), K.fx, K.fy, K.cx, K.cy, prims["ptype"], prims["center"],
                   prims["half"], prims["rot"], depth, prim, normal)
    assert not np.isnan(depth).any() and not np.isnan(normal).any() and not (prim == -7).any()
    assert (prim == p_ref).mean() > 0.99


def test_box_depth_by_hand():
    """A unit box 3 m in front of the camera: the centre pixel sees its face at z = 2.5."""
    prims = dict(ptype=np.array([BOX], np.int32), center=np.array([[0, 0, 3]], np.float32),
                 half=np.array([[0.5, 0.5, 0.5]], np.float32), rot=np.array([[1, 0]], np.float32))
    K = Intrinsics(4.0, 4.0, 2.0, 2.0, 5, 5)
    d, p, n = raycast_reference(np.eye(4), K, prims)
    assert d[2, 2] == pytest.approx(2.5) and p[2, 2] == 0
    np.testing.assert_allclose(n[2, 2], [0, 0, -1])
    assert p[0, 0] == -1  # corner ray (-0.5, -0.5, 1) passes the box at x = -1.25 when z = 2.5


def test_shade_kernel_matches_reference(arch):
    from onlinepg_ti.synth.render import shade, shade_points

    rng = np.random.default_rng()
    n = 4000
    pts = rng.uniform(-3, 3, (n, 3))
    nrm = rng.standard_normal((n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    alb = rng.uniform(0, 1, (n, 3))
    pat = rng.integers(0, 4, n)
    ref = shade(pts, nrm, alb, pat)
    got = shade_points(pts, nrm, alb, pat)
    # float32 positions: a point within ~1e-6 of a checker or lattice edge may land on the other side
    err = np.abs(got - ref).max(1)
    assert np.mean(err < 1e-4) > 0.998 and err.max() < 0.3
    assert len(np.unique(np.round(ref[pat == 3], 3), axis=0)) > n // 8  # the texture varies
