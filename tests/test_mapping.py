"""The online 3DGS mapper: insertion from depth, the history draw, the NaN guard, map.ply, checkpoints."""
import numpy as np
import pytest

from onlinepg_ti.config import MappingConfig, updated
from onlinepg_ti.io.frame import Intrinsics
from onlinepg_ti.mapping.insertion import InsertionConfig, gaussians_from_depth, unexplained_pixels
from onlinepg_ti.mapping.mapper import GaussianMapper, resize_rgbd, scaled_camera
from onlinepg_ti.raster.rasterizer import Camera, GaussianParams, Gradients, RenderOutput
from onlinepg_ti.synth.trajectory import look_at


def shape_of(**kw):
    """gaussians_from_depth's shape settings, which it takes from the config only: here SplaTAM's (isotropic
    at the pixel's depth) unless a test names others."""
    return {"edge_aware": False, "shape": "isotropic", "stretch_clearance": 0.0, "depth_at": "pixel", **kw}

K = Intrinsics(60.0, 62.0, 31.5, 23.5, 64, 48)


def wall_frame(rng, depth_value=2.0):
    """A camera looking at a textured fronto-parallel wall ``depth_value`` metres away."""
    pose = look_at(np.array([0.0, -depth_value, 1.0]), np.array([0.0, 0.0, 1.0]))
    depth = np.full((K.height, K.width), depth_value, np.float32)
    v, u = np.mgrid[:K.height, :K.width]
    phase = rng.uniform(0, 6, 3)
    rgb = np.stack([0.5 + 0.4 * np.sin(u / (5 + 2 * c) + v / 9 + phase[c]) for c in range(3)], -1)
    return (rgb * 255).astype(np.uint8), depth, pose


def test_insertion_backprojects_pixels():
    rng = np.random.default_rng()
    rgb, depth, pose = wall_frame(rng)
    depth[:5] = 0  # invalid rows get nothing
    where = unexplained_pixels(depth, None, InsertionConfig(max_depth=6.0))
    masks = rng.integers(0, 4, depth.shape).astype(np.int32)
    g, mask_id = gaussians_from_depth(rgb, depth, pose, K.fx, K.fy, K.cx, K.cy, where, 4, masks, **shape_of())
    v, u = np.mgrid[2:K.height:4, 2:K.width:4]
    keep = depth[v, u] > 0
    v, u = v[keep], u[keep]
    assert len(g) == len(v)
    # project the means back: they land on their pixels at their depth
    R, t = pose[:3, :3].T, -pose[:3, :3].T @ pose[:3, 3]
    cam = g.means.astype(np.float64) @ R.T + t
    assert np.allclose(cam[:, 2], 2.0, atol=1e-5)
    assert np.allclose(K.fx * cam[:, 0] / cam[:, 2] + K.cx, u, atol=1e-3)
    assert np.allclose(K.fy * cam[:, 1] / cam[:, 2] + K.cy, v, atol=1e-3)
    assert np.allclose(np.exp(g.log_scales), 4 * 2.0 / (0.5 * (K.fx + K.fy)), rtol=1e-5)
    assert np.allclose(g.colors, rgb[v, u] / 255.0, atol=1e-6)
    assert np.allclose(1 / (1 + np.exp(-g.opacity_logits)), 0.5)
    assert np.array_equal(mask_id, masks[v, u])


def test_edge_aware_insertion_narrows_footprints_at_depth_edges():
    """A wall at 2 m with a box 1 m nearer in its right half, and a hole: with edge_aware, footprints are the
    pixel distance to the nearest edge or hole pixel (1 at least, the stride at most); elsewhere as before."""
    from onlinepg_ti.mapping.insertion import depth_jumps

    rng = np.random.default_rng()
    rgb, depth, pose = wall_frame(rng)
    depth[:, 32:] = 1.0  # the step between columns 31 and 32
    depth[:4] = 0.0  # a hole along the top
    jumps = depth_jumps(depth)
    assert jumps[10:, 31:33].all() and not jumps[10:, :31].any() and not jumps[10:, 33:].any()
    where = depth > 0
    plain, _ = gaussians_from_depth(rgb, depth, pose, K.fx, K.fy, K.cx, K.cy, where, 4, **shape_of())
    aware, _ = gaussians_from_depth(rgb, depth, pose, K.fx, K.fy, K.cx, K.cy, where, 4, **shape_of(edge_aware=True))
    v, u = np.mgrid[2:K.height:4, 2:K.width:4]
    keep = depth[v, u] > 0
    v, u, z = v[keep], u[keep], depth[v, u][keep]
    f = 0.5 * (K.fx + K.fy)
    px_plain, px_aware = np.exp(plain.log_scales[:, 0]) * f / z, np.exp(aware.log_scales[:, 0]) * f / z
    assert np.allclose(px_plain, 4, rtol=1e-5)
    # the nearest edge or hole pixel: the step's columns 31 / 32 or the hole's last row 3 (L2 within 1 %)
    d_edge = np.minimum(np.minimum(np.abs(u - 31), np.abs(u - 32)), v - 3)
    want = np.clip(d_edge, 1, 4)
    assert np.allclose(px_aware, want, rtol=0.02), np.c_[u, v, px_aware, want][np.abs(px_aware - want) > 0.05 * want]
    assert (px_aware < 4).sum() >= 2 * K.height // 4 - 2  # the columns either side of the step narrowed
    np.testing.assert_array_equal(aware.means, plain.means)


def test_rotmat_to_quat_inverts_the_references_quat_to_rotmat():
    """Random rotations, and rotations by nearly 180 degrees about each axis (each branch of the conversion)."""
    from onlinepg_ti.mapping.insertion import rotmat_to_quat
    from onlinepg_ti.reference.raster import quat_to_rotmat

    rng = np.random.default_rng()
    q = rng.normal(size=(500, 4))
    near_pi = np.concatenate([np.c_[rng.uniform(-1e-3, 1e-3, (20, 1)), np.eye(3)[i] + rng.normal(0, 1e-2, (20, 3))]
                              for i in range(3)])
    q = np.concatenate([q, near_pi])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = quat_to_rotmat(q)
    got = rotmat_to_quat(R)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-12)
    assert (got[:, 0] >= 0).all()
    np.testing.assert_allclose(got, q * np.sign(q[:, :1]), atol=1e-9)  # q and -q are the same rotation
    np.testing.assert_allclose(quat_to_rotmat(got), R, atol=1e-9)


def tilted_plane_depth(n_cam: np.ndarray, offset: float, k=K) -> np.ndarray:
    """Depth image of the plane n . p = offset (camera coordinates, n towards the camera)."""
    v, u = np.mgrid[:k.height, :k.width]
    ray = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(u.shape)], -1)
    return (offset / (ray @ n_cam)).astype(np.float64)


def test_surface_frames_fit_the_plane_each_pixel_lies_on():
    """A tilted plane: every pixel's frame is orthonormal and right-handed, its normal the plane's (towards
    the camera), its first axis the ray's direction within the plane, cos the angle between normal and ray;
    with sensor noise the normals stay within a few degrees. Beside a depth step a pixel fits its own side;
    an isolated pixel, with too few neighbours on its surface, gets no frame."""
    from onlinepg_ti.mapping.insertion import surface_frames

    rng = np.random.default_rng()
    n = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), -1.0])
    n /= np.linalg.norm(n)
    depth = tilted_plane_depth(n, -2.0)
    assert (depth > 0).all()
    v, u = rng.integers(0, K.height, 40), rng.integers(0, K.width, 40)
    frames, cos, ok = surface_frames(depth, v, u, K.fx, K.fy, K.cx, K.cy, 4)
    assert ok.all()
    np.testing.assert_allclose(np.einsum("nki,nkj->nij", frames, frames), np.broadcast_to(np.eye(3), frames.shape),
                               atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(frames), 1.0, atol=1e-9)
    np.testing.assert_allclose(frames[:, :, 2], np.broadcast_to(n, (40, 3)), atol=1e-6)
    ray = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(40)], 1)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    np.testing.assert_allclose(cos, -(ray @ n), atol=1e-6)
    in_plane = ray - (ray @ n)[:, None] * n
    length = np.linalg.norm(in_plane, axis=1, keepdims=True)
    # the fit runs in float32: its normal is good to ~1e-7, and the direction of the ray's in-plane component,
    # of length sin(tilt), to that over sin(tilt) (a view facing the plane has almost none)
    assert (np.abs(frames[:, :, 0] - in_plane / length) <= 1e-6 / np.maximum(length, 1e-3)).all()

    noisy = depth * (1 + rng.normal(0, 0.002, depth.shape))  # 4 mm at 2 m
    frames, _, ok = surface_frames(noisy, v, u, K.fx, K.fy, K.cx, K.cy, 4)
    assert ok.all() and np.degrees(np.arccos(np.clip(frames[:, :, 2] @ n, -1, 1))).max() < 10

    step = depth.copy()
    step[:, 32:] = tilted_plane_depth(n, -1.0)[:, 32:]  # a parallel plane 1 m nearer on the right
    step[10, 5] = 0.9 * step[10, 5] - 0.5  # a lone pixel far in front of its neighbours
    vs, us = np.array([20, 20, 10]), np.array([31, 32, 5])
    frames, _, ok = surface_frames(step, vs, us, K.fx, K.fy, K.cx, K.cy, 4)
    assert ok.tolist() == [True, True, False]
    np.testing.assert_allclose(frames[:2, :, 2], np.broadcast_to(n, (2, 3)), atol=1e-6)  # the same orientation


