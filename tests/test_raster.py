"""The Taichi rasterizer against the float64 numpy reference: forward on every arch present, gradients
against central finite differences of the reference, and an optimisation that must converge."""
import dataclasses

import numpy as np
import pytest

from onlinepg_ti.raster.rasterizer import Camera, GaussianParams, RasterConfig, Rasterizer
from onlinepg_ti.reference.raster import ALPHA_MIN, BIN, project_reference, render_reference
from onlinepg_ti.synth.trajectory import look_at


def random_gaussians(rng, n, spread=1.0, center=(0, 0, 3)):
    means = np.asarray(center) + rng.uniform(-spread, spread, (n, 3)) * [1, 0.75, 0.5]
    log_scales = np.log(rng.uniform(0.03, 0.25, (n, 3)))
    quats = rng.standard_normal((n, 4))
    op = rng.uniform(-1.5, 2.5, n)
    colors = rng.uniform(0, 1, (n, 3))
    return GaussianParams.cast(means, log_scales, quats, op, colors)


def separate_depth_ties(g, cam, rel=1e-5):
    """Push apart (along the optical axis) Gaussians whose view depths lie within ``rel`` of each other. A tie
    closer than float32 rounding has no right order: the kernel and the float64 reference may stack the two
    either way and every pixel they share then differs by their colour difference. (Seen in CI: 150 random
    Gaussians, two overlapping ones 4.8e-9 apart in depth, 1.9 % of pixels off by up to 0.029; about one draw
    in 1,600.)"""
    R, t = cam.world_to_camera()
    for _ in range(100):
        z = np.asarray(g.means, np.float64) @ R[2] + t[2]
        order = np.argsort(z, kind="stable")
        close = np.nonzero(np.diff(z[order]) < rel * np.abs(z[order][1:]))[0]
        if close.size == 0:
            return g
        for j in close:
            g.means[order[j + 1]] += (R[2] * 4 * rel * abs(z[order[j + 1]])).astype(g.means.dtype)
    raise AssertionError("could not separate the depth ties")


def small_camera(W=64, H=48, pose=None):
    return Camera(fx=50.0, fy=52.0, cx=(W - 1) / 2 + 0.7, cy=(H - 1) / 2 - 0.4, width=W, height=H,
                  pose=np.eye(4) if pose is None else pose)


def assert_images_close(got, want, atol, scale=1.0):
    """float32 against float64/another rounding: a pixel where a Gaussian sits within rounding of the
    alpha >= 1/255 or T >= 1e-4 thresholds may take or skip it, changing that pixel by at most one small
    contribution (< 1/255 of its value). Everything else must agree to ``atol``."""
    err = np.abs(np.asarray(got, np.float64) - np.asarray(want, np.float64))
    err = err.reshape(err.shape[0], err.shape[1], -1).max(-1)
    assert np.mean(err <= atol) >= 0.999, f"{np.mean(err > atol):.4%} of pixels differ by more than {atol}"
    assert err.max() <= 5e-3 * scale, f"max error {err.max():.2e}"


def anisotropic_room(n, width, height, seed, rng):
    """The benchmark room's Gaussians, made anisotropic and rotated so every gradient group is exercised
    (isotropic Gaussians have no quaternion gradient)."""
    from onlinepg_ti.bench.scene import room_gaussians

    g, cam = room_gaussians(n, width, height, seed=seed)
    g.log_scales += rng.uniform(-0.5, 0.5, g.log_scales.shape).astype(np.float32)
    g.quats[:] = rng.standard_normal(g.quats.shape)
    return g, cam


def as64(g):
    return [np.asarray(a, np.float64) for a in (g.means, g.log_scales, g.quats, g.opacity_logits, g.colors)]


@pytest.mark.parametrize("splat_depth", ["centre", "affine"])
@pytest.mark.parametrize("forward", ["rows", "pixels"])
@pytest.mark.parametrize("trial", range(2))
def test_forward_matches_reference(arch, trial, forward, splat_depth, seed=None):
    seed = np.random.SeedSequence().entropy if seed is None else seed  # fresh each run, named on failure
    rng = np.random.default_rng(seed)
    g = random_gaussians(rng, 150)
    pose = look_at(np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), -0.2]), np.array([0, 0, 3.0]))
    # look_at gives z up; this scene is laid out along +z: any rigid pose is a fair test
    cam = small_camera(W=61, H=45, pose=pose)  # not a whole number of 8x8 bins
    separate_depth_ties(g, cam)
    print(f"seed {seed}")  # pytest shows it with a failure
    ref = render_reference(*as64(g), cam, splat_depth=splat_depth)
    out = Rasterizer(RasterConfig(forward=forward, splat_depth=splat_depth)).render(g, cam, median=True)
    assert ref["alpha"].max() > 0.5  # the view really sees the Gaussians
    assert_images_close(out.color, ref["color"], 2e-4)
    assert_images_close(out.depth, ref["depth"], 8e-4, scale=5.0)
    assert_images_close(out.alpha, ref["alpha"], 2e-4)
    # the median depth: the same Gaussian takes T across 0.5 (bar a pixel whose T sits within rounding of 0.5)
    has = ref["median_id"] >= 0
    assert has.mean() > 0.2
    slot = out.ctx.median_slot
    got_id = np.where(slot >= 0, out.ctx.bins.gauss_ids[np.maximum(slot, 0)], -1)
    assert np.mean(got_id == ref["median_id"]) >= 0.999
    same = got_id == ref["median_id"]
    np.testing.assert_allclose(out.median[same], ref["median"][same], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("forward", ["rows", "pixels"])
def test_median_is_optional_and_changes_nothing_else(arch, forward):
    """render(median=False) (the optimiser's default) gives no median and the same other images, bit for bit."""
    rng = np.random.default_rng()
    g = random_gaussians(rng, 150)
    cam = small_camera(W=61, H=45, pose=look_at(np.array([0.1, -0.2, -0.2]), np.array([0, 0, 3.0])))
    r = Rasterizer(RasterConfig(forward=forward))
    plain, with_median = r.render(g, cam), r.render(g, cam, median=True)
    assert plain.median is None and with_median.median is not None and (with_median.median > 0).any()
    for k in ("color", "depth", "alpha"):
        np.testing.assert_array_equal(getattr(plain, k), getattr(with_median, k))
    np.testing.assert_array_equal(plain.ctx.last, with_median.ctx.last)
    with pytest.raises(ValueError, match="median"):
        r.backward(plain, np.zeros((45, 61, 3), np.float32), np.zeros((45, 61), np.float32), None,
                   np.zeros((45, 61), np.float32))


def threshold_tie_references(monkeypatch, g, cam, rel=1e-5, **kw) -> list:
    """float64 references rendered with the alpha >= 1/255 and T >= 1e-4 thresholds, and the surface band's
    edges where one is given, moved by ``rel`` either way: at a pixel where a slot's alpha (or T, or its depth's
    distance from the median) lies within float32 rounding of its threshold the kernel may take or skip that
    slot, and then it must agree with one of these instead of the reference itself."""
    from onlinepg_ti.reference import raster as ref_raster

    out = []
    for name in ("ALPHA_MIN", "T_MIN"):
        base = getattr(ref_raster, name)
        for f in (1 - rel, 1 + rel):
            monkeypatch.setattr(ref_raster, name, base * f)
            out.append(render_reference(*as64(g), cam, **kw))
        monkeypatch.setattr(ref_raster, name, base)
    if kw.get("surface_band") is not None:
        band, band_rel = kw["surface_band"]
        for f in (1 - rel, 1 + rel):
            out.append(render_reference(*as64(g), cam, **{**kw, "surface_band": (band * f, band_rel * f)}))
    return out


def test_threshold_tie_references_move_only_the_tied_pixel(monkeypatch):
    """The draw CI met: pixel (29, 35) composites a slot with alpha = 1/255 (1 + 1.2e-7). Raising the alpha
    threshold by 1e-5 drops that slot there (its surface moves by 1.2e-4, to what the kernel gave) and moves
    almost no other pixel; the thresholds are restored afterwards."""
    from onlinepg_ti.reference import raster as ref_raster

    rng = np.random.default_rng(273986389659908468110989335977285186180)
    g = random_gaussians(rng, 150)
    pose = look_at(np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), -0.2]), np.array([0, 0, 3.0]))
    cam = small_camera(W=61, H=45, pose=pose)
    separate_depth_ties(g, cam)
    kw = dict(splat_depth="affine", surface_band=(0.3, 0.0))
    ref = render_reference(*as64(g), cam, **kw)
    alts = threshold_tie_references(monkeypatch, g, cam, **kw)
    assert (ref_raster.ALPHA_MIN, ref_raster.T_MIN) == (ALPHA_MIN, 1e-4)
    moved = [np.abs(a["surface"] - ref["surface"]) > 1e-6 for a in alts]
    assert moved[1][29, 35] and abs(alts[1]["surface"][29, 35] - 2.9716291) < 1e-6
    assert all(m.mean() < 1e-3 for m in moved)


