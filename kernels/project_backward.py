"""Stage 5 of the rasterizer: backward of the EWA projection, one thread per Gaussian.

From dL/d(2D mean), dL/d(conic) and dL/dz (the depth channel) to the 3D mean, the log-scales and the
quaternion. Conic = Sigma'^-1 gives dL/dSigma' = -Q G_Q Q; Sigma' = T Sigma T^T (T = J W) gives
dL/dSigma = T^T G T and dL/dT = 2 G T Sigma; J depends on the camera-space mean (with the 1.3 tan(fov/2)
clamp of x/z, y/z, whose clamped branch has no x or y derivative); Sigma = (R S)(R S)^T gives the scale and
rotation terms, and the quaternion's normalisation is differentiated too.
"""
import taichi as ti

from onlinepg_ti.reference.raster import FOV_CLAMP

from .project import quat_to_rotmat


@ti.kernel
def project_backward_kernel(
    means: ti.types.ndarray(dtype=ti.f32, ndim=2),
    log_scales: ti.types.ndarray(dtype=ti.f32, ndim=2),
    quats: ti.types.ndarray(dtype=ti.f32, ndim=2),
    w2c: ti.types.ndarray(dtype=ti.f32, ndim=2),
    fx: ti.f32, fy: ti.f32, width: ti.i32, height: ti.i32,
    n: ti.i32,
    radius: ti.types.ndarray(dtype=ti.i32, ndim=1),
    conic: ti.types.ndarray(dtype=ti.f32, ndim=2),
    g_mean2d: ti.types.ndarray(dtype=ti.f32, ndim=2),
    g_conic: ti.types.ndarray(dtype=ti.f32, ndim=2),
    g_depth: ti.types.ndarray(dtype=ti.f32, ndim=1),
    g_means: ti.types.ndarray(dtype=ti.f32, ndim=2),  # out (N, 3), overwritten
    g_log_scales: ti.types.ndarray(dtype=ti.f32, ndim=2),  # out (N, 3)
    g_quats: ti.types.ndarray(dtype=ti.f32, ndim=2),  # out (N, 4)
):
    lim_x = FOV_CLAMP * 0.5 * width / fx
    lim_y = FOV_CLAMP * 0.5 * height / fy
    for i in range(n):
        for k in ti.static(range(3)):
            g_means[i, k] = 0.0
            g_log_scales[i, k] = 0.0
        for k in ti.static(range(4)):
            g_quats[i, k] = 0.0
        if radius[i] > 0:
            W = ti.Matrix([[w2c[r, c] for c in ti.static(range(3))] for r in ti.static(range(3))])
            t = ti.Vector([w2c[0, 3], w2c[1, 3], w2c[2, 3]])
            p = W @ ti.Vector([means[i, 0], means[i, 1], means[i, 2]]) + t
            x, y, z = p[0], p[1], p[2]
            rx = x / z
            ry = y / z
            clamp_x = rx < -lim_x or rx > lim_x
            clamp_y = ry < -lim_y or ry > lim_y
            tx = ti.min(ti.max(rx, -lim_x), lim_x) * z
            ty = ti.min(ti.max(ry, -lim_y), lim_y) * z
            J = ti.Matrix([[fx / z, 0.0, -fx * tx / (z * z)], [0.0, fy / z, -fy * ty / (z * z)]])
            qw, qx, qy, qz = quats[i, 0], quats[i, 1], quats[i, 2], quats[i, 3]
            qn = ti.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            w_, x_, y_, z_ = qw / qn, qx / qn, qy / qn, qz / qn
            R = quat_to_rotmat(w_, x_, y_, z_)
            s = ti.Vector([ti.exp(log_scales[i, 0]), ti.exp(log_scales[i, 1]), ti.exp(log_scales[i, 2])])
            M = R @ ti.Matrix([[s[0], 0.0, 0.0], [0.0, s[1], 0.0], [0.0, 0.0, s[2]]])
            Sigma = M @ M.transpose()
            T = J @ W

            # conic -> 2D covariance
            Q = ti.Matrix([[conic[i, 0], conic[i, 1]], [conic[i, 1], conic[i, 2]]])
            GQ = ti.Matrix([[g_conic[i, 0], 0.5 * g_conic[i, 1]], [0.5 * g_conic[i, 1], g_conic[i, 2]]])
            G2 = -(Q @ GQ @ Q)
            # 2D covariance -> 3D covariance and T
            G3 = T.transpose() @ G2 @ T
            GT = 2.0 * (G2 @ T @ Sigma)
            GJ = GT @ W.transpose()

            # camera-space mean: 2D mean, depth and J
            gp = ti.Vector([0.0, 0.0, 0.0])
            gp[0] += g_mean2d[i, 0] * fx / z
            gp[1] += g_mean2d[i, 1] * fy / z
            gp[2] += -(g_mean2d[i, 0] * fx * x + g_mean2d[i, 1] * fy * y) / (z * z)
            gp[2] += g_depth[i]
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
                g_means[i, k] = gm[k]

            # 3D covariance -> scales and rotation
            GM = 2.0 * (G3 @ M)
            GR = ti.Matrix.zero(ti.f32, 3, 3)
            for k in ti.static(range(3)):
                gs = 0.0
                for j in ti.static(range(3)):
                    gs += GM[j, k] * R[j, k]
                    GR[j, k] = GM[j, k] * s[k]
                g_log_scales[i, k] = gs * s[k]
            gw = 2.0 * (-z_ * GR[0, 1] + y_ * GR[0, 2] + z_ * GR[1, 0] - x_ * GR[1, 2] - y_ * GR[2, 0] + x_ * GR[2, 1])
            gx = 2.0 * (y_ * GR[0, 1] + z_ * GR[0, 2] + y_ * GR[1, 0] - 2.0 * x_ * GR[1, 1] - w_ * GR[1, 2]
                        + z_ * GR[2, 0] + w_ * GR[2, 1] - 2.0 * x_ * GR[2, 2])
            gy = 2.0 * (-2.0 * y_ * GR[0, 0] + x_ * GR[0, 1] + w_ * GR[0, 2] + x_ * GR[1, 0] + z_ * GR[1, 2]
                        - w_ * GR[2, 0] + z_ * GR[2, 1] - 2.0 * y_ * GR[2, 2])
            gz = 2.0 * (-2.0 * z_ * GR[0, 0] - w_ * GR[0, 1] + x_ * GR[0, 2] + w_ * GR[1, 0] - 2.0 * z_ * GR[1, 1]
                        + y_ * GR[1, 2] + x_ * GR[2, 0] + y_ * GR[2, 1])
            dot = gw * w_ + gx * x_ + gy * y_ + gz * z_
            g_quats[i, 0] = (gw - dot * w_) / qn
            g_quats[i, 1] = (gx - dot * x_) / qn
            g_quats[i, 2] = (gy - dot * y_) / qn
            g_quats[i, 3] = (gz - dot * z_) / qn