def test_plane_depth_averages_the_noise_and_keeps_each_pixel_on_its_surface():
    """insert_depth="plane": on a noise-free tilted plane the ray-plane depth is the pixel's own; with
    sensor noise it lies much nearer the true depth than the pixel's; beside a depth step each pixel stays
    on its own side; a lone pixel with too few neighbours on its surface keeps its depth. gaussians_from_depth
    places the means there, and rejects an unknown mode."""
    from onlinepg_ti.mapping.insertion import plane_depth, plane_fits

    rng = np.random.default_rng()
    n = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), -1.0])
    n /= np.linalg.norm(n)
    depth = tilted_plane_depth(n, -2.0)
    v, u = rng.integers(0, K.height, 200), rng.integers(0, K.width, 200)
    fit = plane_fits(depth, v, u, K.fx, K.fy, K.cx, K.cy, 4)
    np.testing.assert_allclose(plane_depth(depth, v, u, K.fx, K.fy, K.cx, K.cy, fit), depth[v, u], rtol=1e-5)

    noisy = depth + rng.normal(0, 0.01, depth.shape)  # 1 cm
    fit = plane_fits(noisy, v, u, K.fx, K.fy, K.cx, K.cy, 4)
    placed = plane_depth(noisy, v, u, K.fx, K.fy, K.cx, K.cy, fit)
    raw_err, err = np.abs(noisy[v, u] - depth[v, u]).mean(), np.abs(placed - depth[v, u]).mean()
    assert err < 0.35 * raw_err, (err, raw_err)  # ~81 box pixels: ~1/9 of the noise away from the border

    step = depth.copy()
    step[:, 32:] = tilted_plane_depth(n, -1.0)[:, 32:]  # a parallel plane 1 m nearer on the right
    step[10, 5] = 0.9 * step[10, 5] - 0.5  # a lone pixel far in front of its neighbours
    vs, us = np.array([20, 20, 10]), np.array([31, 32, 5])
    fit = plane_fits(step, vs, us, K.fx, K.fy, K.cx, K.cy, 4)
    np.testing.assert_allclose(plane_depth(step, vs, us, K.fx, K.fy, K.cx, K.cy, fit), step[vs, us], rtol=1e-5)

    pose = look_at(np.array([0.3, -2.0, 1.2]), np.array([0.0, 0.0, 1.0]))
    rgb = np.zeros((K.height, K.width, 3), np.uint8)
    where = noisy > 0
    at_pixel, _ = gaussians_from_depth(rgb, noisy, pose, K.fx, K.fy, K.cx, K.cy, where, 4, **shape_of(shape="surface"))
    on_plane, _ = gaussians_from_depth(rgb, noisy, pose, K.fx, K.fy, K.cx, K.cy, where, 4,
                                   **shape_of(shape="surface", depth_at="plane"))
    cam = lambda g: (g.means.astype(np.float64) - pose[:3, 3]) @ pose[:3, :3]
    sv, su = np.nonzero(where[2::4, 2::4])
    truth = depth[2::4, 2::4][sv, su]
    assert np.abs(cam(on_plane)[:, 2] - truth).mean() < 0.5 * np.abs(cam(at_pixel)[:, 2] - truth).mean()
    with pytest.raises(ValueError, match="insertion depth"):
        gaussians_from_depth(rgb, noisy, pose, K.fx, K.fy, K.cx, K.cy, where, 4, **shape_of(depth_at="median"))


def keyframe_footprints(g: GaussianParams, pose: np.ndarray, k=K) -> np.ndarray:
    """(N, 2) sigmas in pixels (ascending) of each Gaussian's EWA footprint J W Sigma W^T J^T at ``pose``."""
    from onlinepg_ti.reference.raster import quat_to_rotmat

    R = quat_to_rotmat(g.quats.astype(np.float64))
    s = np.exp(g.log_scales.astype(np.float64))
    W = pose[:3, :3].T
    p = (g.means.astype(np.float64) - pose[:3, 3]) @ W.T
    cov = np.einsum("nij,nj,nkj->nik", R, s ** 2, R)
    J = np.zeros((len(p), 2, 3))
    J[:, 0, 0], J[:, 0, 2] = k.fx / p[:, 2], -k.fx * p[:, 0] / p[:, 2] ** 2
    J[:, 1, 1], J[:, 1, 2] = k.fy / p[:, 2], -k.fy * p[:, 1] / p[:, 2] ** 2
    T = J @ W
    return np.sqrt(np.linalg.eigvalsh(T @ cov @ np.transpose(T, (0, 2, 1))))


def test_surface_insertion_lays_gaussians_flat_with_the_isotropic_footprint(monkeypatch):
    """shape="surface" on a tilted plane: the means and colours are those of shape="isotropic"; each
    Gaussian's shortest axis is the plane's normal, SURFACE_THICKNESS of its in-plane sigma, and its in-plane
    axis along the tilt is stretched by 1 / cos(tilt). Why the stretch: in the keyframe's image a flat
    Gaussian then has exactly the isotropic one's footprint (the pixels it stands for; checked with a
    vanishing thickness), and its thickness widens that by at most the share SURFACE_THICKNESS."""
    from onlinepg_ti.mapping import insertion

    rng = np.random.default_rng()
    n = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), -1.0])
    n /= np.linalg.norm(n)
    depth = tilted_plane_depth(n, -2.0).astype(np.float32)
    pose = look_at(np.array([0.3, -2.0, 1.2]), np.array([0.0, 0.0, 1.0]))
    rgb = (rng.random((K.height, K.width, 3)) * 255).astype(np.uint8)
    where = depth > 0
    iso, _ = gaussians_from_depth(rgb, depth, pose, K.fx, K.fy, K.cx, K.cy, where, 4, **shape_of())
    flat, _ = gaussians_from_depth(rgb, depth, pose, K.fx, K.fy, K.cx, K.cy, where, 4, **shape_of(shape="surface"))
    np.testing.assert_array_equal(flat.means, iso.means)
    np.testing.assert_array_equal(flat.colors, iso.colors)
    from onlinepg_ti.reference.raster import quat_to_rotmat

    R = quat_to_rotmat(flat.quats.astype(np.float64))
    s = np.exp(flat.log_scales.astype(np.float64))
    sigma = np.exp(iso.log_scales[:, 0].astype(np.float64))
    np.testing.assert_allclose(R[:, :, 2], np.broadcast_to(pose[:3, :3] @ n, R[:, :, 2].shape), atol=1e-4)
    t = insertion.SURFACE_THICKNESS
    np.testing.assert_allclose(s[:, 2], t * sigma, rtol=1e-4)
    np.testing.assert_allclose(s[:, 1], sigma, rtol=1e-4)
    assert (s[:, 0] > sigma * 1.01).any() and (s[:, 0] >= sigma * (1 - 1e-4)).all()
    px_iso, px = keyframe_footprints(iso, pose), keyframe_footprints(flat, pose)
    assert (px >= px_iso * (1 - 1e-4)).all()
    assert (px ** 2 <= px_iso ** 2 + t ** 2 * px_iso[:, 1:] ** 2 + 1e-4).all()
    monkeypatch.setattr(insertion, "SURFACE_THICKNESS", 1e-6)
    thin, _ = gaussians_from_depth(rgb, depth, pose, K.fx, K.fy, K.cx, K.cy, where, 4, **shape_of(shape="surface"))
    np.testing.assert_allclose(keyframe_footprints(thin, pose), px_iso, rtol=1e-4)