@pytest.mark.parametrize("splat_depth", ["centre", "affine"])
@pytest.mark.parametrize("forward", ["rows", "pixels"])
def test_surface_depth_matches_reference(arch, forward, splat_depth, monkeypatch, seed=None):
    """The surface depth (mean depth of the composited Gaussians within a band of the median depth) against
    the float64 reference, for a band that takes in most of a pixel's Gaussians and one that leaves most out.
    A pixel that differs must be a threshold tie: it agrees with the reference under a threshold moved by
    1e-5 (CI met one, a slot with alpha = 1/255 (1 + 1.2e-7), 1.2e-4 off; seed
    273986389659908468110989335977285186180, vulkan, rows, affine)."""
    seed = np.random.SeedSequence().entropy if seed is None else seed
    rng = np.random.default_rng(seed)
    g = random_gaussians(rng, 150)
    pose = look_at(np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), -0.2]), np.array([0, 0, 3.0]))
    cam = small_camera(W=61, H=45, pose=pose)
    separate_depth_ties(g, cam)
    print(f"seed {seed}")  # pytest shows it with a failure
    r = Rasterizer(RasterConfig(forward=forward, splat_depth=splat_depth))
    for band in ((0.3, 0.0), (0.02, 0.01)):
        ref = render_reference(*as64(g), cam, splat_depth=splat_depth, surface_band=band)
        out = r.render(g, cam, median=True, surface=band)
        has = ref["median_id"] >= 0
        assert has.mean() > 0.2
        slot = out.ctx.median_slot
        same = np.where(slot >= 0, out.ctx.bins.gauss_ids[np.maximum(slot, 0)], -1) == ref["median_id"]
        assert same.mean() >= 0.999
        np.testing.assert_array_equal(out.surface[~has & same], 0.0)  # no median, no surface
        close = np.isclose(out.surface, ref["surface"], rtol=2e-5, atol=2e-6)
        off = same & ~close
        assert off.sum() <= 1e-3 * same.sum(), f"{off.sum()} of {same.sum()} pixels differ"
        if off.any():
            tied = np.zeros_like(off)
            for alt in threshold_tie_references(monkeypatch, g, cam, splat_depth=splat_depth, surface_band=band):
                tied |= np.isclose(out.surface, alt["surface"], rtol=2e-5, atol=2e-6)
            np.testing.assert_allclose(out.surface[off & ~tied], ref["surface"][off & ~tied], rtol=2e-5, atol=2e-6)
        # the band really does leave Gaussians out of some pixels, and keeps more than the median in others
        normalized = ref["depth"] / np.maximum(ref["alpha"], 1e-12)
        assert np.mean(np.abs(ref["surface"] - normalized)[has] > 1e-3) > 0.1
        assert np.mean(np.abs(ref["surface"] - ref["median"])[has] > 1e-4) > 0.1


def test_surface_depth_band_edge_tie(arch, monkeypatch):
    """The draw CI met: on vulkan, pixel (21, 20) composites a Gaussian whose depth lies within float32 rounding
    of the band's edge (band 0.02, 0.01 x median); the kernel takes it, the reference does not (surface 1e-5
    relative off), and the reference with the band's edges moved by 1e-5 agrees with the kernel."""
    test_surface_depth_matches_reference(arch, "rows", "affine", monkeypatch,
                                         seed=331179664302956487720964852063703899777)


def test_surface_depth_reads_the_near_surface_at_an_edge(arch):
    """A near layer of flat Gaussians (noisy depths around 1 m) half over a far one (2 m): where a pixel blends
    the two, the surface depth is the near layer's weighted mean depth, and the normalized reading lies between
    the layers."""
    from onlinepg_ti.raster.rasterizer import rendered_depth

    rng = np.random.default_rng()
    cam = small_camera(64, 48)
    layers = []
    for z0, noise, xs, logit in ((1.0, 0.01, np.linspace(-0.3, 0.0, 13), 0.0), (2.0, 0.0, np.linspace(-0.8, 0.8, 33), 3.0)):
        X, Y = (a.ravel() for a in np.meshgrid(xs, np.linspace(-0.6, 0.6, 25) * z0 / 2))
        n = len(X)
        z = z0 + rng.normal(0, noise, n) if noise else np.full(n, z0)
        layers.append((np.column_stack([X * z0 / 2, Y, z]), np.log(np.tile([0.03, 0.03, 0.002], (n, 1)) * z0),
                       np.tile([1.0, 0, 0, 0], (n, 1)), np.full(n, logit), rng.uniform(0, 1, (n, 3))))
    g = GaussianParams.cast(*(np.concatenate(parts) for parts in zip(*layers)))
    out = Rasterizer().render(g, cam, median=True, surface=(0.10, 0.05))
    near_T = render_reference(*(np.asarray(a, np.float64)[:len(layers[0][0])] for a in as64(g)), cam)
    blend = (near_T["alpha"] > 0.6) & (near_T["alpha"] < 0.99)  # the near layer alone leaves T for the far one
    assert blend.sum() > 50
    surf = rendered_depth(out, "surface")
    near_mean = near_T["depth"] / np.maximum(near_T["alpha"], 1e-12)  # the near layer's own weighted mean depth
    np.testing.assert_allclose(surf[blend], near_mean[blend], atol=1e-5)
    normalized = rendered_depth(out, "normalized")
    assert (normalized[blend] > near_mean[blend] + 0.01).mean() > 0.9  # pulled towards the far layer


