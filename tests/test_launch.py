"""The fast kernel launch (onlinepg_ti.launch): the same results as Taichi's own path, which it keeps for the
first call of each argument signature and for every argument it does not handle."""
import numpy as np
import pytest
import taichi as ti

from onlinepg_ti import launch

Vec3 = ti.types.vector(3, ti.f32)


@ti.kernel
def _affine_kernel(x: ti.types.ndarray(dtype=Vec3, ndim=1), scale: ti.f32, shift: ti.i32, n: ti.i32,
                   out: ti.types.ndarray(dtype=ti.f32, ndim=2), squared: ti.template()):
    for i in range(n):
        for k in ti.static(range(3)):
            v = x[i][k] * scale + shift
            if ti.static(squared):
                v = v * v
            out[i, k] = v


@ti.kernel
def _any_dtype_kernel(x: ti.types.ndarray(), out: ti.types.ndarray()):
    for i in range(x.shape[0]):
        out[i] = x[i] * 2


@ti.kernel
def _sum_kernel(x: ti.types.ndarray(dtype=ti.f32, ndim=1)) -> ti.f32:
    s = 0.0
    for i in range(x.shape[0]):
        s += x[i]
    return s


def _taichi_path(kernel, *args):
    """Call ``kernel`` through Taichi's own ``Kernel.__call__``, bypassing the fast path."""
    from taichi.lang.kernel_impl import Kernel

    original = getattr(Kernel.__call__, "__wrapped__", Kernel.__call__)
    saved = Kernel.__call__
    Kernel.__call__ = original
    try:
        return kernel(*args)
    finally:
        Kernel.__call__ = saved


def _entries(kernel) -> int:
    """How many signatures the fast path has recorded for ``kernel`` (a ti.kernel function)."""
    primal = kernel._primal
    state = primal.__dict__.get("_onlinepg_fast")
    return 0 if state is None or state[0] is not primal.compiled_kernels else len(state[2])


def test_installed_by_backend_init(arch):
    from taichi.lang.kernel_impl import Kernel

    assert launch.install()
    assert hasattr(Kernel.__call__, "__wrapped__")


def test_fast_path_matches_taichis_own(arch):
    seed = int(np.random.SeedSequence().entropy % 2**31)
    rng = np.random.default_rng(seed)
    for squared in (False, True):
        for n in (1, 37, 1000):
            x = rng.normal(size=(n, 3)).astype(np.float32)
            scale, shift = float(rng.normal()), int(rng.integers(-3, 4))
            want = np.full((n, 3), np.nan, np.float32)
            _taichi_path(_affine_kernel, x, scale, shift, n, want, squared)
            first = np.full((n, 3), np.nan, np.float32)
            _affine_kernel(x, scale, shift, n, first, squared)  # records the signature
            got = np.full((n, 3), np.nan, np.float32)
            _affine_kernel(x, np.float32(scale), np.int64(shift), n, got, squared)  # the fast path
            for name, out in (("first", first), ("fast", got)):
                assert np.array_equal(out, want), f"{name} call differs (seed {seed}, n {n}, squared {squared})"
    assert _entries(_affine_kernel) == 2  # one signature per template value: the array shapes do not enter


def test_dtype_and_element_shape_select_their_own_instance(arch):
    for dtype in (np.float32, np.int32, np.float32, np.int32):
        x = np.arange(10).astype(dtype)
        out = np.zeros(10, dtype)
        _any_dtype_kernel(x, out)
        assert out.dtype == dtype and np.array_equal(out, 2 * np.arange(10).astype(dtype))
    assert _entries(_any_dtype_kernel) == 2


def test_arguments_it_does_not_handle_keep_taichis_errors(arch):
    x = np.zeros((4, 3), np.float32)
    out = np.zeros((4, 3), np.float32)
    _affine_kernel(x, 1.0, 0, 4, out, False)
    _affine_kernel(x, 1.0, 0, 4, out, False)
    fortran = np.asfortranarray(np.arange(12, dtype=np.float32).reshape(4, 3))
    _affine_kernel(fortran, 1.0, 0, 4, out, False)  # Taichi's path: it copies the array
    assert np.array_equal(out, fortran)
    with pytest.raises(ValueError, match="contiguous"):
        _affine_kernel(np.zeros((8, 3), np.float32)[::2], 1.0, 0, 4, out, False)
    with pytest.raises(Exception):  # an int argument given a float: Taichi's own type error
        _affine_kernel(x, 1.0, 0.5, 4, out, False)
    with pytest.raises(Exception):  # a Vec3 array given 4 columns: Taichi's own shape error, not a fast launch
        _affine_kernel(np.zeros((4, 4), np.float32), 1.0, 0, 4, out, False)


def test_kernels_that_return_values_keep_taichis_path(arch):
    x = np.arange(5, dtype=np.float32)
    assert _sum_kernel(x) == pytest.approx(10.0)
    assert _sum_kernel(x + 1) == pytest.approx(15.0)
    assert _entries(_sum_kernel) == 0


def test_a_reset_forgets_the_signatures():
    from onlinepg_ti import backend

    x = np.ones((3, 3), np.float32)
    out = np.zeros((3, 3), np.float32)
    backend.init("cpu")
    _affine_kernel(x, 2.0, 1, 3, out, False)
    assert _entries(_affine_kernel) >= 1
    assert backend._try_init("cpu")  # ti.reset and ti.init on the same arch: every kernel's instances go
    assert _entries(_affine_kernel) == 0
    out[:] = 0
    _affine_kernel(x, 2.0, 1, 3, out, False)
    _affine_kernel(x, 2.0, 1, 3, out, False)
    assert np.array_equal(out, np.full((3, 3), 3.0, np.float32))


def test_switch_off(monkeypatch):
    from onlinepg_ti.errors import BackendError

    monkeypatch.setenv("ONLINEPG_TI_FAST_LAUNCH", "0")
    assert not launch.wanted()
    monkeypatch.setenv("ONLINEPG_TI_FAST_LAUNCH", "maybe")
    with pytest.raises(BackendError, match="ONLINEPG_TI_FAST_LAUNCH"):
        launch.wanted()
    monkeypatch.delenv("ONLINEPG_TI_FAST_LAUNCH")
    assert launch.wanted()