def test_stretch_clearance_keeps_stretched_gaussians_on_their_surface():
    """A tilted wall that ends at a depth edge (a far wall behind its right part). Unbounded, Gaussians near
    the edge are stretched along the wall's plane past its end, where the keyframe sees the far wall; with
    stretch_clearance c, the points c sigmas out along each Gaussian's stretched axis all land on pixels
    whose observed depth is theirs (within 3 %), every stretch is between 1 and the unbounded one, and away
    from the edge it is the unbounded one."""
    from onlinepg_ti.mapping import insertion
    from onlinepg_ti.reference.raster import quat_to_rotmat

    k = Intrinsics(120.0, 124.0, 63.5, 47.5, 128, 96)
    rng = np.random.default_rng()
    tilt = rng.uniform(0.9, 1.2)  # the wall's normal 52-69 degrees off the optical axis, towards -x
    n = np.array([-np.sin(tilt), rng.uniform(-0.1, 0.1), -np.cos(tilt)])
    n /= np.linalg.norm(n)
    depth = tilted_plane_depth(n, -1.0, k)
    end = int(rng.integers(72, 88))
    depth[:, end:] = tilted_plane_depth(n, -2.5, k)[:, end:]  # a parallel wall behind, seen past the wall's end
    depth = depth.astype(np.float32)
    pose = np.eye(4)
    rgb = np.full((k.height, k.width, 3), 128, np.uint8)
    where = depth > 0
    c = 2.0

    def stretched_ends(g):
        R = quat_to_rotmat(g.quats.astype(np.float64))
        s = np.exp(g.log_scales[:, 0].astype(np.float64))
        out = []
        for sign in (-1.0, 1.0):
            p = g.means.astype(np.float64) + sign * c * s[:, None] * R[:, :, 0]
            u = np.rint(p[:, 0] / p[:, 2] * k.fx + k.cx).astype(int)
            v = np.rint(p[:, 1] / p[:, 2] * k.fy + k.cy).astype(int)
            inside = (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
            seen = depth[np.clip(v, 0, k.height - 1), np.clip(u, 0, k.width - 1)]
            out.append(~inside | (np.abs(seen - p[:, 2]) <= 0.03 * p[:, 2]))
        return out[0] & out[1]

    free, _ = gaussians_from_depth(rgb, depth, pose, k.fx, k.fy, k.cx, k.cy, where, 4, **shape_of(shape="surface"))
    kept, _ = gaussians_from_depth(rgb, depth, pose, k.fx, k.fy, k.cx, k.cy, where, 4,
                               **shape_of(shape="surface", stretch_clearance=c))
    np.testing.assert_array_equal(kept.means, free.means)
    assert not stretched_ends(free).all()  # unbounded, some reach past the wall's end
    stretched = np.exp(kept.log_scales[:, 0]) > np.exp(kept.log_scales[:, 1]) * (1 + 1e-4)
    assert stretched.any()
    assert stretched_ends(kept)[stretched].all()  # (where even an unstretched one spills over, it is left alone)
    s_free = np.exp(free.log_scales[:, 0].astype(np.float64))
    s_kept = np.exp(kept.log_scales[:, 0].astype(np.float64))
    sigma = np.exp(kept.log_scales[:, 1].astype(np.float64))
    assert (s_kept <= s_free * (1 + 1e-5)).all() and (s_kept >= sigma * (1 - 1e-5)).all()
    far = insertion.edge_distance(depth)[np.rint(kept.means[:, 1] / kept.means[:, 2] * k.fy + k.cy).astype(int),
                                         np.rint(kept.means[:, 0] / kept.means[:, 2] * k.fx + k.cx).astype(int)]
    far = far > 1.5 * c * 4 * insertion.MAX_TILT_STRETCH
    assert far.any()
    np.testing.assert_allclose(s_kept[far], s_free[far], rtol=1e-5)


def test_hole_fill_depth_takes_the_far_side_of_each_hole():
    """Each hole gets the farthest valid depth on its border, its own: a hole straddling a depth step reads
    the far side, one inside a surface that surface; beyond max_depth or with no border it stays 0."""
    from onlinepg_ti.mapping.insertion import hole_fill_depth

    rng = np.random.default_rng()
    depth = np.full((30, 40), 2.0, np.float32) + rng.uniform(0, 0.01, (30, 40)).astype(np.float32)
    depth[:, 20:] = 1.0  # a box 1 m nearer on the right
    depth[10:14, 17:24] = 0  # straddles the step
    depth[20:23, 30:33] = 0  # inside the box
    depth[2:4, 2:4] = 0  # inside the wall
    filled = hole_fill_depth(depth)
    valid = depth > 0
    np.testing.assert_array_equal(filled[valid], depth[valid])
    ring = lambda sl: depth[sl][depth[sl] > 0].max()
    assert np.all(filled[10:14, 17:24] == ring((slice(9, 15), slice(16, 25)))) and filled[10, 17] > 1.9
    assert np.all(filled[20:23, 30:33] == ring((slice(19, 24), slice(29, 34)))) and filled[20, 30] < 1.01
    assert np.all(filled[2:4, 2:4] == ring((slice(1, 5), slice(1, 5))))
    assert np.all(hole_fill_depth(depth, max_depth=1.5)[10:14, 17:24] == 0)  # its far side is too far
    assert np.all(hole_fill_depth(depth, max_depth=1.5)[20:23, 30:33] > 0)
    assert not hole_fill_depth(np.zeros((5, 6), np.float32)).any()
    np.testing.assert_array_equal(hole_fill_depth(np.ones((5, 6), np.float32)), np.ones((5, 6)))


def test_fill_holes_inserts_a_backdrop_where_depth_is_missing():
    """insert_fill_holes: a keyframe whose depth has a hole gets Gaussians there too, at the hole's filled
    depth; without it the hole gets none. The keyframe's own depth (the loss's) keeps its hole."""
    rng = np.random.default_rng()
    rgb, depth, pose = wall_frame(rng)
    depth[16:32, 20:44] = 0
    counts = {}
    for fill in (False, True):
        m = GaussianMapper(updated(MappingConfig(), {"iterations": 0, "insert.fill_holes": fill}))
        counts[fill] = m.add_keyframe(0, "0", rgb, depth, pose, K)
        assert (m.keyframes[0].depth == 0).any()
        R, t = pose[:3, :3].T, -pose[:3, :3].T @ pose[:3, 3]
        z = (m.store.params().means.astype(np.float64) @ R.T + t)[:, 2]
        assert np.allclose(z, 2.0, atol=1e-4)  # the hole's border is the wall
    hole_grid = int((depth[2::4, 2::4] == 0).sum())
    assert hole_grid > 0 and counts[True] == counts[False] + hole_grid


def test_unexplained_pixels_rule():
    H, W = 10, 12
    depth = np.full((H, W), 2.0, np.float32)
    alpha = np.ones((H, W), np.float32)
    rdepth = np.full((H, W), 2.0, np.float32) + np.random.default_rng().normal(0, 0.002, (H, W)).astype(np.float32)
    alpha[0, :] = 0.2  # not covered
    rdepth[1, 0] = 3.0  # the observed surface is far in front of the map: new geometry
    rdepth[2, 0] = 1.0  # the map is in front of the observation: inserting behind it would be useless
    depth[3, 0] = 0.0  # no depth
    out = RenderOutput(np.zeros((H, W, 3), np.float32), rdepth * alpha, alpha)
    m = unexplained_pixels(depth, out, InsertionConfig())
    want = np.zeros((H, W), bool)
    want[0, :] = True
    want[1, 0] = True
    assert np.array_equal(m, want)


def test_scaled_camera_moves_pixel_centres():
    cam = Camera(500.0, 510.0, 319.5, 239.5, 640, 480, np.eye(4))
    s = scaled_camera(cam, 0.5)
    assert (s.width, s.height) == (320, 240)
    X = np.array([0.3, -0.2, 2.0])
    u, v = cam.fx * X[0] / X[2] + cam.cx, cam.fy * X[1] / X[2] + cam.cy
    us, vs = s.fx * X[0] / X[2] + s.cx, s.fy * X[1] / X[2] + s.cy
    # pixel u' of the half image averages full pixels 2u' and 2u' + 1, centred at 2u' + 0.5
    assert np.isclose(2 * us + 0.5, u) and np.isclose(2 * vs + 0.5, v)


def test_resize_rgbd_keeps_invalid_depth_out():
    depth = np.full((8, 8), 2.0, np.float32)
    depth[0, 0] = 0.0
    rgb = np.full((8, 8, 3), 255, np.uint8)
    col, d = resize_rgbd(rgb, depth, 4, 4)
    assert d[0, 0] == 0.0 and np.allclose(d.ravel()[1:], 2.0) and np.allclose(col, 1.0)


def test_footprint_range_matches_a_loop_over_footprints():
    from onlinepg_ti.mapping.mapper import footprint_range

    rng = np.random.default_rng()
    for H, W, h, w in [(8, 8, 4, 4), (48, 64, 24, 32), (10, 7, 4, 3), (9, 9, 9, 9), (12, 10, 5, 5), (7, 11, 3, 2)]:
        d = rng.uniform(0.5, 5, (H, W)).astype(np.float32)
        lo, hi = footprint_range(d, w, h)
        for i in range(h):
            for j in range(w):
                # the input pixels an area resize averages into output pixel (i, j), partly covered ones included
                r0, r1 = int(np.floor(i * H / h + 1e-9)), int(np.ceil((i + 1) * H / h - 1e-9))
                c0, c1 = int(np.floor(j * W / w + 1e-9)), int(np.ceil((j + 1) * W / w - 1e-9))
                block = d[r0:r1, c0:c1]
                assert lo[i, j] == block.min() and hi[i, j] == block.max(), (H, W, h, w, i, j)


def test_resize_rgbd_drops_depth_averaged_across_an_edge():
    """A 2 m surface beside a 6 m one, the edge inside a half-resolution pixel: averaged, that pixel reads 4 m,
    where nothing is; with drop_mixed it is invalid. A slope of 1 cm per pixel is one surface and stays."""
    depth = np.full((8, 8), 6.0, np.float32)
    depth[:, :3] = 2.0  # the edge between columns 2 and 3: inside half-res column 1
    rgb = np.zeros((8, 8, 3), np.uint8)
    _, mixed = resize_rgbd(rgb, depth, 4, 4)
    _, dropped = resize_rgbd(rgb, depth, 4, 4, drop_mixed=True)
    assert np.allclose(mixed[:, 1], 4.0) and (dropped[:, 1] == 0).all()
    for d in (mixed, dropped):
        assert np.allclose(d[:, 0], 2.0) and np.allclose(d[:, 2:], 6.0)
    slope = 2.0 + 0.01 * np.arange(8, dtype=np.float32)[None, :].repeat(8, 0)
    np.testing.assert_array_equal(resize_rgbd(rgb, slope, 4, 4, drop_mixed=True)[1], resize_rgbd(rgb, slope, 4, 4)[1])


def test_history_draw_is_reproducible_and_valid():
    m = GaussianMapper(MappingConfig(), seed=7)
    for k in range(0, 30):
        h = m.history_for(k)
        assert len(h) == min(5, k) and len(set(h)) == len(h) and all(0 <= i < k for i in h)
        assert h == GaussianMapper(MappingConfig(), seed=7).history_for(k)
    draws = {tuple(m.history_for(20)) for m in (GaussianMapper(MappingConfig(), seed=s) for s in range(5))}
    assert len(draws) > 1  # the seed matters


def test_gap_history_draws_from_the_keyframes_and_the_gap_views_read_before():
    paper = GaussianMapper(MappingConfig(), seed=3)
    m = GaussianMapper(updated(MappingConfig(), {"insert.every": 4, "gap_history": True}), seed=3)
    m.gap_after = [1] * 4 + [2] * 4 + [3] * 4  # four gap views read after each of keyframes 0, 1 and 2
    for k in range(8):
        h = m.history_for(k)
        n_gap = sum(a <= k for a in m.gap_after)
        assert len(h) == min(5, k + n_gap) and len(set(h)) == len(h)
        assert all(0 <= i < k or 0 < -i <= n_gap for i in h), (k, h)
        same = GaussianMapper(updated(MappingConfig(), {"insert.every": 4, "gap_history": True}), seed=3)
        same.gap_after = list(m.gap_after)
        assert h == same.history_for(k)  # reproducible: a resumed run draws the same
    draws = [m.history_for(k) for k in range(1, 30)]
    assert any(i < 0 for h in draws for i in h) and any(i >= 0 for h in draws for i in h)
    m.gap_after = []  # no gap views: the paper's draw, the same numbers
    assert all(m.history_for(k) == paper.history_for(k) for k in range(30))


def test_gap_history_optimises_what_only_a_gap_frame_saw(arch):
    """A gap frame sees a strip of wall the keyframes do not. Without gap_history the next keyframe's views
    touch only the strip's Gaussians beside their image edge (a quarter of them move); with it the gap view
    is drawn as history (the pool holds keyframe 0 and it) and all of them are optimised. The state
    round-trips, and a restore without the gap views is refused."""
    rng = np.random.default_rng()
    moved = None
    for gap_history in (False, True):
        m, rgb, depth, pose = small_mapper(rng, iterations=10, **{"insert.every": 4, "gap_history": gap_history})
        m.optimize()
        moved = pose.copy()
        moved[:3, 3] += pose[:3, 0] * 0.5
        n = len(m)
        assert m.add_gap_frame(rgb, depth, moved, K, index=3, stem="3") > 0
        before = m.store.params().means[n:].copy()
        m.add_keyframe(1, "1", rgb, depth, pose, K)
        m.optimize()
        assert m.stats.history == ([0, -1] if gap_history else [0])
        gap = m.store.tag("keyframe") == -1
        assert gap.sum() == len(before)  # nothing pruned from the strip
        changed = np.abs(m.store.params().means[gap] - before).max(axis=1) > 0
        if gap_history:
            assert changed.mean() > 0.95, changed.mean()  # measured 1.0
            assert [v.index for v in m.gap_views] == [3] and m.gap_after == [1]
            assert m.gap_views[0].full_depth is None and m.keyframes[0].full_depth is not None  # owns nothing
            d = m.state_dict()
            again = GaussianMapper(m.cfg)
            again.load_state(d, m.keyframes, m.gap_views)
            assert again.gap_after == [1] and again.history_for(1) == m.history_for(1)
            assert m.gap_read == again.gap_read == [3]  # the frames read between keyframes (quality's read_seen)
            with pytest.raises(ValueError, match="gap views"):
                GaussianMapper(m.cfg).load_state(d, m.keyframes)
        else:
            assert m.gap_views == [] and changed.mean() < 0.4, changed.mean()  # measured 0.19-0.26
            assert m.gap_read == [3]  # read, though no view of it is kept


def small_mapper(rng, iterations=30, **settings):
    """A mapper of one wall keyframe; ``settings`` by their dotted names in ``mapping`` ("cull.depth": False)."""
    cfg = updated(MappingConfig(), {"iterations": iterations, "insert.stride": 2, **settings})
    m = GaussianMapper(cfg)
    rgb, depth, pose = wall_frame(rng)
    m.add_keyframe(0, "0", rgb, depth, pose, K)
    return m, rgb, depth, pose


def test_optimisation_improves_the_keyframe(arch):
    rng = np.random.default_rng()
    m, rgb, depth, pose = small_mapper(rng, iterations=0)
    cam = Camera.from_intrinsics(pose, K)
    err0 = np.abs(m.render(cam).color - rgb / 255.0).mean()
    m.cfg.iterations = 60
    m.optimize()
    err1 = np.abs(m.render(cam).color - rgb / 255.0).mean()
    assert err1 < 0.8 * err0, (err0, err1)
    assert m.stats.steps == 60 and m.stats.rejected_steps == 0 and m.store.finite()


def test_non_finite_step_is_rejected():
    rng = np.random.default_rng()
    m, *_ = small_mapper(rng, iterations=0)
    before = m.store.params().means.copy()
    n = len(m)
    bad = Gradients(np.full((n, 3), np.nan, np.float32), *(np.zeros((n, d), np.float32) for d in (3, 4)),
                    np.zeros(n, np.float32), np.zeros((n, 3), np.float32), np.zeros((n, 2), np.float32))
    assert not m._safe_step(bad, 0.1)
    huge = Gradients(*(np.zeros((n, d), np.float32) for d in (3, 3, 4)), np.zeros(n, np.float32),
                     np.zeros((n, 3), np.float32), np.zeros((n, 2), np.float32))
    m.adam.lr_means = np.inf  # a finite gradient, but the step itself overflows
    huge.means[:] = 1.0
    assert not m._safe_step(huge, 0.1)
    assert m.stats.rejected_steps == 2 and np.array_equal(m.store.params().means, before) and m.store.finite()


def test_insertion_skips_what_the_map_explains():
    rng = np.random.default_rng()
    m, rgb, depth, pose = small_mapper(rng, iterations=40)
    m.optimize()
    n = len(m)
    # the same view again: the optimised map explains it, so (almost) nothing is added
    added = m.add_keyframe(1, "1", rgb, depth, pose, K)
    assert added < 0.05 * n, (added, n)


def test_gap_frame_inserts_what_only_it_sees_and_keeps_no_view():
    rng = np.random.default_rng()
    m, rgb, depth, pose = small_mapper(rng, iterations=40)
    m.optimize()
    n, tags_before = len(m), m.store.tag("keyframe").copy()
    moved = pose.copy()
    moved[:3, 3] += pose[:3, 0] * 0.5  # half a metre to the camera's right: new wall on the right
    added = m.add_gap_frame(rgb, depth, moved, K)
    assert 0 < added < 0.6 * n, (added, n)
    assert len(m.keyframes) == 1 and m.stats.gap_frames == 1 and m.stats.gap_inserted == added
    tags = m.store.tag("keyframe")
    assert np.array_equal(tags[:n], tags_before) and (tags[n:] == -1).all() and (m.store.tag("mask_id")[n:] == -1).all()
    # they fill the strip the keyframe did not see: right of its right image edge (x > 2 m * 32.5 / 60)
    x = (m.store.params().means[n:] - pose[:3, 3]) @ pose[:3, 0]
    assert np.median(x) > 2.0 * (K.width - K.cx) / K.fx, np.median(x)
    again = m.add_gap_frame(rgb, depth, moved, K)  # now the map explains it (the new ones at opacity 0.5)
    assert again < 0.1 * added, (again, added)


def test_prune_removes_transparent_and_huge():
    rng = np.random.default_rng()
    m, *_ = small_mapper(rng, iterations=0)
    p = m.store.params()
    p.opacity_logits[:3] = -10.0
    p.log_scales[3:5] = np.log(2.0)
    n = len(m)
    assert m.prune() == 5 and len(m) == n - 5


def test_gaussian_ply_round_trip(tmp_path):
    from plyfile import PlyData

    from onlinepg_ti.io.gaussian_ply import COLUMNS, read_gaussian_ply, write_gaussian_ply

    rng = np.random.default_rng()
    n = 50
    g = GaussianParams.cast(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 4)),
                            rng.normal(size=n), rng.random((n, 3)))
    write_gaussian_ply(tmp_path / "map.ply", g)
    names = PlyData.read(str(tmp_path / "map.ply"))["vertex"].data.dtype.names
    assert list(names) == COLUMNS
    h = read_gaussian_ply(tmp_path / "map.ply")
    for k in ("means", "log_scales", "quats", "opacity_logits"):
        assert np.array_equal(getattr(g, k), getattr(h, k)), k
    assert np.allclose(g.colors, h.colors, atol=1e-6)


