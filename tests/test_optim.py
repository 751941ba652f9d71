"""Adam kernel against numpy, the growable store, and an optimisation that must converge."""
import numpy as np
import pytest

from onlinepg_ti.mapping.gaussians import AdamConfig, GaussianStore
from onlinepg_ti.raster.rasterizer import (Camera, GaussianParams, Gradients, Rasterizer, RenderOutput, l1_rgbd_loss,
                                            rendered_depth)


def test_adam_kernel_matches_numpy(arch):
    from onlinepg_ti.kernels.adam import adam_kernel

    rng = np.random.default_rng()
    n = 1000
    p = rng.standard_normal(n).astype(np.float32)
    m = np.zeros(n, np.float32)
    v = np.zeros(n, np.float32)
    pr, mr, vr = p.astype(np.float64), np.zeros(n), np.zeros(n)
    b1, b2, eps, lr = 0.9, 0.999, 1e-8, 0.01
    for t in range(1, 6):
        g = rng.standard_normal(n).astype(np.float32)
        adam_kernel(p, g, m, v, n, lr, b1, b2, eps, 1 - b1 ** t, 1 - b2 ** t)
        mr = b1 * mr + (1 - b1) * g
        vr = b2 * vr + (1 - b2) * g.astype(np.float64) ** 2
        pr -= lr * (mr / (1 - b1 ** t)) / (np.sqrt(vr / (1 - b2 ** t)) + eps)
    np.testing.assert_allclose(p, pr, atol=1e-5)
    np.testing.assert_allclose(v, vr, rtol=1e-3, atol=1e-9)  # float32 moments


def test_scatter_add_rows_kernel_matches_numpy(arch):
    from onlinepg_ti.kernels.scatter import scatter_add_rows_kernel

    rng = np.random.default_rng()
    n, m, c = 500, 200, 10
    dst = rng.standard_normal((n, c)).astype(np.float32)
    ref = dst.astype(np.float64)
    for w in (1.0 / 6, -2.5):
        rows = rng.choice(n, m, replace=False).astype(np.int32)  # distinct, unsorted
        src = rng.standard_normal((m, c)).astype(np.float32)
        scatter_add_rows_kernel(src, rows, w, dst)
        for i, r in enumerate(rows):  # the obvious loop
            ref[r] += w * src[i].astype(np.float64)
    np.testing.assert_allclose(dst, ref, rtol=1e-5, atol=1e-5)


def test_accumulate_sums_views_into_their_rows(arch):
    """The mapper's gradient total: views over different Gaussian subsets land in their own rows, weighted."""
    from onlinepg_ti.mapping.mapper import _accumulate, _take

    rng = np.random.default_rng()
    n = 300
    fields = ("means", "log_scales", "quats", "opacity_logits", "colors", "mean2d")
    want = {k: np.zeros((n,) + s, np.float64) for k, s in zip(fields, ((3,), (3,), (4,), (), (3,), (2,)))}
    total = None
    for rows in (None, rng.choice(n, 120, replace=False), np.array([], np.int64), rng.choice(n, 40, replace=False)):
        m = n if rows is None else len(rows)
        g = Gradients.from_packed(rng.standard_normal((m, 10)).astype(np.float32),
                                  rng.standard_normal((m, 10)).astype(np.float32))
        total = _accumulate(total, g, 0.25, rows, n)
        for k in fields:
            want[k][slice(None) if rows is None else rows] += 0.25 * getattr(g, k)
    for k in fields:
        np.testing.assert_allclose(getattr(total, k), want[k], rtol=1e-5, atol=1e-6)
    idx = np.sort(rng.choice(n, 50, replace=False))
    part = _take(total, idx)
    np.testing.assert_array_equal(part.colors, total.colors[idx])
    assert part.packed is not None and len(part.packed[0]) == 50


def test_paper_learning_rates():
    c = AdamConfig()
    assert (c.lr_means, c.lr_opacity_logits, c.lr_log_scales, c.lr_colors, c.lr_quats) == (0.00015, 0.05, 0.001, 0.001, 0.01)
    from onlinepg_ti.config import load_config

    m = load_config([], ["mapping.lr.position=0.0003"]).mapping
    assert AdamConfig.from_mapping(m).lr_means == 0.0003 and AdamConfig.from_mapping(m).lr_quats == 0.01


def make(n, rng, base=0.0):
    return GaussianParams.cast(rng.standard_normal((n, 3)) + base, np.zeros((n, 3)), np.tile([1, 0, 0, 0], (n, 1)),
                               np.zeros(n), rng.uniform(0, 1, (n, 3)))


