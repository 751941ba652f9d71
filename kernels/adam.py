"""Adam over one flat parameter array (one call per parameter group, each with its own learning rate).

m = b1 m + (1 - b1) g;  v = b2 v + (1 - b2) g^2;  p -= lr * (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps).
"""
import taichi as ti


@ti.kernel
def adam_kernel(param: ti.types.ndarray(dtype=ti.f32, ndim=1), grad: ti.types.ndarray(dtype=ti.f32, ndim=1),
                m: ti.types.ndarray(dtype=ti.f32, ndim=1), v: ti.types.ndarray(dtype=ti.f32, ndim=1),
                n: ti.i32, lr: ti.f32, beta1: ti.f32, beta2: ti.f32, eps: ti.f32,
                bias1: ti.f32, bias2: ti.f32):  # bias_k = 1 - beta_k^t
    for i in range(n):
        g = grad[i]
        mi = beta1 * m[i] + (1.0 - beta1) * g
        vi = beta2 * v[i] + (1.0 - beta2) * g * g
        m[i] = mi
        v[i] = vi
        param[i] -= lr * (mi / bias1) / (ti.sqrt(vi / bias2) + eps)