def test_store_and_fusion_state_round_trip():
    from onlinepg_ti.mapping.gaussians import GaussianStore
    from onlinepg_ti.panoptic.baseline import ReferenceFusion

    rng = np.random.default_rng()
    m, *_ = small_mapper(rng, iterations=3)
    m.optimize()
    s = GaussianStore.from_state(m.store.state_dict())
    for k in ("means", "colors", "opacity_logits"):
        assert np.array_equal(getattr(s.params(), k), getattr(m.store.params(), k))
    assert s.step_count == m.store.step_count and np.array_equal(s.tag("mask_id"), m.store.tag("mask_id"))
    f = ReferenceFusion()
    f._grow(10)
    f.dim = 4
    f._F = rng.random((len(f._keys), 4)).astype(np.float32)
    f._rows_for(np.array([5, 1, 9], np.int64))
    g = ReferenceFusion()
    g.load_state(f.state_dict())
    assert g.n == 3 and np.array_equal(g._sorted_keys, [1, 5, 9]) and np.array_equal(g._F[:3], f._F[:3])


def test_visible_only_leaves_unseen_gaussians_and_their_moments_alone():
    rng = np.random.default_rng()
    m, rgb, depth, pose = small_mapper(rng, iterations=5)
    m.optimize()  # every Gaussian has Adam moments now
    n_seen = len(m)
    far = GaussianParams(np.array([[0.0, -30.0, 1.0], [40.0, 0.0, 1.0]], np.float32),  # behind / beside the camera
                         np.full((2, 3), -3.0, np.float32), np.tile(np.float32([1, 0, 0, 0]), (2, 1)),
                         np.zeros(2, np.float32), np.full((2, 3), 0.5, np.float32))
    m.store.append(far)
    m.store._m["means"][n_seen:] = 0.3  # stale momentum: dense Adam would move them with zero gradient
    m.store._v["means"][n_seen:] = 0.01
    before = m.store.state_dict()
    m.optimize()
    after = m.store.state_dict()
    assert m.stats.optimised == n_seen
    for k in before:
        if k.startswith(("p/", "m/", "v/")):
            assert np.array_equal(after[k][n_seen:], before[k][n_seen:]), k  # unseen: untouched
    assert not np.array_equal(after["p/means"][:n_seen], before["p/means"][:n_seen])  # seen: optimised
    assert after["step_count"] == before["step_count"] + 5
    # the dense schedule (no culling at all) moves the unseen ones by their moments
    m.cfg.cull.visible_only = m.cfg.cull.occlusion = False
    m.store.restore(before)
    m.optimize()
    assert not np.array_equal(m.store.params().means[n_seen:], before["p/means"][n_seen:])


