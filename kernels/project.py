"""Stage 1 of the rasterizer: EWA projection of 3D Gaussians to screen space, one thread per Gaussian.

Sigma' = J W Sigma W^T J^T + eps2d I, conic = Sigma'^-1, radius = ceil(3 sqrt(lambda_max)), and the rectangle
of 16x16 tiles the footprint touches; with ``affine`` a second pass adds the depth slope
g = Sigma'^-1 J W Sigma w_z of splat_depth="affine" (``reference.raster.depth_slope``).
Culled Gaussians (z < near, degenerate, off-screen) get radius 0 and
an empty rectangle. Constants and conventions: ``onlinepg_ti.reference.raster`` (the float64 oracle).
"""
import taichi as ti


from .constants import ALPHA_MIN, BIN, EPS2D, FOV_CLAMP, LAMBDA_FLOOR, TILE

SUB = TILE // BIN


@ti.func
def quat_to_rotmat(w, x, y, z):
    """Unit quaternion (w, x, y, z) -> 3x3 rotation."""
    return ti.Matrix([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


@ti.func
def ewa_jacobian(p, fx, fy, lim_x, lim_y):
    """The projection's Jacobian at camera-space point ``p`` (EWA's local affine approximation), with x/z and
    y/z clamped to +-lim (FOV_CLAMP x the half view: a Gaussian far off-screen keeps a bounded footprint)."""
    z = p[2]
    tx = ti.min(ti.max(p[0] / z, -lim_x), lim_x) * z
    ty = ti.min(ti.max(p[1] / z, -lim_y), lim_y) * z
    return ti.Matrix([[fx / z, 0.0, -fx * tx / (z * z)], [0.0, fy / z, -fy * ty / (z * z)]])


@ti.func
def unit_rotation(q):
    """The rotation of quaternion ``q`` (w, x, y, z), normalised first (the optimiser leaves it unnormalised)."""
    qn = q.norm()
    return quat_to_rotmat(q[0] / qn, q[1] / qn, q[2] / qn, q[3] / qn)


Vec2 = ti.types.vector(2, ti.f32)
Vec3 = ti.types.vector(3, ti.f32)
Vec4 = ti.types.vector(4, ti.f32)
Rect = ti.types.vector(4, ti.i32)


@ti.kernel
def project_kernel(
    means: ti.types.ndarray(dtype=Vec3, ndim=1),  # (N, 3)
    log_scales: ti.types.ndarray(dtype=Vec3, ndim=1),  # (N, 3)
    quats: ti.types.ndarray(dtype=Vec4, ndim=1),  # (N, 4) w x y z
    opacity_logits: ti.types.ndarray(dtype=ti.f32, ndim=1),
    w2c: ti.types.ndarray(dtype=ti.f32, ndim=2),  # (3, 4) world -> camera [R | t]
    fx: ti.f32, fy: ti.f32, cx: ti.f32, cy: ti.f32, width: ti.i32, height: ti.i32, near: ti.f32,
    n: ti.i32,
    mean2d: ti.types.ndarray(dtype=Vec2, ndim=1),  # out (N, 2)
    conic: ti.types.ndarray(dtype=Vec3, ndim=1),  # out (N, 3) a b c
    depth: ti.types.ndarray(dtype=ti.f32, ndim=1),  # out (N,)
    radius: ti.types.ndarray(dtype=ti.i32, ndim=1),  # out (N,)
    rect: ti.types.ndarray(dtype=Rect, ndim=1),  # out (N, 4) bin x0 y0 x1 y1 (exclusive): the list bins
    slope: ti.types.ndarray(dtype=Vec2, ndim=1),  # out (N, 2) with affine: g, E[z | pixel] = z + g . (pixel - mean2d)
    affine: ti.template(),  # splat_depth = "affine": the depth slope's pass is compiled in
):
    """Every output row is written once, as a whole vector (culled Gaussians get zeros), after the inputs
    are read as whole rows: a scalar ndarray access reloads the array's address after any store.

    With ``affine``, a second pass over the Gaussians writes the depth slope g = Q Cov(u, z), Cov(u, z) =
    J W Sigma w_z (w_z the rotation's last row), Q the conic: the slope of the conditional mean depth under
    the EWA linearisation; 0 for culled Gaussians (every row written). A pass of its own, after the first,
    so the centre depth's projection compiles as it did (sharing its expressions reorders them under fast
    math: conics one ulp off)."""
    tiles_x = (width + TILE - 1) // TILE
    tiles_y = (height + TILE - 1) // TILE
    lim_x = FOV_CLAMP * 0.5 * width / fx
    lim_y = FOV_CLAMP * 0.5 * height / fy
    W = ti.Matrix([[w2c[r, c] for c in ti.static(range(3))] for r in ti.static(range(3))])
    t = ti.Vector([w2c[0, 3], w2c[1, 3], w2c[2, 3]])
    w_z = ti.Vector([w2c[2, 0], w2c[2, 1], w2c[2, 2]])
    for i in range(n):
        p = W @ means[i] + t
        z = p[2]
        rad = 0
        box = ti.Vector([0, 0, 0, 0])
        m2 = ti.Vector([0.0, 0.0])
        cn = ti.Vector([0.0, 0.0, 0.0])
        if z > near:
            q = quats[i]
            ls = log_scales[i]
            logit = opacity_logits[i]
            J = ewa_jacobian(p, fx, fy, lim_x, lim_y)
            R = unit_rotation(q)
            S = ti.Vector([ti.exp(ls[0]), ti.exp(ls[1]), ti.exp(ls[2])])
            M = R @ ti.Matrix([[S[0], 0.0, 0.0], [0.0, S[1], 0.0], [0.0, 0.0, S[2]]])
            T = J @ W
            TM = T @ M
            cov = TM @ TM.transpose()
            a = cov[0, 0] + EPS2D
            b = cov[0, 1]
            c = cov[1, 1] + EPS2D
            det = a * c - b * b
            if det > 0:
                mid = 0.5 * (a + c)
                lam = mid + ti.sqrt(ti.max(LAMBDA_FLOOR, mid * mid - det))
                r = ti.ceil(3.0 * ti.sqrt(lam))
                mx = fx * p[0] / z + cx
                my = fy * p[1] / z + cy
                x0 = ti.min(ti.max(ti.floor((mx - r) / TILE), 0.0), tiles_x)
                y0 = ti.min(ti.max(ti.floor((my - r) / TILE), 0.0), tiles_y)
                x1 = ti.min(ti.max(ti.floor((mx + r) / TILE) + 1.0, 0.0), tiles_x)
                y1 = ti.min(ti.max(ti.floor((my + r) / TILE) + 1.0, 0.0), tiles_y)
                if x1 > x0 and y1 > y0:  # visible: its 16x16-tile rectangle is on screen
                    rad = ti.cast(r, ti.i32)
                    # bins: where alpha can reach 1/255 (power >= log(1/(255 sigma)), an exact ellipse box,
                    # +1 px for rounding) inside the tile rectangle that defines which pixels see it
                    op = 1.0 / (1.0 + ti.exp(-logit))
                    thr = ti.log(ALPHA_MIN / op)
                    if thr < 0:
                        ex = ti.sqrt(-2.0 * thr * a) + 1.0
                        ey = ti.sqrt(-2.0 * thr * c) + 1.0
                        bx0 = ti.max(ti.floor((mx - ex) / BIN), x0 * SUB)
                        by0 = ti.max(ti.floor((my - ey) / BIN), y0 * SUB)
                        bx1 = ti.min(ti.floor((mx + ex) / BIN) + 1.0, x1 * SUB)
                        by1 = ti.min(ti.floor((my + ey) / BIN) + 1.0, y1 * SUB)
                        bx1 = ti.min(bx1, ti.cast((width + BIN - 1) // BIN, ti.f32))
                        by1 = ti.min(by1, ti.cast((height + BIN - 1) // BIN, ti.f32))
                        if bx1 > bx0 and by1 > by0:
                            box = ti.Vector([ti.cast(bx0, ti.i32), ti.cast(by0, ti.i32), ti.cast(bx1, ti.i32),
                                             ti.cast(by1, ti.i32)])
                    m2 = ti.Vector([mx, my])
                    cn = ti.Vector([c / det, -b / det, a / det])
        radius[i] = rad
        rect[i] = box
        mean2d[i] = m2
        depth[i] = z
        conic[i] = cn
    if ti.static(affine):
        for i in range(n):
            sl = ti.Vector([0.0, 0.0])
            if radius[i] > 0:
                p = W @ means[i] + t
                q = quats[i]
                ls = log_scales[i]
                cn = conic[i]
                J = ewa_jacobian(p, fx, fy, lim_x, lim_y)
                R = unit_rotation(q)
                M = R @ ti.Matrix([[ti.exp(ls[0]), 0.0, 0.0], [0.0, ti.exp(ls[1]), 0.0], [0.0, 0.0, ti.exp(ls[2])]])
                cuz = (J @ W) @ (M @ (M.transpose() @ w_z))
                sl = ti.Vector([cn[0] * cuz[0] + cn[1] * cuz[1], cn[1] * cuz[0] + cn[2] * cuz[1]])
            slope[i] = sl
