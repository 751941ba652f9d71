"""Stage 5 of the rasterizer: backward of the EWA projection, one thread per Gaussian.

From dL/d(2D mean), dL/d(conic) and dL/dz (the depth channel) to the 3D mean, the log-scales and the
quaternion. Conic = Sigma'^-1 gives dL/dSigma' = -Q G_Q Q; Sigma' = T Sigma T^T (T = J W) gives
dL/dSigma = T^T G T and dL/dT = 2 G T Sigma; J depends on the camera-space mean (with the 1.3 tan(fov/2)
clamp of x/z, y/z, whose clamped branch has no x or y derivative); Sigma = (R S)(R S)^T gives the scale and
rotation terms, and the quaternion's normalisation is differentiated too. With splat_depth = "affine" the
depth slope g = Q s (s = T Sigma w_z, ``reference.raster.depth_slope``) adds dL/dQ = dL/dg s^T (to Sigma'
through the same -Q . Q, symmetrised), dL/ds = Q dL/dg (to T and Sigma), and the -g dL/dz that the per-pixel
depth z + g . (pixel - mean2d) puts on the 2D mean.

Rows are read and written as whole vector elements (one address computation each; see raster_forward.Row),
and each Gaussian's output row is stored once.
"""
import taichi as ti

from .constants import FOV_CLAMP

from .project import Vec3, Vec4, quat_to_rotmat
from .raster_backward import Grad
NGEO = 10  # per Gaussian: dL/dmean (3), dL/dlog_scale (3), dL/dquat (4)
Geo = ti.types.vector(NGEO, ti.f32)