@pytest.mark.parametrize("flag", ["cull.visible_only", "cull.occlusion", "cull.depth"])
def test_culling_changes_nothing_when_everything_is_seen_and_reached(flag):
    """mapping.cull's visible_only, occlusion and depth drop only Gaussians outside or behind the views: on a wall
    the one view sees whole, the map is the dense schedule's, bit for bit."""
    seed = int(np.random.default_rng().integers(1 << 30))
    stores = []
    for on in (True, False):
        m, *_ = small_mapper(np.random.default_rng(seed), iterations=6, **{flag: on})
        m.optimize()
        assert m.stats.optimised == len(m)
        stores.append(m.store.state_dict())
    for k in stores[0]:
        assert np.array_equal(stores[0][k], stores[1][k]), k


def test_each_view_renders_only_the_gaussians_touching_it(arch):
    """With visible_only, a view renders only the Gaussians that touch it, not all that touch one of the 6
    views: the others fall in none of its bins, so the map is bit for bit the one rendering the union gives
    (on every arch).
    Views: the wall head-on, a closer one seeing part of it, and the newest looking away (touches nothing)."""
    from onlinepg_ti.mapping.mapper import KeyframeView

    seed = int(np.random.default_rng().integers(1 << 30))
    stores, rendered = [], []
    for per_view in (True, False):
        rng = np.random.default_rng(seed)
        m, rgb, depth, pose = small_mapper(rng, iterations=4, **{"cull.depth": False})
        m.optimize()
        for k, (eye, at) in enumerate([((0.6, -1.0, 1.2), (0.6, 0.0, 1.2)), ((0.0, -2.0, 1.0), (0.0, -4.0, 1.0))]):
            cam = Camera.from_intrinsics(look_at(np.array(eye), np.array(at)), K)
            m.keyframes.append(KeyframeView(k + 1, str(k + 1), (rgb / 255.0).astype(np.float32),
                                            np.full((K.height, K.width), 1.0, np.float32), cam))
        m.cfg.history_keyframes = 2
        each = m.touching_each(m.views_for(2))
        counts = [int(t.sum()) for t in each]
        assert counts[0] == 0 and counts[1] == len(m) and 0 < counts[2] < len(m), counts  # newest first
        if not per_view:  # every view renders the union, as before
            own = m.touching_each
            m.touching_each = lambda views: [np.logical_or.reduce(own(views))] * len(views)
        sizes = []
        real = m.view_loss
        m.view_loss = lambda view, w, total, store=None, rows=None, *a, **kw: (
            sizes.append(len(store) if rows is None else len(rows)) or real(view, w, total, store, rows, *a, **kw))
        m.optimize()
        stores.append(m.store.state_dict())
        rendered.append(sizes[:3])
    assert rendered[0] == counts and rendered[1] == [counts[1]] * 3
    for k in stores[0]:
        assert np.array_equal(stores[0][k], stores[1][k]), k


