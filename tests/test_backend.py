import pytest

from onlinepg_ti import backend
from onlinepg_ti.errors import BackendError
from conftest import ARCHS


def test_cpu_initialises():
    assert backend.init("cpu") == "cpu"


def test_unknown_arch_is_an_error():
    with pytest.raises(BackendError, match="unknown arch"):
        backend.init("tpu")


@pytest.mark.skipif("cuda" in ARCHS, reason="a CUDA device is present here")
def test_missing_cuda_is_an_error_not_a_fallback():
    with pytest.raises(BackendError, match="cuda is not available"):
        backend.init("cuda")
    assert backend.init("cpu") == "cpu"


def test_auto_picks_something_available():
    backend._current = None
    got = backend.init("auto")
    assert got in ARCHS
    backend.init("cpu")


def test_fast_math_switch(monkeypatch):
    monkeypatch.delenv("ONLINEPG_TI_FAST_MATH", raising=False)
    assert backend.fast_math() is True
    for off in ("0", "false", "OFF"):
        monkeypatch.setenv("ONLINEPG_TI_FAST_MATH", off)
        assert backend.fast_math() is False
    monkeypatch.setenv("ONLINEPG_TI_FAST_MATH", "fast")
    with pytest.raises(BackendError, match="ONLINEPG_TI_FAST_MATH must be 0 or 1"):
        backend.fast_math()


def test_memoised_source_positions_give_taichi_s_own_text(monkeypatch):
    """The memo returns, for every node a fresh kernel compiles, the excerpt Taichi itself formats, and is hit
    where one function is transformed again (an inlined ti.func in an unrolled loop)."""
    import numpy as np
    import taichi as ti
    from taichi.lang.ast import ast_transformer_utils as atu

    backend.init("cpu")
    memoised = atu.ASTTransformerContext.get_pos_info
    assert getattr(memoised, "memoised", False), "backend.init did not install the memo on this Taichi"
    calls = []

    def checked(self, node):
        got = memoised(self, node)
        calls.append((got, memoised.original(self, node)))
        return got

    monkeypatch.setattr(atu.ASTTransformerContext, "get_pos_info", checked)

    @ti.func
    def twice_plus(x):
        y = x * 2.0
        return y + 1.0

    @ti.kernel
    def fill(out: ti.types.ndarray(dtype=ti.f32, ndim=1)):
        for i in range(out.shape[0]):
            acc = 0.0
            for k in ti.static(range(4)):
                acc += twice_plus(ti.cast(i + k, ti.f32))
            out[i] = acc

    out = np.zeros(5, np.float32)
    fill(out)
    np.testing.assert_allclose(out, [sum(2.0 * (i + k) + 1.0 for k in range(4)) for i in range(5)])
    assert calls and all(a == b for a, b in calls)
    assert len({id(a) for a, _ in calls}) < len(calls)  # the memo's own strings handed out again: hits
    assert any("in twice_plus:" in a and "y = x * 2.0" in a for a, _ in calls)  # its own lines


def test_compile_errors_still_point_at_the_source():
    import numpy as np
    import taichi as ti

    backend.init("cpu")

    @ti.kernel
    def broken(out: ti.types.ndarray(dtype=ti.f32, ndim=1)):
        for i in range(out.shape[0]):
            out[i] = undefined_name_here * 2.0  # noqa: F821

    with pytest.raises(Exception, match=r"(?s)undefined_name_here \* 2\.0.*\^"):
        broken(np.zeros(2, np.float32))