def test_surface_depth_needs_the_median(arch):
    from onlinepg_ti.raster.rasterizer import l1_rgbd_loss, rendered_depth

    g = random_gaussians(np.random.default_rng(), 50)
    cam = small_camera()
    r = Rasterizer()
    with pytest.raises(ValueError, match="median"):
        r.render(g, cam, surface=(0.1, 0.05))
    plain = r.render(g, cam, median=True)
    with pytest.raises(ValueError, match="surface depth"):
        rendered_depth(plain, "surface")
    with pytest.raises(ValueError, match="median"):
        r.surface_depth(r.render(g, cam))
    with pytest.raises(ValueError, match="loss can read"):  # no backward: outputs only
        l1_rgbd_loss(plain, np.zeros((48, 64, 3)), np.ones((48, 64)), depth_render="surface")
    r.surface_depth(plain)
    hole = plain.median <= 0
    assert hole.any() and (~hole).any()
    np.testing.assert_array_equal(rendered_depth(plain, "surface")[hole], rendered_depth(plain, "normalized")[hole])


def test_projection_matches_reference(arch):
    from onlinepg_ti.kernels.project import project_kernel
    from onlinepg_ti.raster.rasterizer import _w2c

    rng = np.random.default_rng()
    g = random_gaussians(rng, 300, spread=4.0, center=(0, 0, 1.5))  # some behind the camera, some off-screen
    cam = small_camera()
    ref = project_reference(g.means, g.log_scales, g.quats, cam)
    n = len(g)
    outs = [np.full((n, 2), np.nan, np.float32), np.full((n, 3), np.nan, np.float32), np.full(n, np.nan, np.float32),
            np.full(n, -9, np.int32), np.full((n, 4), -9, np.int32)]
    slope = np.full((n, 2), np.nan, np.float32)
    project_kernel(g.means, g.log_scales, g.quats, g.opacity_logits, _w2c(cam), cam.fx, cam.fy, cam.cx, cam.cy,
                   cam.width, cam.height, cam.near, n, *outs, slope, True)
    mean2d, conic, depth, radius, rect = outs
    vis = ref["visible"]
    assert 20 < vis.sum() < n
    assert np.array_equal(radius > 0, vis)
    assert np.mean(radius[vis] == ref["radius"][vis]) > 0.98  # ceil() may flip on a float32 ulp
    np.testing.assert_allclose(mean2d[vis], ref["mean2d"][vis], rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(conic[vis], ref["conic"][vis], rtol=2e-3, atol=1e-5)
    np.testing.assert_allclose(depth, ref["depth"], rtol=1e-5, atol=1e-5)
    big = np.abs(ref["slope"][vis]).max()
    assert big > 1e-3  # random shapes and rotations: the slopes are far from 0
    np.testing.assert_allclose(slope[vis], ref["slope"][vis], rtol=5e-3, atol=1e-5 * big)
    assert np.all(slope[~vis] == 0)
    # list bins (8x8) lie inside the 16x16 tile rectangle that decides which pixels see a Gaussian
    sub = 2
    r16 = ref["rect"][vis]
    rb = rect[vis]
    has = (rb[:, 2] > rb[:, 0]) & (rb[:, 3] > rb[:, 1])
    assert has.mean() > 0.5
    assert np.all(rb[has, :2] >= r16[has, :2] * sub) and np.all(rb[has, 2:] <= r16[has, 2:] * sub)
    assert np.all(rect[~vis] == 0)


@pytest.mark.parametrize("sort", ["heap", "ordered"])
def test_binning_vs_numpy(arch, sort):
    """Per-tile lists equal a numpy bucketing sorted by (depth, index), on every arch (integer atomics);
    the CPU-only ordered scheme on the CPU."""
    from onlinepg_ti.raster.rasterizer import bin_gaussians

    if sort == "ordered" and arch != "cpu":
        pytest.skip("the ordered binning is a serial pass: CPU only")

    rng = np.random.default_rng()
    n, tiles_x, tiles_y = 3000, 12, 9
    x0 = rng.integers(0, tiles_x, n)
    y0 = rng.integers(0, tiles_y, n)
    rect = np.stack([x0, y0, np.minimum(x0 + rng.integers(0, 5, n), tiles_x),
                     np.minimum(y0 + rng.integers(0, 4, n), tiles_y)], 1).astype(np.int32)
    depth = rng.choice(np.linspace(0.5, 5, 200), n).astype(np.float32)  # many ties: index breaks them
    start, count, ids, pairs, pair_slot, offset_end = bin_gaussians(rect, depth, n, tiles_x, tiles_y, sort)
    area = (rect[:, 2] - rect[:, 0]) * (rect[:, 3] - rect[:, 1])
    assert pairs == area.sum() and count.sum() == pairs
    for t in range(tiles_x * tiles_y):
        tx, ty = t % tiles_x, t // tiles_x
        inside = np.nonzero((rect[:, 0] <= tx) & (tx < rect[:, 2]) & (rect[:, 1] <= ty) & (ty < rect[:, 3]))[0]
        want = inside[np.lexsort((inside, depth[inside]))]
        assert np.array_equal(ids[start[t]:start[t] + count[t]], want), t
    # every pair knows its slot, and the slots of Gaussian i's pairs hold i
    owner = np.repeat(np.arange(n), area)
    assert np.array_equal(ids[pair_slot], owner) and np.array_equal(offset_end, np.cumsum(area))


def linear_functional(rng, H, W):
    """L = sum(Wc * color) + sum(Wd * depth) + sum(Wa * alpha) + sum(Wm * median): smooth (the median depth
    wherever the Gaussian that takes T across 0.5 stays the same, which a +-1e-6 step almost never changes),
    so finite differences are exact up to O(eps^2). Returns (Wc, (Wd, Wa, Wm)): the weights of the depth
    images and of the silhouette travel together."""
    return rng.standard_normal((H, W, 3)), (rng.standard_normal((H, W)) * 0.3, rng.standard_normal((H, W)) * 0.5,
                                            rng.standard_normal((H, W)) * 0.3)


def _fd_entry(params64, cam, Wc, Wd, k, idx, eps, side=0, splat_depth="centre"):
    """Central difference (side 0), or one-sided towards +eps (side 1) or -eps (side -1). ``splat_depth``
    "affine-centre" differentiates the affine render's functional minus the centre render's: what the depth
    slope alone adds (the colour and silhouette cancel exactly)."""
    Wd, Wa, Wm = Wd

    def L1(p, mode):
        r = render_reference(*p, cam, splat_depth=mode)
        return float((r["color"] * Wc).sum() + (r["depth"] * Wd).sum() + (r["alpha"] * Wa).sum()
                     + (r["median"] * Wm).sum())

    def L(p):
        if splat_depth == "affine-centre":
            return L1(p, "affine") - L1(p, "centre")
        return L1(p, splat_depth)

    plus = [a.copy() for a in params64]
    minus = [a.copy() for a in params64]
    plus[k][idx] += eps if side >= 0 else 0.0
    minus[k][idx] -= eps if side <= 0 else 0.0
    return (L(plus) - L(minus)) / (eps if side else 2 * eps)


def fd_grads(params64, cam, Wc, Wd, eps=1e-6, splat_depth="centre"):
    out = []
    for k, arr in enumerate(params64):
        g = np.zeros_like(arr)
        for idx in np.ndindex(arr.shape):
            g[idx] = _fd_entry(params64, cam, Wc, Wd, k, idx, eps, splat_depth=splat_depth)
        out.append(g)
    return out


def refine_at_discontinuities(fd, got, params64, cam, Wc, Wd, tol=1e-2, splat_depth="centre"):
    """The render is only piecewise smooth (the 1/255 alpha cut, the 3-sigma footprint): a central difference
    whose +-1e-6 step straddles a cut is wrong, not the gradient. Entries that disagree are recomputed with
    steps of 1e-7 and 1e-8, central first, then one-sided on either side (a cut closer than 1e-7 lies on one
    side only); the first pair that agrees (smooth at that scale) replaces the estimate. The kernel's value is
    never consulted beyond choosing which entries to recompute, so a wrong gradient stays wrong. A Gaussian
    sitting on a cut has all its parameters straddle it, so the count returned is of Gaussians refined (rows
    of the parameter arrays), with the refined estimates."""
    refined, rows = [f.copy() for f in fd], set()
    for k, (f, g) in enumerate(zip(fd, got)):
        scale = max(np.abs(f).max(), 1e-8)
        for idx in zip(*np.nonzero(np.abs(g - f) > tol * scale)):
            for side in (0, 1, -1):
                a = _fd_entry(params64, cam, Wc, Wd, k, idx, 1e-7, side, splat_depth)
                b = _fd_entry(params64, cam, Wc, Wd, k, idx, 1e-8, side, splat_depth)
                if abs(a - b) <= 1e-3 * max(abs(a), 1.0):
                    refined[k][idx] = a
                    rows.add(int(idx[0]))
                    break
    return refined, len(rows)


def test_gradients_at_a_draw_that_barely_covers_the_median(arch):
    """A seed whose first draw left the median depth on 9 pixels (vulkan): the scene is drawn again, not the
    check dropped."""
    test_gradients_match_finite_differences(arch, 1, "pixels", "affine", seed=250593089581629324420577037480044653578)


@pytest.mark.parametrize("splat_depth", ["centre", "affine"])
@pytest.mark.parametrize("schedule", ["rows", "tiles", "pixels"])
@pytest.mark.parametrize("trial", range(2))
def test_gradients_match_finite_differences(arch, trial, schedule, splat_depth, seed=None):
    seed = np.random.SeedSequence().entropy if seed is None else seed  # fresh each run, named on failure
    rng = np.random.default_rng(seed)
    n = 10
    cam = small_camera(W=32, H=24)
    cam = dataclasses.replace(cam, fx=30.0, fy=30.0)
    r = Rasterizer(RasterConfig(schedule=schedule, splat_depth=splat_depth))
    for _ in range(20):  # a draw whose median depth covers too few pixels leaves its term unchecked: draw again
        means = np.array([0, 0, 2.5]) + rng.uniform(-1, 1, (n, 3)) * [0.5, 0.35, 0.4]
        g = GaussianParams.cast(means, np.log(rng.uniform(0.05, 0.2, (n, 3))), rng.standard_normal((n, 4)),
                                rng.uniform(-1.5, 1.5, n), rng.uniform(0, 1, (n, 3)))
        out = r.render(g, cam, median=True)
        if (out.median > 0).sum() >= 10:
            break
    assert (out.median > 0).sum() >= 10, seed  # the median term is exercised
    Wc, Wd = linear_functional(rng, cam.height, cam.width)
    grads = r.backward(out, Wc.astype(np.float32), *(w.astype(np.float32) for w in Wd))
    p64 = as64(g)
    fd = fd_grads(p64, cam, Wc, Wd, splat_depth=splat_depth)
    names = ["means", "log_scales", "quats", "opacity_logits", "colors"]
    fd, n_refined = refine_at_discontinuities(fd, [getattr(grads, k).astype(np.float64) for k in names], p64, cam,
                                              Wc, Wd, splat_depth=splat_depth)
    assert n_refined <= 2, f"{n_refined} Gaussians needed a smaller finite-difference step (seed {seed})"
    for name, want in zip(names, fd):
        got = getattr(grads, name).astype(np.float64)
        rel = np.linalg.norm(got - want) / max(np.linalg.norm(want), 1e-8)
        assert rel < 1e-2, f"{name}: relative error {rel:.2e} on {arch} (seed {seed})"


@pytest.mark.parametrize("schedule", ["rows", "tiles", "pixels"])
def test_depth_slope_gradients_match_finite_differences(arch, schedule, seed=None):
    """The gradients the affine depth adds (affine minus centre, kernels and finite differences alike), on flat
    Gaussians seen at an angle, where the slope terms are the whole difference rather than a few per cent of
    a gradient that colour dominates."""
    seed = np.random.SeedSequence().entropy if seed is None else seed
    rng = np.random.default_rng(seed)
    n = 10
    means = np.array([0, 0, 2.5]) + rng.uniform(-1, 1, (n, 3)) * [0.5, 0.35, 0.4]
    log_scales = np.log(rng.uniform(0.08, 0.2, (n, 3)))
    log_scales[:, 2] = np.log(0.01)  # flat: the slope is the tilted plane's
    g = GaussianParams.cast(means, log_scales, rng.standard_normal((n, 4)), rng.uniform(-1.5, 1.5, n),
                            rng.uniform(0, 1, (n, 3)))
    cam = small_camera(W=32, H=24)
    cam = dataclasses.replace(cam, fx=30.0, fy=30.0)
    Wc, Wd = linear_functional(rng, cam.height, cam.width)
    grads = {}
    for mode in ("affine", "centre"):
        r = Rasterizer(RasterConfig(schedule=schedule, splat_depth=mode))
        out = r.render(g, cam, median=True)
        grads[mode] = r.backward(out, Wc.astype(np.float32), *(w.astype(np.float32) for w in Wd))
    p64 = as64(g)
    names = ["means", "log_scales", "quats"]
    got = [getattr(grads["affine"], k).astype(np.float64) - getattr(grads["centre"], k) for k in names]
    fd = fd_grads(p64, cam, Wc, Wd, splat_depth="affine-centre")[:3]
    fd, n_refined = refine_at_discontinuities(fd, got, p64, cam, Wc, Wd, splat_depth="affine-centre")
    assert n_refined <= 2, f"{n_refined} Gaussians needed a smaller finite-difference step (seed {seed})"
    for name, want, x in zip(names, fd, got):
        assert np.linalg.norm(want) > 1e-2, name  # the slope really moves this group
        rel = np.linalg.norm(x - want) / np.linalg.norm(want)
        assert rel < 1e-2, f"{name}: relative error {rel:.2e} on {arch} (seed {seed})"


def tilted_plane(k, rng, spacing=0.05, extent=0.7):
    """Flat Gaussians (1 - 2 mm thick, opacity 0.95) tiling the plane z = 2 + k x, jittered, and the exact depth
    of that plane at the pixels of ``small_camera``-like cameras: (params, depth_at(cam))."""
    xs = np.arange(-extent, extent + 1e-9, spacing)
    X, Y = (a.ravel() + rng.uniform(-0.3, 0.3, a.size) * spacing for a in np.meshgrid(xs, xs * 0.75))
    n = np.array([-k, 0.0, 1.0]) / np.hypot(k, 1.0)
    axis = np.cross([0, 0, 1.0], n)  # the rotation turning e_z (the thin axis) onto the plane's normal
    half = 0.5 * np.arccos(n[2])
    q = np.r_[np.cos(half), axis / np.linalg.norm(axis) * np.sin(half)]
    N = len(X)
    g = GaussianParams.cast(np.column_stack([X, Y, 2.0 + k * X]),
                            np.log(np.tile([spacing, spacing * 0.75, rng.uniform(0.001, 0.002)], (N, 1))),
                            np.tile(q, (N, 1)), np.full(N, 3.0), np.full((N, 3), 0.5))

    def depth_at(cam):
        u = np.arange(cam.width)[None, :] + np.zeros((cam.height, 1))
        return 2.0 / (1.0 - k * (u - cam.cx) / cam.fx)  # the ray t (rx, ry, 1) meets the plane at t

    return g, depth_at


@pytest.mark.parametrize("k", [0.5, 1.0])
def test_affine_depth_reads_a_tilted_surface(arch, k):
    """On a tilted plane tiled with flat Gaussians, the centre depth is off by the slope times each pixel's
    offset from the centres that cover it; the affine depth follows the plane. What it leaves (0.4 cm at
    k = 0.5 against 2.9) is mostly eps2d, which flattens the slope by ~12 % at these 1.5-pixel splats."""
    rng = np.random.default_rng()
    g, depth_at = tilted_plane(k, rng)
    cam = small_camera(64, 48)
    cam = dataclasses.replace(cam, fx=60.0, fy=60.0)
    exact = depth_at(cam)
    err = {}
    for mode in ("centre", "affine"):
        out = Rasterizer(RasterConfig(splat_depth=mode)).render(g, cam, median=True)
        covered = out.alpha > 0.95
        assert covered.mean() > 0.4
        err[mode] = (np.abs(out.depth / np.maximum(out.alpha, 1e-6) - exact)[covered].mean(),
                     np.abs(out.median - exact)[covered & (out.median > 0)].mean())
    for i, name in enumerate(("normalized", "median")):
        assert err["centre"][i] > 0.02, name  # the centre depth really is off here (2.9-4.5 cm)
        assert err["affine"][i] < 0.3 * err["centre"][i], (name, err)


def test_numpy_tile_rasterizer_agrees():
    """The benchmark's numpy baseline does the same work: same images, same gradients (float32)."""
    from onlinepg_ti import backend
    from onlinepg_ti.reference.raster_tiles import NumpyTileRasterizer

    backend.init("cpu")
    rng = np.random.default_rng()
    g, cam = anisotropic_room(3000, 96, 72, 1, rng)
    gc = rng.standard_normal((72, 96, 3)).astype(np.float32)
    gd = rng.standard_normal((72, 96)).astype(np.float32)
    gs = rng.standard_normal((72, 96)).astype(np.float32)  # dL/dalpha (the silhouette)
    ti_r, np_r = Rasterizer(), NumpyTileRasterizer()
    a, b = ti_r.render(g, cam), np_r.render(g, cam)
    assert a.alpha.mean() > 0.3
    assert_images_close(a.color, b["color"], 2e-4)
    assert_images_close(a.depth, b["depth"], 1e-3, scale=5.0)
    ga, gb = ti_r.backward(a, gc, gd, gs), np_r.backward(b, gc, gd, gs)
    for name in ("means", "log_scales", "quats", "opacity_logits", "colors"):
        x, y = getattr(ga, name), gb[name]
        assert np.linalg.norm(x - y) <= 2e-3 * np.linalg.norm(y) + 1e-6, name


def test_backward_schedules_agree_on_a_room(arch):
    """rows, tiles and pixels backward schedules: the same gradients on a realistic view, on every arch."""
    rng = np.random.default_rng()
    g, cam = anisotropic_room(5000, 131, 96, int(rng.integers(100)), rng)  # width not a multiple of BIN
    gc = rng.standard_normal((96, 131, 3)).astype(np.float32)
    gd = rng.standard_normal((96, 131)).astype(np.float32)
    gs = rng.standard_normal((96, 131)).astype(np.float32)  # dL/dalpha
    out = Rasterizer().render(g, cam)
    assert out.alpha.mean() > 0.5
    grads = {sch: Rasterizer(RasterConfig(schedule=sch)).backward(out, gc, gd, gs)
             for sch in ("rows", "tiles", "pixels")}
    for sch in ("rows", "tiles"):
        for name in ("means", "log_scales", "quats", "opacity_logits", "colors", "mean2d"):
            x, y = getattr(grads[sch], name), getattr(grads["pixels"], name)
            assert np.isfinite(x).all(), (sch, name)
            # summation order differs
            assert np.linalg.norm(x - y) <= 1e-4 * np.linalg.norm(y) + 1e-7, (sch, name, arch)


def threshold_tie_bins(rng, bins_x=24, bins_y=20):
    """Packed slot rows (``pack_gauss_kernel``) with one Gaussian per bin whose alpha at one pixel of the bin
    is 1/255 to float64 precision, so float32 puts that pixel within an ulp or two of the threshold: kernels
    that round power in a different order disagree there about whether the slot reaches the pixel."""
    from onlinepg_ti.kernels.raster_forward import PACK, pack_gauss_kernel

    n = bins_x * bins_y
    t = np.arange(n)
    mean2d = np.column_stack([(t % bins_x) * BIN, (t // bins_x) * BIN]) + 3.5 + rng.uniform(-0.5, 0.5, (n, 2))
    mean2d = mean2d.astype(np.float32)
    th = rng.uniform(0, np.pi, n)
    s1, s2 = rng.uniform(2.0, 3.5, n), rng.uniform(2.0, 3.5, n)  # wide enough that the tie's opacity is < 0.2
    cs, sn = np.cos(th), np.sin(th)
    conic = np.column_stack([cs ** 2 / s1 ** 2 + sn ** 2 / s2 ** 2, cs * sn * (1 / s1 ** 2 - 1 / s2 ** 2),
                             sn ** 2 / s1 ** 2 + cs ** 2 / s2 ** 2]).astype(np.float32)
    # the tie pixel: 2-3 px off the centre, inside the bin
    d = np.floor(mean2d) + rng.choice([-3, -2, 2, 3], (n, 2)) - mean2d.astype(np.float64)
    a, b, c = conic.astype(np.float64).T
    power = -0.5 * (a * d[:, 0] ** 2 + c * d[:, 1] ** 2) - b * d[:, 0] * d[:, 1]
    op = ALPHA_MIN * np.exp(-power)
    assert op.max() < 0.2
    rows = np.empty((n, PACK), np.float32)
    pack_gauss_kernel(n, mean2d, conic, rng.uniform(1, 3, n).astype(np.float32),
                      np.log(op / (1 - op)).astype(np.float32), rng.uniform(0, 1, (n, 3)).astype(np.float32),
                      np.zeros((n, 2), np.float32), rows)
    return rows


def test_backward_takes_the_forwards_threshold_decisions(arch):
    """At pixels within an ulp of alpha = 1/255, the three backward schedules count a slot at exactly the same
    pixels, and where the forward composited it. With one Gaussian per bin and dL/dC = (1, 0, 0), a slot's
    red gradient is the sum of its weights, which the forward's alpha image holds: a pixel counted by one side
    only moves that sum by 1/255 (2 to 30 % of it), far above float32 summation error.

    On Vulkan (and, we expect, CUDA) the kernels round power and alpha alike and must agree everywhere. On
    the CPU, Taichi's fast math lets LLVM reassociate the same expression differently in the forward and the
    backward kernels (with fast_math=False they agree, at about twice the forward+backward's time: docs/rasterizer.md), so there a slot may
    differ from the forward, but only by the one tie pixel: the difference is then exactly its weight, 1/255."""
    from onlinepg_ti.kernels import raster_backward as rb
    from onlinepg_ti.kernels.raster_forward import ForwardSpec, forward_kernel

    rng = np.random.default_rng()
    bx, by = 24, 20
    packed = threshold_tie_bins(rng, bx, by)
    n = len(packed)
    H, W = by * BIN, bx * BIN
    tile_start = np.arange(n, dtype=np.int32)
    tile_count = np.ones(n, np.int32)
    gc = np.zeros((H, W, 3), np.float32)
    gc[..., 0] = 1
    zeros = np.zeros((H, W), np.float32)
    for forward in (forward_kernel(ForwardSpec("rows")), forward_kernel(ForwardSpec("pixels"))):
        color, depth, T = np.empty((H, W, 3), np.float32), np.empty((H, W), np.float32), np.empty((H, W), np.float32)
        last = np.empty((H, W), np.int32)
        forward(packed, tile_start, np.zeros((1, 1), np.float32), 0, tile_start, tile_count, color, depth, T, last,
                np.empty((H, W, 1), np.float32), np.empty((1, 1), np.float32), np.full((1, 1), -1, np.int32))
        weight_sum = (1.0 - T.astype(np.float64)).reshape(by, BIN, bx, BIN).sum(axis=(1, 3)).ravel()
        assert weight_sum.min() > 0.01  # every slot composites a few pixels (a flip moves this by 0.0039)
        args = (packed, tile_start, T, last, gc, zeros, zeros)
        red = {}
        for schedule in ("rows", "tiles", "pixels"):
            grad = np.zeros((n, rb.NGRAD), np.float32)
            rb.backward_kernel(rb.BackwardSpec(schedule))(*args, *rb.backward_scratch(schedule, n), grad)
            red[schedule] = grad[:, 6].astype(np.float64)
        for schedule in ("rows", "tiles"):
            bad = np.abs(red[schedule] - red["pixels"]) > 1e-4 * weight_sum
            assert not bad.any(), f"{bad.sum()} of {n} slots: the {schedule} and pixels backwards disagree ({arch})"
        err = np.abs(red["pixels"] - weight_sum)
        bad = err > 1e-4 * weight_sum
        if arch == "cpu":  # only at the tie pixel, the backward missing its weight (its replay starts at `last`)
            bad &= np.abs(err - ALPHA_MIN) > 1e-5
        assert not bad.any(), (f"{bad.sum()} of {n} slots: the backward and {forward.__name__} disagree on which "
                               f"pixels they reach ({arch})")


@pytest.mark.parametrize("splat_depth", ["centre", "affine"])
@pytest.mark.parametrize("schedule", ["rows", "tiles"])
def test_per_bin_backward_writes_every_slot(arch, schedule, splat_depth):
    """The per-bin kernels never read grad_slot, so (on Vulkan) they must write all of it, the slots behind
    every pixel's last contributor included: a poisoned output comes back equal to the atomics kernel's."""
    from onlinepg_ti.kernels import raster_backward as rb

    rng = np.random.default_rng()
    g, cam = anisotropic_room(3000, 70, 52, int(rng.integers(100)), rng)
    affine = splat_depth == "affine"
    out = Rasterizer(RasterConfig(splat_depth=splat_depth)).render(g, cam)
    c = out.ctx
    gc = rng.standard_normal((52, 70, 3)).astype(np.float32)
    gd = rng.standard_normal((52, 70)).astype(np.float32)
    gs = rng.standard_normal((52, 70)).astype(np.float32)
    args = (c.packed, c.bins.tile_start, c.T, c.last, gc, gd, gs)
    n_bins = c.tiles_x * c.tiles_y
    want = np.zeros((c.pairs, rb.NGRAD), np.float32)
    got = np.full((c.pairs, rb.NGRAD), np.nan, np.float32)
    for sched, grad in (("pixels", want), (schedule, got)):
        kernel = rb.backward_kernel(rb.BackwardSpec(sched, affine, (0.2, 0.3, 0.4)))
        kernel(*args, *rb.backward_scratch(sched, n_bins), grad)
    assert (want == 0).all(axis=1).sum() > 100  # there are slots no pixel reaches
    assert (np.abs(want[:, 10:]).max() > 0) == affine  # the slope's columns: filled for affine only
    np.testing.assert_allclose(got, want, atol=1e-5 * np.abs(want).max())


def threshold_margin(packed, tile_start, tile_count, tiles_x, v, u):
    """The closest any of pixel (v, u)'s compositing decisions comes to its threshold, relative: walks the
    pixel's bin list (``packed`` rows, binned as a render's ``TileBins``) in float64 up to where it stops, and returns the least
    of |alpha / (1/255) - 1| (slots whose power is in range), |power| / 1e-3 near power = 0, and
    |T (1 - alpha) / 1e-4 - 1| (slots that pass). Two float32 kernels that round the same expression
    differently can only disagree at a pixel where this is within float rounding (~1e-6 after a hundred
    slots); anything larger is a real difference in what they composite."""
    from onlinepg_ti.reference.raster import ALPHA_MAX, T_MIN

    t = (v // BIN) * tiles_x + u // BIN
    start = int(tile_start[t])
    T, best = 1.0, np.inf
    for p in np.asarray(packed[start:start + int(tile_count[t])], np.float64):
        dx, dy = u - p[0], v - p[1]
        power = -0.5 * (p[2] * dx * dx + p[4] * dy * dy) - p[3] * dx * dy
        best = min(best, abs(power) / 1e-3)
        if power > 0:
            continue
        alpha = min(ALPHA_MAX, p[5] * np.exp(power))
        best = min(best, abs(alpha / ALPHA_MIN - 1))
        if alpha < ALPHA_MIN:
            continue
        test_T = T * (1 - alpha)
        best = min(best, abs(test_T / T_MIN - 1))
        if test_T < T_MIN:
            break
        T = test_T
    return best


def test_forward_schedules_agree(arch):
    """rows and pixels forward kernels on a realistic view with a feature image: from the same packed rows they
    composite the same slots (``last`` equal) and give images within float rounding, at every pixel but one
    whose compositing sits on a threshold. Under Taichi's fast math (on by default) LLVM may round the same
    expression differently in the two kernels, so at a pixel within an ulp of alpha = 1/255 or of the
    T >= 1e-4 stop one kernel may take a slot the other skips (CI met one pixel in 7,777, `last` 104 against
    106, on a CPU where a local search of 200 views found none). Each pixel where ``last`` differs must be
    such a tie (``threshold_margin`` under 5e-5, where the ties seen measure 2e-6 to 5e-6 and 99 % of
    random pixels are above 5e-4), and there the images differ by at most the two slots' weights."""
    rng = np.random.default_rng()
    g, cam = anisotropic_room(4000, 101, 77, int(rng.integers(100)), rng)
    feats = rng.standard_normal((len(g), 5)).astype(np.float32)
    outs = []
    for fwd in ("rows", "pixels"):
        o = Rasterizer(RasterConfig(forward=fwd)).render(g, cam, features=feats)
        outs.append(o)
    a, b = outs
    assert b.alpha.mean() > 0.5
    np.testing.assert_array_equal(a.ctx.packed, b.ctx.packed)  # only the compositing kernel differs
    differ = a.ctx.last != b.ctx.last
    margins = {(int(v), int(u)): threshold_margin(b.ctx.packed, b.ctx.bins.tile_start, b.ctx.bins.tile_count,
                                                   b.ctx.tiles_x, v, u) for v, u in np.argwhere(differ)}
    off = {k: m for k, m in margins.items() if m >= 5e-5}
    assert not off, f"{len(off)} pixels composite different slots away from any threshold, e.g. {list(off.items())[:5]}"
    zmax = float(b.depth.max())
    for k, tie_bound in (("color", 2 / 255), ("depth", 2 / 255 * zmax), ("alpha", 2 / 255),
                         ("features", 2 / 255 * np.abs(feats).max())):
        x, y = getattr(a, k), getattr(b, k)
        np.testing.assert_allclose(x[~differ], y[~differ], atol=1e-5, err_msg=k)
        assert np.all(np.abs(x[differ] - y[differ]) <= tie_bound), k
    with pytest.raises(ValueError, match="forward"):
        RasterConfig(forward="tiles").resolved_forward()


def test_forward_schedules_agree_bit_for_bit_without_fast_math():
    """With ``ONLINEPG_TI_FAST_MATH=0`` every float operation is rounded as written (IEEE, no fusing or
    reassociation), so the rows kernel's vector lanes and the per-pixel kernel compute the same numbers:
    ``last`` and every image equal exactly (cpu, in a fresh process: fast math is fixed at ``ti.init``)."""
    import os
    import subprocess
    import sys

    script = """
import sys, numpy as np
sys.path.insert(0, sys.argv[1])
from onlinepg_ti import backend
backend.init("cpu")
import taichi as ti
assert ti.lang.impl.current_cfg().fast_math is False
from test_raster import anisotropic_room
from onlinepg_ti.raster.rasterizer import RasterConfig, Rasterizer
rng = np.random.default_rng()
g, cam = anisotropic_room(4000, 101, 77, int(rng.integers(100)), rng)
feats = rng.standard_normal((len(g), 5)).astype(np.float32)
a, b = [Rasterizer(RasterConfig(forward=f)).render(g, cam, features=feats, median=True) for f in ("rows", "pixels")]
assert b.alpha.mean() > 0.5
for k in ("color", "depth", "alpha", "features", "median"):
    np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
for k in ("last", "median_slot"):
    np.testing.assert_array_equal(getattr(a.ctx, k), getattr(b.ctx, k), err_msg=k)
"""
    env = dict(os.environ, ONLINEPG_TI_FAST_MATH="0")
    done = subprocess.run([sys.executable, "-c", script, os.path.dirname(__file__)], env=env, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]


def test_threshold_margin_finds_constructed_ties(arch):
    """The tie detector of the test above: 0 at a slot whose alpha is 1/255 to float64 precision
    (``threshold_tie_bins``), and well clear of that at a pixel far from any threshold."""
    rng = np.random.default_rng()
    packed = threshold_tie_bins(rng, 3, 2)
    tie = []
    for t in range(6):
        x0, y0 = (t % 3) * BIN, (t // 3) * BIN
        m = np.array([[threshold_margin(packed, np.arange(6), np.ones(6, np.int32), 3, v, u) for u in range(x0, x0 + BIN)] for v in range(y0, y0 + BIN)])
        tie.append(m.min())
        assert np.median(m) > 1e-3
    assert max(tie) < 5e-6, tie


def test_schedule_resolution(arch):
    want = "rows" if arch == "cpu" else "pixels"
    assert RasterConfig().resolved_schedule() == want and RasterConfig().resolved_forward() == want
    assert RasterConfig(schedule="tiles").resolved_schedule() == "tiles"
    with pytest.raises(ValueError, match="schedule must be auto, rows, pixels or tiles"):
        RasterConfig(schedule="bins").resolved_schedule()


def test_cpu_and_other_archs_give_the_same_images():
    """cpu against every other arch present (vulkan here, cuda where it exists): images within 1e-4."""
    from conftest import ARCHS
    from onlinepg_ti import backend
    from onlinepg_ti.bench.scene import room_gaussians
    from onlinepg_ti.raster.rasterizer import loss_and_backward

    others = [a for a in ARCHS if a != "cpu"]
    if not others:
        pytest.skip("no arch besides cpu here")
    g, cam = room_gaussians(4000, 96, 72, seed=3)
    rng = np.random.default_rng()
    rgb, depth = rng.uniform(0, 1, (72, 96, 3)).astype(np.float32), rng.uniform(0, 4, (72, 96)).astype(np.float32)
    res = {}
    for a in ["cpu"] + others:
        backend.init(a)
        r = Rasterizer(RasterConfig(schedule="pixels"))
        out = r.render(g, cam)
        res[a] = (out, loss_and_backward(r, out, rgb, depth))
    backend.init("cpu")
    for a in others:
        for k in ("color", "depth", "alpha"):
            np.testing.assert_allclose(getattr(res[a][0], k), getattr(res["cpu"][0], k), atol=1e-4, err_msg=f"{k} {a}")
        assert res[a][1][0] == pytest.approx(res["cpu"][1][0], rel=1e-5)
        ga, gc = res[a][1][1], res["cpu"][1][1]
        for name in ("means", "colors", "opacity_logits"):
            x, y = getattr(ga, name), getattr(gc, name)
            assert np.linalg.norm(x - y) <= 1e-3 * np.linalg.norm(y) + 1e-7, (a, name)


def test_walked_gaussians_carry_every_gradient(arch):
    """Rasterizer.walked on a view half blocked by an opaque wall: the Gaussians it leaves out get exactly zero
    gradients, and rendering only the walked ones gives the same image (up to the <= 1 % a pixel that stopped
    on a dropped Gaussian may add) and the same gradients."""
    rng = np.random.default_rng()
    xs, ys = np.meshgrid(np.arange(-1.6, 0.2, 0.04), np.arange(-1.2, 1.2, 0.04))
    wall = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 2.0)], 1)
    behind = np.stack([rng.uniform(-2, 2, 600), rng.uniform(-1.5, 1.5, 600), rng.uniform(3, 4, 600)], 1)
    n_wall = len(wall)
    means = np.concatenate([wall, behind])
    n = len(means)
    log_scales = np.log(np.concatenate([np.full((n_wall, 3), 0.04), rng.uniform(0.03, 0.2, (n - n_wall, 3))]))
    logits = np.concatenate([np.full(n_wall, 6.0), rng.uniform(-1, 3, n - n_wall)])
    g = GaussianParams.cast(means, log_scales, rng.standard_normal((n, 4)), logits, rng.uniform(0, 1, (n, 3)))
    cam = small_camera()
    ras = Rasterizer()
    out = ras.render(g, cam)
    walked = ras.walked(out)
    touching = ras.touches(g, cam)
    hidden = ~walked & touching
    assert not walked[~touching].any()
    # behind the wall (x < -0.2 at z = 3..4 projects inside it) most are hidden; right of it none need be
    assert hidden[n_wall:].sum() > 50 and walked[n_wall:].sum() > 50, (hidden.sum(), walked.sum())
    gc = rng.standard_normal((cam.height, cam.width, 3)).astype(np.float32)
    gd = rng.standard_normal((cam.height, cam.width)).astype(np.float32)
    full = ras.backward(out, gc, gd)
    idx = np.nonzero(walked)[0]
    sub = GaussianParams(*(getattr(g, k)[idx] for k in ("means", "log_scales", "quats", "opacity_logits", "colors")))
    out_sub = ras.render(sub, cam)
    part = ras.backward(out_sub, gc, gd)
    err = np.abs(out_sub.color - out.color).max(-1)
    assert err.max() <= 0.01 and np.mean(err > 1e-5) < 0.01, (err.max(), np.mean(err > 1e-5))
    for name in ("means", "log_scales", "quats", "opacity_logits", "colors"):
        x = getattr(full, name)
        assert (x[~walked] == 0).all(), name
        np.testing.assert_allclose(getattr(part, name), x[walked], atol=1e-3 * np.abs(x).max(), err_msg=name)


def test_ordered_binning_is_refused_where_it_breaks(arch):
    """raster.sort=ordered on Vulkan is a ConfigError (its bin count loses atomic increments there); the
    other archs take it, and auto picks ordered on cpu only."""
    from onlinepg_ti.config import RasterSettings
    from onlinepg_ti.errors import ConfigError

    if arch == "vulkan":
        with pytest.raises(ConfigError, match="sort=ordered is for CPUs"):
            RasterConfig.from_settings(RasterSettings(sort="ordered"))
    else:
        assert RasterConfig.from_settings(RasterSettings(sort="ordered")).resolved_sort() == "ordered"
    assert RasterConfig.from_settings(RasterSettings()).resolved_sort() == ("ordered" if arch == "cpu" else "heap")


@pytest.mark.parametrize("sort", ["heap", "ordered"])
def test_bin_cull_lists_what_the_ellipse_reaches(arch, sort):
    """raster.bin_cull=ellipse: each bin's list is the box list with entries dropped, in the same order; no
    bin where some pixel centre lies in a Gaussian's alpha >= 1/255 ellipse (brute force, float64, unwidened
    threshold) is dropped; pairs and slots stay consistent; and on an anisotropic room a good share goes."""
    from onlinepg_ti.raster.rasterizer import _w2c, bin_gaussians
    from onlinepg_ti.raster.camera import bin_cull_limit
    from onlinepg_ti.reference.raster import bins_meeting_ellipse, sigmoid

    if sort == "ordered" and arch != "cpu":
        pytest.skip("the ordered binning is a serial pass: CPU only")
    rng = np.random.default_rng()
    g, cam = anisotropic_room(4000, 131, 96, int(rng.integers(100)), rng)
    ras = Rasterizer()
    mean2d, conic, depth, radius, rect, slope = ras._project(g, cam, _w2c(cam))
    n, tx, ty = len(g), (131 + BIN - 1) // BIN, (96 + BIN - 1) // BIN
    lim = bin_cull_limit(g.opacity_logits)
    box = bin_gaussians(rect, depth, n, tx, ty, sort)
    ell = bin_gaussians(rect, depth, n, tx, ty, sort, (mean2d, conic, lim))
    kept = set()
    for t in range(tx * ty):
        b_ids = box.gauss_ids[box.tile_start[t]:box.tile_start[t] + box.tile_count[t]]
        e_ids = ell.gauss_ids[ell.tile_start[t]:ell.tile_start[t] + ell.tile_count[t]]
        assert np.array_equal(b_ids[np.isin(b_ids, e_ids)], e_ids), t  # a subsequence, same order
        kept.update((int(i), t) for i in e_ids)
    # every box pair, checked by brute force against the threshold itself (no margin)
    area = (rect[:, 2] - rect[:, 0]) * (rect[:, 3] - rect[:, 1])
    owner = np.repeat(np.arange(n), area)
    local = np.arange(area.sum()) - np.repeat(np.cumsum(area) - area, area)
    w = np.maximum(rect[:, 2] - rect[:, 0], 1)[owner]
    bx, by = rect[owner, 0] + local % w, rect[owner, 1] + local // w
    exact_lim = (-2.0 * np.log(ALPHA_MIN / sigmoid(g.opacity_logits.astype(np.float64))))
    need = bins_meeting_ellipse(mean2d, conic, exact_lim, np.stack([owner, bx, by], 1))
    got = np.array([(int(i), int(y * tx + x)) in kept for i, x, y in zip(owner, bx, by)])
    assert not (need & ~got).any(), f"{(need & ~got).sum()} bins a pixel needs were dropped"
    assert ell.pairs == got.sum() and got.sum() <= 0.85 * box.pairs, (ell.pairs, got.sum(), box.pairs)
    counts = np.diff(np.concatenate([[0], ell.offset_end]))
    assert np.array_equal(ell.gauss_ids[ell.pair_slot], np.repeat(np.arange(n), counts))  # pair -> slot holds its Gaussian


@pytest.mark.parametrize("forward", ["rows", "pixels"])
def test_bin_cull_renders_the_same(arch, forward):
    """Dropping the bins no ellipse reaches changes no image, median or feature, and the gradients only by
    summation order, for every backward schedule."""
    rng = np.random.default_rng()
    g, cam = anisotropic_room(5000, 131, 96, int(rng.integers(100)), rng)
    feats = rng.standard_normal((len(g), 3)).astype(np.float32)
    gc = rng.standard_normal((96, 131, 3)).astype(np.float32)
    gd = rng.standard_normal((96, 131)).astype(np.float32)
    gs = rng.standard_normal((96, 131)).astype(np.float32)
    outs, grads = {}, {}
    for cull in ("box", "ellipse"):
        for sch in ("rows", "tiles", "pixels"):
            ras = Rasterizer(RasterConfig(forward=forward, schedule=sch, bin_cull=cull))
            if sch == "rows":
                outs[cull] = ras.render(g, cam, features=feats, median=True, surface=(0.1, 0.05))
            grads[cull, sch] = ras.backward(outs[cull], gc, gd, gs)
    a, b = outs["box"], outs["ellipse"]
    assert b.ctx.pairs < a.ctx.pairs
    for name in ("color", "depth", "alpha", "features", "median", "surface"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name), err_msg=name)
    for sch in ("rows", "tiles", "pixels"):
        for name in ("means", "log_scales", "quats", "opacity_logits", "colors", "mean2d"):
            x, y = getattr(grads["ellipse", sch], name), getattr(grads["box", sch], name)
            assert np.linalg.norm(x - y) <= 1e-5 * np.linalg.norm(y) + 1e-7, (sch, name, arch)


def test_depth_order_is_a_stable_argsort():
    """``depth_order`` (the ordered binning's front-to-back order) against numpy's stable argsort: many exact
    ties, a sparse visible set, and depths that make it fall back (0, negative, NaN, float64)."""
    from onlinepg_ti.raster.rasterizer import depth_order

    rng = np.random.default_rng()
    n = 5000
    depth = rng.uniform(0.05, 8.0, n).astype(np.float32)
    depth[rng.integers(0, n, n // 3)] = depth[rng.integers(0, n, n // 3)]  # exact ties
    depth[:50] = np.float32(2.5)
    for vis in (np.arange(n), np.sort(rng.choice(n, n // 4, replace=False)), np.array([7])):
        want = vis[np.argsort(depth[vis], kind="stable")].astype(np.int32)
        got = depth_order(depth, vis)
        assert got.dtype == np.int32 and np.array_equal(got, want)
    for bad in (0.0, -1.0, np.nan):
        d = depth.copy()
        d[11] = bad
        vis = np.arange(n)
        np.testing.assert_array_equal(depth_order(d, vis), vis[np.argsort(d, kind="stable")])
    d64 = depth.astype(np.float64)
    np.testing.assert_array_equal(depth_order(d64, np.arange(n)), np.argsort(d64, kind="stable"))
    assert depth_order(depth, np.zeros(0, np.int64)).size == 0