def test_keyframe_seen_checks_frustum_validity_and_occlusion():
    """keyframe_seen against hand-made cases: a wall at 2 m seen by a keyframe that sees half of it, has a hole
    and an occluder; at another resolution."""
    from onlinepg_ti.mapping.quality import keyframe_seen
    from onlinepg_ti.raster.rasterizer import Camera

    W, H = 40, 30
    view = Camera(30.0, 30.0, (W - 1) / 2, (H - 1) / 2, W, H, np.eye(4))
    depth = np.full((H, W), 2.0, np.float32)
    depth[0, 0] = 0  # invalid: never seen
    assert keyframe_seen(depth, view, []).sum() == 0
    same = keyframe_seen(depth, view, [(depth, view)])
    assert same.sum() == H * W - 1 and not same[0, 0]
    # a keyframe shifted 0.5 m right sees the wall from x >= -0.5 + ... : exactly the points inside its image
    pose = np.eye(4)
    pose[0, 3] = 0.5
    kf = Camera(15.0, 15.0, (W / 2 - 1) / 2, (H / 2 - 1) / 2, W // 2, H // 2, pose)  # half resolution
    kd = np.full((H // 2, W // 2), 2.0, np.float32)
    kd[:, :3] = 0  # a hole in its depth
    kd[:4, :] = 1.0  # an occluder 1 m in front of the wall
    got = keyframe_seen(depth, view, [(kd, kf)])
    vv, uu = np.mgrid[0:H, 0:W]
    x = (uu - view.cx) / view.fx * 2.0 - 0.5  # in the keyframe's frame
    y = (vv - view.cy) / view.fy * 2.0
    ku = np.round(x / 2.0 * kf.fx + kf.cx).astype(int)
    kv = np.round(y / 2.0 * kf.fy + kf.cy).astype(int)
    inside = (ku >= 0) & (ku < kf.width) & (kv >= 0) & (kv < kf.height)
    expect = inside & (depth > 0)
    expect[inside] &= kd[kv[inside], ku[inside]] == 2.0
    assert expect.sum() > 100 and (~expect & (depth > 0)).sum() > 100  # both kinds present
    np.testing.assert_array_equal(got, expect)


def test_psnr_protocols_on_hand_made_images():
    """psnr over every pixel, and SplaTAM's protocol (both images zeroed where depth is invalid, MSE over
    all pixels), against values worked out by hand on fresh random images."""
    from onlinepg_ti.mapping.quality import psnr, psnr_depth_masked

    rng = np.random.default_rng()
    H, W = 12, 10
    target = rng.uniform(0, 1, (H, W, 3)).astype(np.float32)
    target[5, 5] = 0.5
    rendered = target.copy()
    depth = np.ones((H, W), np.float32)
    depth[:3] = 0  # 30 of 120 pixels without depth
    rendered[:3] = 1.0 - target[:3]  # wrong only where depth is invalid
    rendered[5, 5] += 0.2  # and one channel triple off by 0.2 elsewhere
    err_valid = 3 * 0.2 ** 2
    err_invalid = float(((1.0 - 2 * target[:3]) ** 2).sum())
    n = H * W * 3
    assert abs(psnr_depth_masked(rendered, target, depth) - (-10 * np.log10(err_valid / n))) < 1e-3
    assert abs(psnr(rendered, target) - (-10 * np.log10((err_valid + err_invalid) / n))) < 1e-3
    # all-valid depth makes the two protocols one, clipping included
    assert psnr_depth_masked(rendered + 2.0, target, np.ones((H, W))) == psnr(rendered + 2.0, target)


def test_view_quality_reads_the_depth_asked_for():
    """view_quality's headline depth L1 is the reading ``depth_read`` names; each reading is reported, the
    median only for a render that has one (a pixel without a median reads the normalized depth)."""
    from onlinepg_ti.mapping.quality import view_quality

    rng = np.random.default_rng()
    H, W = 8, 9
    depth = rng.uniform(1, 3, (H, W)).astype(np.float32)
    alpha = np.full((H, W), 0.8, np.float32)
    alpha[0] = 0.3  # no median on the first row
    median = np.where(alpha >= 0.5, depth + 0.01, 0.0).astype(np.float32)  # 1 cm off where it exists
    summed = (depth + 0.05) * alpha  # the normalized reading is 5 cm off
    out = RenderOutput(rng.uniform(0, 1, (H, W, 3)).astype(np.float32), summed, alpha, median=median)
    rgb = rng.uniform(0, 1, (H, W, 3)).astype(np.float32)
    q = view_quality(out, rgb, depth, depth_read="median")
    first_row = np.abs(summed[0] / 0.5 - depth[0]).sum()  # normalized with the floor 0.5
    want = (first_row + 0.01 * (H - 1) * W) / (H * W) * 100
    assert q["depth_l1_cm"] == pytest.approx(q["depth_l1_cm_median"]) == pytest.approx(want, rel=1e-4)
    assert q["depth_l1_cm_normalized"] > q["depth_l1_cm_median"]
    assert view_quality(out, rgb, depth, depth_read="normalized")["depth_l1_cm"] == q["depth_l1_cm_normalized"]
    assert "depth_l1_cm_surface" not in q  # a render without its surface depth
    surface = np.where(median > 0, depth - 0.02, 0.0).astype(np.float32)  # 2 cm off where there is a median
    q_s = view_quality(RenderOutput(out.color, summed, alpha, median=median, surface=surface), rgb, depth,
                       depth_read="surface")
    assert q_s["depth_l1_cm"] == q_s["depth_l1_cm_surface"] == pytest.approx((first_row + 0.02 * (H - 1) * W)
                                                                             / (H * W) * 100, rel=1e-4)
    assert q_s["depth_l1_cm_median"] == q["depth_l1_cm_median"]
    plain = RenderOutput(out.color, summed, alpha)
    assert "depth_l1_cm_median" not in view_quality(plain, rgb, depth, depth_read="normalized")
    with pytest.raises(ValueError, match="median"):
        view_quality(plain, rgb, depth, depth_read="median")


def test_occlusion_cull_leaves_hidden_gaussians_and_their_moments_alone():
    """Gaussians behind an opaque wall touch the view but no pixel reaches them: after the first iteration
    they are dropped, so their parameters and stale Adam moments stay as they were; without the cull the
    moments move them."""
    rng = np.random.default_rng()
    m, rgb, depth, pose = small_mapper(rng, iterations=5, **{"cull.depth": False})  # the depth cull would drop them first
    m.optimize()
    n_wall = len(m)
    m.store._p["opacity_logits"][:n_wall] = 8.0  # opaque: every pixel saturates on the wall
    k = 20
    hidden = GaussianParams.cast(np.stack([rng.uniform(-0.5, 0.5, k), rng.uniform(1.5, 3.0, k),
                                           rng.uniform(0.7, 1.3, k)], 1),  # the wall is the plane y = 0
                                 np.full((k, 3), -3.0), np.tile([1.0, 0, 0, 0], (k, 1)), np.zeros(k),
                                 rng.uniform(0, 1, (k, 3)))
    m.store.append(hidden)
    m.store._m["means"][n_wall:] = 0.3
    m.store._v["means"][n_wall:] = 0.01
    before = m.store.state_dict()
    m.optimize()
    after = m.store.state_dict()
    # (a wall Gaussian may hide behind its opaque neighbours too)
    assert m.stats.touching == n_wall + k and 0.9 * n_wall < m.stats.optimised <= n_wall
    for key in before:
        if key.startswith(("p/", "m/", "v/")):
            assert np.array_equal(after[key][n_wall:], before[key][n_wall:]), key
    assert not np.array_equal(after["p/means"][:n_wall], before["p/means"][:n_wall])
    m.cfg.cull.occlusion = False
    m.store.restore(before)
    m.optimize()
    assert m.stats.optimised == n_wall + k
    assert not np.array_equal(m.store.params().means[n_wall:], before["p/means"][n_wall:])


def test_view_quality_seen_exact_ceiling():
    """psnr_seen_exact replaces the seen pixels by the truth: all seen is exact (inf), none seen is the PSNR."""
    from onlinepg_ti.mapping.quality import view_quality

    rng = np.random.default_rng()
    H, W = 8, 9
    rgb = rng.integers(0, 256, (H, W, 3)).astype(np.uint8)
    depth = rng.uniform(0.5, 3, (H, W)).astype(np.float32)
    out = RenderOutput(rng.uniform(0, 1, (H, W, 3)).astype(np.float32), depth, np.ones((H, W), np.float32))
    none = view_quality(out, rgb, depth, np.zeros((H, W), bool))
    assert none["psnr_seen_exact"] == none["psnr"] and none["kf_seen"] == 0
    assert view_quality(out, rgb, depth, np.ones((H, W), bool))["psnr_seen_exact"] == float("inf")
    half = np.zeros((H, W), bool)
    half[:4] = True
    q = view_quality(out, rgb, depth, half)
    err = (out.color - rgb / 255.0) ** 2
    assert abs(q["psnr_seen_exact"] + 10 * np.log10(err[4:].sum() / err.size)) < 1e-3 and q["kf_seen"] == 0.5


def optimise_from(m, state, **settings):
    """Restore ``state``, set the mapping ``settings``, optimise once: (a copy of the stats, the store's state)."""
    import copy

    m.store.restore(state)
    m.cfg = updated(m.cfg, settings)
    m.optimize()
    return copy.deepcopy(m.stats), m.store.state_dict()


def test_occlusion_cull_renders_each_view_with_what_it_reached():
    """Two views of an opaque wall from either side, an opaque sheet behind it for the first: both views
    reach something, so nearly every Gaussian keeps being optimised, but the first view stops rendering the
    sheet and the second the wall it hides: fewer pairs per render, nearly the same map as without the cull."""
    from onlinepg_ti.mapping.mapper import KeyframeView

    rng = np.random.default_rng()
    m, rgb, depth, pose = small_mapper(rng, iterations=5, **{"cull.depth": False})  # the occlusion cull alone
    m.optimize()
    n_wall = len(m)
    m.store._p["opacity_logits"][:n_wall] = 8.0
    xs, zs = np.meshgrid(np.arange(-1.2, 1.2, 0.06), np.arange(0.3, 1.7, 0.06))  # an opaque sheet behind
    k = xs.size
    cluster = GaussianParams.cast(np.stack([xs.ravel(), rng.uniform(0.5, 0.6, k), zs.ravel()], 1),
                                  np.full((k, 3), np.log(0.05)), np.tile([1.0, 0, 0, 0], (k, 1)), np.full(k, 6.0),
                                  rng.uniform(0, 1, (k, 3)))
    m.store.append(cluster)
    back = Camera.from_intrinsics(look_at(np.array([0.0, 2.5, 1.0]), np.array([0.0, 0.0, 1.0])), K)
    col_b, d_b = rgb / 255.0, np.full((K.height, K.width), 1.9, np.float32)
    m.keyframes.append(KeyframeView(1, "1", col_b.astype(np.float32), d_b, back))
    before = m.store.state_dict()
    (off, s_off), (on, s_on) = (optimise_from(m, before, **{"cull.occlusion": c}) for c in (False, True))
    t_off, o_off, p_off, means_off = off.touching, off.optimised, off.pairs_per_render, s_off["p/means"]
    t_on, o_on, p_on, means_on = on.touching, on.optimised, on.pairs_per_render, s_on["p/means"]
    assert t_on == t_off == n_wall + k and o_off == n_wall + k
    assert o_on > 0.8 * (n_wall + k)  # each side is seen by one view: little is dropped for good
    assert p_on < 0.9 * p_off, (p_on, p_off)
    assert np.abs(means_on - means_off).max() < 0.01


def test_behind_observed_depth_on_hand_made_cases():
    """A wall 2 m in front of the camera, a hole in its depth and a far strip: which Gaussians are culled."""
    from onlinepg_ti.mapping.depth_cull import DepthCullConfig, behind_observed_depth

    cam = Camera.from_intrinsics(np.eye(4), K)  # looks down +z
    depth = np.full((K.height, K.width), 2.0, np.float32)
    depth[:12, :20] = 0.0  # an L-shaped hole in the top left corner
    depth[:20, :12] = 0.0
    depth[:, 56:] = 4.0  # a far strip on the right
    depth[30:48:3, 10:30:3] = 0.0  # scattered dropouts: 1 in 9 pixels
    depth[38:48, 38:48] = 0.0  # a hole ...
    depth[38:48:2, 38:48:2] = 2.0  # ... with a few valid pixels: a quarter of it
    px = lambda u, v, z: [(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z]
    cases = [  # (centre, sigma, culled?)
        (px(30, 24, 1.5), 0.01, False),  # in front
        (px(30, 24, 2.05), 0.01, False),  # on the surface, within the margin
        (px(30, 24, 3.0), 0.01, True),  # behind
        (px(30, 24, 2.15), 0.01, True),  # just behind the 10 cm margin
        (px(30, 24, 2.2), 0.04, False),  # behind, but its 3-sigma near side comes within the margin
        (px(30, 24, 2.3), 0.04, True),  # ... and a little farther it does not
        (px(30, 24, 3.0), 0.2, False),  # behind, but its footprint is wider than the test window
        (px(7, 7, 3.0), 0.01, False),  # behind a hole: no claim
        (px(12, 12, 3.0), 0.01, False),  # on valid depth, but most of its box is the hole
        (px(20, 38, 3.0), 0.01, True),  # behind valid depth among scattered dropouts
        (px(42, 42, 3.0), 0.01, False),  # behind a valid pixel of a mostly invalid box
        (px(53, 24, 3.0), 0.01, False),  # 3 px left of the far strip: the window sees the far surface
        (px(45, 24, 3.0), 0.01, True),  # far enough from it
        (px(80, 24, 3.0), 0.01, False),  # outside the image
        ([0.0, 0.0, -3.0], 0.01, False),  # behind the camera
    ]
    means = np.array([c[0] for c in cases])
    g = GaussianParams.cast(means, np.log(np.array([c[1] for c in cases]))[:, None].repeat(3, 1),
                            np.tile([1.0, 0, 0, 0], (len(cases), 1)), np.zeros(len(cases)), np.zeros((len(cases), 3)))
    got = behind_observed_depth(g, cam, depth, DepthCullConfig(margin=0.10, margin_rel=0.05, window=9,
                                                               max_window=9))  # one fixed box
    assert got.tolist() == [c[2] for c in cases]
    assert behind_observed_depth(GaussianParams.cast(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)),
                                                     np.zeros(0), np.zeros((0, 3))), cam, depth).shape == (0,)


def _behind_brute_force(g, cam, depth, cfg):
    """behind_observed_depth's rule, one Gaussian at a time with explicit loops over its box."""
    R, t = cam.world_to_camera()
    out = []
    for mean, ls in zip(g.means.astype(np.float64), g.log_scales.astype(np.float64)):
        p = np.asarray(R, np.float64) @ mean + np.asarray(t, np.float64)
        z = p[2]
        ext = 3.0 * np.exp(ls.max())
        if z <= cam.near:
            out.append(False)
            continue
        u, v = int(np.round(p[0] / z * cam.fx + cam.cx)), int(np.round(p[1] / z * cam.fy + cam.cy))
        r = ext * 0.5 * (cam.fx + cam.fy) / z
        half = cfg.window // 2
        while r > half and 2 * max(2 * half, half + 1) + 1 <= cfg.max_window:
            half = max(2 * half, half + 1)
        if not (0 <= u < cam.width and 0 <= v < cam.height) or r > half or not depth[v, u] > 0:
            out.append(False)
            continue
        n_valid, far = 0, 0.0
        for y in range(v - half, v + half + 1):
            for x in range(u - half, u + half + 1):
                yy, xx = min(max(y, 0), cam.height - 1), min(max(x, 0), cam.width - 1)  # replicated border
                if depth[yy, xx] > 0:
                    n_valid += 1
                    far = max(far, float(depth[yy, xx]))
        if n_valid < cfg.min_valid * (2 * half + 1) ** 2 - 1e-6:
            out.append(False)
            continue
        out.append(bool(z - ext > far + max(cfg.margin, cfg.margin_rel * far)))
    return np.array(out)


@pytest.mark.parametrize("window,max_window", [(9, 9), (9, 33), (3, 17)])
def test_behind_observed_depth_matches_a_brute_force_loop(window, max_window):
    """Random depth (surfaces, jumps, holes) and Gaussians of every footprint, in front of and behind it: the
    vectorised test agrees with the per-Gaussian loop, fixed box and growing boxes alike."""
    from onlinepg_ti.mapping.depth_cull import DepthCullConfig, behind_observed_depth

    rng = np.random.default_rng()
    cam = Camera.from_intrinsics(np.eye(4), K)
    depth = np.full((K.height, K.width), rng.uniform(1.5, 2.5), np.float32)
    for _ in range(4):  # boxes of other depths and holes
        y, x = rng.integers(0, K.height - 4), rng.integers(0, K.width - 4)
        h, w = rng.integers(3, 20, 2)
        depth[y:y + h, x:x + w] = 0.0 if rng.uniform() < 0.3 else rng.uniform(0.8, 4.0)
    depth[rng.uniform(size=depth.shape) < 0.05] = 0.0  # dropouts
    n = 400
    u, v = rng.uniform(-5, K.width + 5, n), rng.uniform(-5, K.height + 5, n)
    z = rng.uniform(0.5, 6.0, n)
    means = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], 1)
    log_scales = np.log(rng.uniform(0.002, 0.3, n))[:, None] + rng.normal(0, 0.3, (n, 3))
    g = GaussianParams.cast(means, log_scales, np.tile([1.0, 0, 0, 0], (n, 1)), np.zeros(n), np.zeros((n, 3)))
    cfg = DepthCullConfig(margin=0.10, margin_rel=0.05, window=window, max_window=max_window)
    got = behind_observed_depth(g, cam, depth, cfg)
    want = _behind_brute_force(g, cam, depth, cfg)
    assert want.any() and not want.all()
    np.testing.assert_array_equal(got, want)