def test_store_grows_and_prunes():
    rng = np.random.default_rng()
    s = GaussianStore(capacity=16)
    a, b = make(10, rng), make(30, rng, base=5)
    s.append(a, keyframe=0, mask_id=np.arange(10))
    s.append(b, keyframe=1)
    assert len(s) == 40 and s.capacity >= 40
    np.testing.assert_array_equal(s.params().means[10:], b.means)
    assert s.tag("keyframe").tolist() == [0] * 10 + [1] * 30 and s.tag("mask_id")[:10].tolist() == list(range(10))
    keep = np.zeros(40, bool)
    keep[::3] = True
    s.step(Gradients(*(np.ones_like(x) for x in (s.params().means, s.params().log_scales, s.params().quats,
                                                   s.params().opacity_logits, s.params().colors)),
                     mean2d=np.zeros((40, 2))), AdamConfig())
    moved = s.params().means.copy()
    assert s.prune(keep) == 40 - keep.sum()
    np.testing.assert_array_equal(s.params().means, moved[keep])
    assert s.tag("keyframe").tolist() == [k for k, kp in zip([0] * 10 + [1] * 30, keep) if kp]
    s.append(make(100, rng))
    assert len(s) == keep.sum() + 100 and s.capacity >= len(s)


@pytest.mark.parametrize("depth_render", ["expected", "normalized", "median"])
def test_optimisation_converges(arch, depth_render):
    """Fit perturbed Gaussians to a target rendered from the true ones: loss falls >= 10x in 300 steps. Off the
    cpu only "median", whose loss feeds every gradient input the kernels take (colour, depth, silhouette,
    median depth): the other two run the same kernels with fewer of them, and lavapipe takes ~20 s a case."""
    if arch != "cpu" and depth_render != "median":
        pytest.skip("the median case runs every kernel path of this test off the cpu")
    rng = np.random.default_rng(7)
    n = 60
    cam = Camera(60.0, 60.0, 31.5, 23.5, 64, 48, np.eye(4))
    means = np.array([0, 0, 3.0]) + rng.uniform(-1, 1, (n, 3)) * [1.2, 0.9, 0.3]
    true = GaussianParams.cast(means, np.log(rng.uniform(0.08, 0.2, (n, 3))), rng.standard_normal((n, 4)),
                               rng.uniform(0.5, 2.5, n), rng.uniform(0, 1, (n, 3)))
    r = Rasterizer()
    target = r.render(true, cam, median=True)
    target_depth = rendered_depth(target, depth_render)
    init = GaussianParams.cast(true.means + rng.normal(0, 0.05, (n, 3)), true.log_scales + np.log(1.4),
                               true.quats + rng.normal(0, 0.3, (n, 4)), np.zeros(n), rng.uniform(0, 1, (n, 3)))
    store = GaussianStore()
    store.append(init)
    cfg = AdamConfig(lr_means=0.002, lr_colors=0.01, lr_log_scales=0.01, lr_opacity_logits=0.05, lr_quats=0.01)
    losses = []
    for _ in range(300):
        out = r.render(store.params(), cam, median=depth_render == "median")
        loss, gc, gd, ga, gm = l1_rgbd_loss(out, target.color, target_depth, 0.9, depth_render)
        assert (ga is None) == (depth_render == "expected") and (gm is None) == (depth_render != "median")
        losses.append(loss)
        store.step(r.backward(out, gc, gd, ga, gm), cfg)
    assert store.finite()
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])


def test_l1_loss_gradient():
    rng = np.random.default_rng()
    from onlinepg_ti.raster.rasterizer import RenderOutput

    H, W = 5, 6
    out = RenderOutput(rng.uniform(0, 1, (H, W, 3)), rng.uniform(1, 2, (H, W)), np.ones((H, W)))
    rgb, depth = rng.uniform(0, 1, (H, W, 3)), rng.uniform(1, 2, (H, W))
    depth[0, :] = 0  # invalid depth: no gradient there
    loss, gc, gd, ga, gm = l1_rgbd_loss(out, rgb, depth, 0.9)
    assert ga is None and gm is None
    eps = 1e-6
    k = (2, 3, 1)
    out.color[k] += eps
    l2 = l1_rgbd_loss(out, rgb, depth, 0.9)[0]
    assert (l2 - loss) / eps == pytest.approx(gc[k], rel=1e-4)
    assert np.all(gd[0] == 0) and np.all(gd[1:] != 0)
    valid = depth > 0
    want = 0.9 * np.abs(out.color - rgb).mean() + 0.1 * np.abs(out.depth - depth)[valid].mean()
    assert l2 == pytest.approx(want, rel=1e-6)