@ti.kernel
def project_backward_kernel(
    means: ti.types.ndarray(dtype=Vec3, ndim=1),
    log_scales: ti.types.ndarray(dtype=Vec3, ndim=1),
    quats: ti.types.ndarray(dtype=Vec4, ndim=1),
    w2c: ti.types.ndarray(dtype=ti.f32, ndim=2),
    fx: ti.f32, fy: ti.f32, width: ti.i32, height: ti.i32,
    n: ti.i32,
    radius: ti.types.ndarray(dtype=ti.i32, ndim=1),
    conic: ti.types.ndarray(dtype=Vec3, ndim=1),
    g_screen: ti.types.ndarray(dtype=Grad, ndim=1),  # reduce_kernel's rows: mean2d 0:2, conic 2:5, z 9, slope 10:12
    g_geo: ti.types.ndarray(dtype=Geo, ndim=1),  # out (N,): mean 0:3, log-scale 3:6, quaternion 6:10
    affine: ti.template(),  # splat_depth = "affine": the slope's terms are compiled in
):
    lim_x = FOV_CLAMP * 0.5 * width / fx
    lim_y = FOV_CLAMP * 0.5 * height / fy
    W = ti.Matrix([[w2c[r, c] for c in ti.static(range(3))] for r in ti.static(range(3))])
    t = ti.Vector([w2c[0, 3], w2c[1, 3], w2c[2, 3]])
    for i in range(n):
        out = ti.Vector.zero(ti.f32, NGEO)
        if radius[i] > 0:
            gs_ = g_screen[i]
            cn = conic[i]
            q = quats[i]
            ls = log_scales[i]
            p = W @ means[i] + t
            x, y, z = p[0], p[1], p[2]
            rx = x / z
            ry = y / z
            clamp_x = rx < -lim_x or rx > lim_x
            clamp_y = ry < -lim_y or ry > lim_y
            tx = ti.min(ti.max(rx, -lim_x), lim_x) * z
            ty = ti.min(ti.max(ry, -lim_y), lim_y) * z
            J = ti.Matrix([[fx / z, 0.0, -fx * tx / (z * z)], [0.0, fy / z, -fy * ty / (z * z)]])
            qn = q.norm()
            w_, x_, y_, z_ = q[0] / qn, q[1] / qn, q[2] / qn, q[3] / qn
            R = quat_to_rotmat(w_, x_, y_, z_)
            s = ti.Vector([ti.exp(ls[0]), ti.exp(ls[1]), ti.exp(ls[2])])
            M = R @ ti.Matrix([[s[0], 0.0, 0.0], [0.0, s[1], 0.0], [0.0, 0.0, s[2]]])
            Sigma = M @ M.transpose()
            T = J @ W

            # conic -> 2D covariance
            Q = ti.Matrix([[cn[0], cn[1]], [cn[1], cn[2]]])
            GQ = ti.Matrix([[gs_[2], 0.5 * gs_[3]], [0.5 * gs_[3], gs_[4]]])
            G2 = -(Q @ GQ @ Q)
            # 2D covariance -> 3D covariance and T
            G3 = T.transpose() @ G2 @ T
            GT = 2.0 * (G2 @ T @ Sigma)
            GJ = GT @ W.transpose()

            # camera-space mean: 2D mean, depth and J
            gm2x, gm2y = gs_[0], gs_[1]
            # The slope's terms, in one block after the centre depth's (left as they were, so the centre depth
            # compiles exactly as before: sharing expressions lets fast math reorder them). g = Q s with
            # s = Cov(u, z) = T Sigma w_z: dL/dQ = dL/dg s^T goes to Sigma' as the conic's gradient does
            # (-Q . Q, then T^T . T to Sigma and 2 . T Sigma to T); dL/ds = Q dL/dg to T and Sigma; and the
            # pixel depth z + g . (pixel - mean2d) puts -g dL/dz on the 2D mean.
            if ti.static(affine):
                w_z = ti.Vector([W[2, 0], W[2, 1], W[2, 2]])
                Sw = Sigma @ w_z
                s_uz = T @ Sw
                gg = ti.Vector([gs_[10], gs_[11]])
                G2s = -(Q @ (0.5 * (gg.outer_product(s_uz) + s_uz.outer_product(gg))) @ Q)
                h = Q @ gg
                Th = T.transpose() @ h
                G3 += T.transpose() @ G2s @ T + 0.5 * (Th.outer_product(w_z) + w_z.outer_product(Th))
                GJ += (2.0 * (G2s @ T @ Sigma) + h.outer_product(Sw)) @ W.transpose()
                sl = Q @ s_uz
                gm2x -= sl[0] * gs_[9]
                gm2y -= sl[1] * gs_[9]
            gp = ti.Vector([0.0, 0.0, 0.0])
            gp[0] += gm2x * fx / z
            gp[1] += gm2y * fy / z
            gp[2] += -(gm2x * fx * x + gm2y * fy * y) / (z * z)
            gp[2] += gs_[9]
            gp[2] += GJ[0, 0] * (-fx / (z * z)) + GJ[1, 1] * (-fy / (z * z))
            if clamp_x:
                gp[2] += GJ[0, 2] * (fx * tx / (z * z * z))  # J02 = -fx * lim / z
            else:
                gp[0] += GJ[0, 2] * (-fx / (z * z))
                gp[2] += GJ[0, 2] * (2.0 * fx * x / (z * z * z))
            if clamp_y:
                gp[2] += GJ[1, 2] * (fy * ty / (z * z * z))
            else:
                gp[1] += GJ[1, 2] * (-fy / (z * z))
                gp[2] += GJ[1, 2] * (2.0 * fy * y / (z * z * z))
            gm = W.transpose() @ gp
            for k in ti.static(range(3)):
                out[k] = gm[k]

            # 3D covariance -> scales and rotation
            GM = 2.0 * (G3 @ M)
            GR = ti.Matrix.zero(ti.f32, 3, 3)
            for k in ti.static(range(3)):
                gsk = 0.0
                for j in ti.static(range(3)):
                    gsk += GM[j, k] * R[j, k]
                    GR[j, k] = GM[j, k] * s[k]
                out[3 + k] = gsk * s[k]
            gw = 2.0 * (-z_ * GR[0, 1] + y_ * GR[0, 2] + z_ * GR[1, 0] - x_ * GR[1, 2] - y_ * GR[2, 0] + x_ * GR[2, 1])
            gx = 2.0 * (y_ * GR[0, 1] + z_ * GR[0, 2] + y_ * GR[1, 0] - 2.0 * x_ * GR[1, 1] - w_ * GR[1, 2]
                        + z_ * GR[2, 0] + w_ * GR[2, 1] - 2.0 * x_ * GR[2, 2])
            gy = 2.0 * (-2.0 * y_ * GR[0, 0] + x_ * GR[0, 1] + w_ * GR[0, 2] + x_ * GR[1, 0] + z_ * GR[1, 2]
                        - w_ * GR[2, 0] + z_ * GR[2, 1] - 2.0 * y_ * GR[2, 2])
            gz = 2.0 * (-2.0 * z_ * GR[0, 0] - w_ * GR[0, 1] + x_ * GR[0, 2] + w_ * GR[1, 0] - 2.0 * z_ * GR[1, 1]
                        + y_ * GR[1, 2] + x_ * GR[2, 0] + y_ * GR[2, 1])
            dot = gw * w_ + gx * x_ + gy * y_ + gz * z_
            out[6] = (gw - dot * w_) / qn
            out[7] = (gx - dot * x_) / qn
            out[8] = (gy - dot * y_) / qn
            out[9] = (gz - dot * z_) / qn
        g_geo[i] = out