def test_wider_boxes_cull_wide_gaussians_behind_a_wall_but_not_beside_a_far_surface():
    """A Gaussian too wide for the 9-pixel box is tested in a 17-pixel one: culled behind a wall, kept where
    that box reaches a farther surface."""
    from onlinepg_ti.mapping.depth_cull import DepthCullConfig, behind_observed_depth

    cam = Camera.from_intrinsics(np.eye(4), K)
    depth = np.full((K.height, K.width), 2.0, np.float32)
    depth[:, 56:] = 4.0  # a far strip on the right
    px = lambda u, v, z: [(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z]
    z = 3.0
    sigma = 6.0 * z / (3.0 * 0.5 * (K.fx + K.fy))  # a 3-sigma footprint of 6 px: > 4 (box 9), <= 8 (box 17)
    centres = [px(30, 24, z), px(50, 24, z)]  # 26 px and 6 px left of the strip
    g = GaussianParams.cast(np.array(centres), np.full((2, 3), np.log(sigma)), np.tile([1.0, 0, 0, 0], (2, 1)),
                            np.zeros(2), np.zeros((2, 3)))
    fixed = behind_observed_depth(g, cam, depth, DepthCullConfig(window=9, max_window=9))
    grown = behind_observed_depth(g, cam, depth, DepthCullConfig(window=9, max_window=33))
    assert fixed.tolist() == [False, False]
    assert grown.tolist() == [True, False]


def test_behind_centre_depth_tests_the_centre_pixel_only():
    """The diagnostic's one-pixel rule on the hand-made wall: a Gaussian 3 px beside a far strip, which the
    box cull keeps, is behind the wall at its centre; a hole, the image's edge and the margin still count."""
    from onlinepg_ti.mapping.depth_cull import DepthCullConfig, behind_centre_depth, behind_observed_depth

    cam = Camera.from_intrinsics(np.eye(4), K)
    depth = np.full((K.height, K.width), 2.0, np.float32)
    depth[:, 56:] = 4.0  # a far strip on the right
    depth[5:10, 5:10] = 0.0  # a hole
    px = lambda u, v, z: [(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z]
    cases = [  # (centre, sigma, behind at the centre pixel?)
        (px(53, 24, 3.0), 0.01, True),  # beside the strip: the box sees 4 m, the centre pixel 2 m
        (px(60, 24, 3.0), 0.01, False),  # in front of the strip
        (px(60, 24, 4.5), 0.01, True),  # behind the strip by more than 5 % of 4 m
        (px(30, 24, 2.15), 0.01, True),  # just past the 10 cm margin
        (px(30, 24, 2.2), 0.04, False),  # its 3-sigma near side is within the margin
        (px(7, 7, 3.0), 0.01, False),  # behind a hole: no claim
        (px(80, 24, 3.0), 0.01, False),  # outside the image
        ([0.0, 0.0, -3.0], 0.01, False),  # behind the camera
    ]
    g = GaussianParams.cast(np.array([c[0] for c in cases]),
                            np.log(np.array([c[1] for c in cases]))[:, None].repeat(3, 1),
                            np.tile([1.0, 0, 0, 0], (len(cases), 1)), np.zeros(len(cases)), np.zeros((len(cases), 3)))
    cfg = DepthCullConfig(margin=0.10, margin_rel=0.05, window=9, max_window=9)
    assert behind_centre_depth(g, cam, depth, cfg).tolist() == [c[2] for c in cases]
    assert not behind_observed_depth(g, cam, depth, cfg)[0]  # what the box cull keeps and the diagnostic finds


def test_depth_cull_box_sizes():
    from onlinepg_ti.mapping.depth_cull import box_sizes

    assert box_sizes(9, 33) == [9, 17, 33] and box_sizes(9, 9) == [9] and box_sizes(9, 20) == [9, 17]
    assert box_sizes(1, 9) == [1, 3, 5, 9]


def behind_the_wall(rng, k: int) -> GaussianParams:
    """``k`` small opaque Gaussians 1-2 m behind ``wall_frame``'s wall (the plane y = 0), inside its view."""
    return GaussianParams.cast(np.stack([rng.uniform(-0.5, 0.5, k), rng.uniform(1.0, 2.0, k),
                                         rng.uniform(0.7, 1.3, k)], 1),
                               np.full((k, 3), np.log(0.03)), np.tile([1.0, 0, 0, 0], (k, 1)), np.full(k, 3.0),
                               rng.uniform(0, 1, (k, 3)))


def test_depth_cull_leaves_gaussians_behind_the_observed_surface_alone():
    """Gaussians behind a half-transparent wall are reached through it, so the occlusion cull keeps them; the
    depth cull knows from the sensor that the wall is there: they are not rendered (fewer pairs per render),
    and their parameters and Adam moments stay as they were; without it they are optimised."""
    rng = np.random.default_rng()
    m, rgb, depth, pose = small_mapper(rng, iterations=5)
    m.optimize()
    n_wall = len(m)
    m.store._p["opacity_logits"][:n_wall] = 0.0  # opacity 0.5: pixels do not saturate on the wall
    k = 30
    m.store.append(behind_the_wall(rng, k))
    m.store._m["means"][n_wall:] = 0.3
    before = m.store.state_dict()
    runs = {}
    for on in (True, False):
        st, state = optimise_from(m, before, **{"cull.depth": on})
        runs[on] = (st.behind, st.optimised, st.pairs_per_render, state)
    behind, optimised, pairs, after = runs[True]
    assert behind == k and optimised <= n_wall
    for key in before:
        if key.startswith(("p/", "m/", "v/")):
            assert np.array_equal(after[key][n_wall:], before[key][n_wall:]), key
    assert not np.array_equal(after["p/means"][:n_wall], before["p/means"][:n_wall])
    behind_off, optimised_off, pairs_off, after_off = runs[False]
    assert behind_off == 0 and optimised_off == n_wall + k and pairs < pairs_off
    assert not np.array_equal(after_off["p/colors"][n_wall:], before["p/colors"][n_wall:])


def free_space_loop(g, cam, depth, margin=0.10, margin_rel=0.05):
    """``in_observed_free_space`` one Gaussian at a time, as its docstring says."""
    R, t = cam.world_to_camera()
    out = np.zeros(len(g), bool)
    H, W = depth.shape
    for i in range(len(g)):
        x, y, z = R @ g.means[i].astype(np.float64) + t
        if z <= cam.near:
            continue
        u, v = int(np.round(x / z * cam.fx + cam.cx)), int(np.round(y / z * cam.fy + cam.cy))
        if not (0 <= u < W and 0 <= v < H) or not (1 <= u < W - 1 and 1 <= v < H - 1):
            continue  # the 3 x 3 box must lie in the image
        box = depth[v - 1:v + 2, u - 1:u + 2]
        if not (box > 0).all():
            continue
        d = box.min()
        reach = 3 * np.exp(g.log_scales[i].astype(np.float64).max())
        out[i] = z + reach < d - max(margin, margin_rel * d)
    return out


def test_in_observed_free_space_matches_a_loop_on_random_gaussians():
    from onlinepg_ti.mapping.free_space import in_observed_free_space

    rng = np.random.default_rng()
    cam = Camera.from_intrinsics(look_at(np.array([0.0, -2.0, 1.0]), np.array([0.0, 0.0, 1.0])), K)
    blocks = rng.uniform(1.5, 4.0, (K.height // 8, K.width // 8))  # surfaces 8 px wide, with depth edges
    depth = np.kron(blocks, np.ones((8, 8))).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.02] = 0.0
    n = 6000  # about 265 in free space (40 seeds: 201 at least); 3000 gave 133 on average, 91 once in CI
    means = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1.8, 2.5, n), rng.uniform(-0.5, 2.5, n)], 1)
    g = GaussianParams.cast(means, np.log(rng.uniform(0.005, 0.2, (n, 3))), rng.standard_normal((n, 4)),
                            np.zeros(n), np.zeros((n, 3)))
    got, want = in_observed_free_space(g, cam, depth), free_space_loop(g, cam, depth)
    assert want.sum() > 100 and (~want).sum() > 100
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("mode", ["none", "own", "batch"])
def test_free_space_prune_removes_a_fringe_past_a_depth_edge(mode):
    """A wall at 2 m whose right part is a far wall at 6 m; Gaussians at 2 m over the far part, two pixels past
    the edge, are seen through (removed), those on the wall's last pixels and on the first pixel past the edge
    are not, and neither is the wall. ``own`` tests a Gaussian only in the keyframe that inserted it (the
    fringe: keyframe 0; a copy tagged with keyframe 5, not among the views, stays); ``none`` removes nothing."""
    rng = np.random.default_rng()
    m, rgb, depth, pose = small_mapper(rng, iterations=0, **{"prune.free_space": mode})
    depth = depth.copy()
    depth[:, 40:] = 6.0  # the keyframe sees past the wall from column 40 on
    m.keyframes[0] = m.view(0, "0", rgb, depth, pose, K)
    assert (m.keyframes[0].full_depth is None) == (mode == "none")
    cam = Camera.from_intrinsics(pose, K)
    R, t = cam.world_to_camera()
    cols = [38, 39, 40, 42, 45]  # last wall pixels, the first pixel past the edge, then the far side
    pts = np.array([R.T @ (np.array([(u - K.cx) / K.fx * 2.0, 0.0, 2.0]) - t) for u in cols])
    u_of = lambda p: (p @ R.T + t)[:, 0] / (p @ R.T + t)[:, 2] * K.fx + K.cx
    near_wall = (u_of(m.store.params().means.astype(np.float64)) < 37.5).sum()
    fringe = lambda p: GaussianParams.cast(p, np.full((len(p), 3), np.log(0.01)), np.tile([1.0, 0, 0, 0], (len(p), 1)),
                                           np.full(len(p), 3.0), np.full((len(p), 3), 0.5))
    m.store.append(fringe(pts), keyframe=0)
    other = pts[3:] + [0.0, 0.0, 0.3]  # over the far part too, but inserted by a keyframe not optimised now
    m.store.append(fringe(other), keyframe=5)
    m.optimize()
    means = m.store.params().means
    has = lambda q: bool(np.isclose(means, q, atol=1e-6).all(axis=1).any())
    kept, kept_other = [has(q) for q in pts], [has(q) for q in other]
    if mode == "none":
        assert all(kept) and all(kept_other) and m.stats.free_space_pruned == 0
    else:
        assert kept == [True, True, True, False, False], kept
        assert kept_other == [mode == "own"] * 2, kept_other
        assert m.stats.free_space_pruned >= 2
    # every wall Gaussian over the part the keyframe still sees at 2 m stays
    assert (u_of(means.astype(np.float64)) < 37.5).sum() == near_wall