def test_normalized_depth_loss_gradients():
    """depth_render = normalized: D = N / max(A, floor). Its image gradients (dL/dN, dL/dA) against central
    differences in float64, on pixels with the silhouette above and below the floor."""
    rng = np.random.default_rng()
    H, W, floor = 6, 7, 0.5
    N = rng.uniform(0.5, 2.0, (H, W))
    A = rng.uniform(0.05, 1.0, (H, W))
    A[0, :3], A[1, :3] = 0.2, 0.9  # both sides of the floor for sure
    color = rng.uniform(0, 1, (H, W, 3))
    rgb = rng.uniform(0, 1, (H, W, 3))
    depth = rng.uniform(1, 3, (H, W))
    depth[2, 0] = 0  # invalid: no gradient

    def loss(n, a):
        return l1_rgbd_loss(RenderOutput(color, n, a), rgb, depth, 0.9, "normalized", floor)

    _, _, gd, ga, gm = loss(N, A)
    assert gm is None
    assert np.allclose(rendered_depth(RenderOutput(color, N, A), "normalized", floor), N / np.maximum(A, floor))
    eps = 1e-7
    for k in np.ndindex(H, W):
        for grad, which in ((gd, 0), (ga, 1)):
            p, m = [N.copy(), A.copy()], [N.copy(), A.copy()]
            p[which][k] += eps
            m[which][k] -= eps
            fd = (loss(*p)[0] - loss(*m)[0]) / (2 * eps)
            assert fd == pytest.approx(grad[k], rel=1e-3, abs=1e-9), (k, which)
    assert gd[2, 0] == 0 and ga[2, 0] == 0
    assert np.all(ga[A < floor] == 0) and np.all(ga[(A > floor) & (depth > 0)] != 0)
    with pytest.raises(ValueError, match="depth render"):
        rendered_depth(RenderOutput(color, N, A), "mean")
    with pytest.raises(ValueError, match="no median"):
        rendered_depth(RenderOutput(color, N, A), "median")


def test_median_depth_loss_gradients():
    """depth_render = median: a pixel with a median reads it (dL/dmedian = the depth L1's subgradient, nothing
    to the depth sum or the silhouette); one without reads the normalized depth N / max(A, 0.5) with its
    gradients. Against central differences in float64."""
    rng = np.random.default_rng()
    H, W, floor = 6, 7, 0.5
    N = rng.uniform(0.2, 1.0, (H, W))
    A = rng.uniform(0.05, 1.0, (H, W))
    M = np.where(A >= 0.5, rng.uniform(1.0, 3.0, (H, W)), 0.0)  # a median exactly where T crossed 0.5
    A[0, :3], A[1, :3] = 0.2, 0.9
    M[0, :3], M[1, :3] = 0.0, 2.0
    color, rgb = rng.uniform(0, 1, (H, W, 3)), rng.uniform(0, 1, (H, W, 3))
    depth = rng.uniform(1, 3, (H, W))
    depth[2, 0] = 0

    def loss(n, a, m):
        return l1_rgbd_loss(RenderOutput(color, n, a, median=m), rgb, depth, 0.9, "median", floor)

    d = rendered_depth(RenderOutput(color, N, A, median=M), "median", floor)
    np.testing.assert_allclose(d, np.where(M > 0, M, N / floor))
    _, _, gd, ga, gm = loss(N, A, M)
    eps = 1e-7
    for k in np.ndindex(H, W):
        for grad, which in ((gd, 0), (ga, 1), (gm, 2)):
            p, m = [N.copy(), A.copy(), M.copy()], [N.copy(), A.copy(), M.copy()]
            p[which][k] += eps
            m[which][k] -= eps
            if which == 2 and M[k] == 0:
                continue  # no median: moving 0 is not a depth
            fd = (loss(*p)[0] - loss(*m)[0]) / (2 * eps)
            assert fd == pytest.approx(grad[k], rel=1e-3, abs=1e-9), (k, which)
    has, ok = M > 0, depth > 0
    assert np.all(gm[~has] == 0) and np.all(gm[has & ok] != 0)
    assert np.all(gd[has] == 0) and np.all(ga == 0)