def test_free_space_prune_resumes_to_the_same_map():
    """A mapper restored from ``state_dict`` after keyframe 1 (views rebuilt with ``view``, as ``--resume``
    does) prunes what the uninterrupted one prunes at keyframe 2, and keeps the count."""
    rng = np.random.default_rng()
    rgb, depth, pose = wall_frame(rng)
    far = depth.copy()
    far[:, 40:] = 6.0  # keyframe 1 sees past the wall's right part: keyframe 0's Gaussians there go
    shifted = look_at(np.array([0.2, -2.0, 1.0]), np.array([0.2, 0.0, 1.0]))
    frames = [(rgb, depth, pose), (rgb, far, pose), (rgb, far, shifted)]
    cfg = lambda: updated(MappingConfig(), {"iterations": 2, "insert.stride": 4, "prune.free_space": "batch"})
    a = GaussianMapper(cfg(), seed=3)
    for k, (c, d, p) in enumerate(frames):
        a.add_keyframe(k, str(k), c, d, p, K)
        a.optimize()
        if k == 1:
            state = {key: np.copy(v) for key, v in a.state_dict().items()}
            pruned_at_1 = a.stats.free_space_pruned
    assert pruned_at_1 > 0
    b = GaussianMapper(cfg(), seed=3)
    b.load_state(state, [b.view(k, str(k), c, d, p, K) for k, (c, d, p) in enumerate(frames[:2])])
    assert b.stats.free_space_pruned == pruned_at_1
    b.add_keyframe(2, "2", *frames[2], K)
    b.optimize()
    assert b.stats.free_space_pruned == a.stats.free_space_pruned
    for key, v in a.store.state_dict().items():
        np.testing.assert_array_equal(b.store.state_dict()[key], v, err_msg=key)


def test_bin_cull_limit_reused_across_a_steps_views_changes_nothing(monkeypatch):
    """Inside ``optimize`` the bin-cull limits are computed once per iteration (one Adam step) and shared by its
    views (``GaussianMapper._cull_limit``): the same map, bit for bit, as each render computing its own, with
    one computation per step instead of one per view. A stale limit (kept across a step) would move the map."""
    from onlinepg_ti.mapping import mapper as mapper_mod
    from onlinepg_ti.mapping.mapper import KeyframeView

    rng = np.random.default_rng()
    m, rgb, depth, pose = small_mapper(rng, iterations=6)
    for k, eye in enumerate(([0.3, -0.2, 0.1], [-0.3, 0.1, -0.1]), 1):
        cam = Camera.from_intrinsics(pose @ np.block([[np.eye(3), np.array(eye)[:, None]], [np.zeros((1, 3)), 1]]), K)
        m.keyframes.append(KeyframeView(k, str(k), (rgb / 255.0).astype(np.float32), depth, cam))
    calls = []
    real = mapper_mod.bin_cull_limit
    monkeypatch.setattr(mapper_mod, "bin_cull_limit", lambda o: calls.append(len(o)) or real(o))
    before = m.store.state_dict()
    st_reuse, s_reuse = optimise_from(m, before)
    n_reuse = len(calls)
    monkeypatch.setattr(GaussianMapper, "_cull_limit", lambda self, store: None)  # each render computes its own
    st_fresh, s_fresh = optimise_from(m, before)
    assert st_reuse.renders == st_fresh.renders == 6 * 3
    assert n_reuse == 6  # one per step, for its 3 views
    assert s_reuse.keys() == s_fresh.keys()
    for key in s_reuse:
        assert np.array_equal(np.asarray(s_reuse[key]), np.asarray(s_fresh[key])), key
    assert not np.array_equal(s_reuse["p/opacity_logits"], before["p/opacity_logits"])  # the steps moved them
    with pytest.raises(ValueError, match="cull_limit"):
        m.rasterizer.render(m.store.params(), cam, cull_limit=np.zeros(3, np.float32))
