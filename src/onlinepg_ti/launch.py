"""Kernel launches without Taichi's per-call argument processing (``install``; ``backend.init`` calls it).

Taichi 1.7's ``Kernel.__call__`` re-derives, on every launch, which compiled instance the arguments select
(a key built argument by argument) and sets each argument through a chain of isinstance tests; with numpy
arrays that is about 35 us an argument, 0.7-1.1 ms for the projection's 18 (0.1 ms here; ad hoc, AMD EPYC
VM), most of the cost of the smaller kernels and, at 13-14 launches per rendered view, about 5 % of a view's
time (docs/rasterizer.md). The fast path here keeps Taichi's own compilation and launch: the first call of
each argument signature goes through ``Kernel.__call__`` unchanged (it checks the arguments, compiles or
loads the kernel, launches it), and records which compiled kernel that signature selected; a later call with
the same signature sets the arguments directly on a launch context and launches that kernel.

A signature is what Taichi keys its instances on, made cheap to compute: per numpy argument its dtype, ndim
and element shape (which select the instance, as Taichi's mapper does), per template argument its value.
Anything else takes Taichi's own path, every time: keyword arguments, Taichi ndarrays or fields as
arguments, matrix or struct arguments, non-contiguous arrays, kernels that return values or print, autodiff
tapes, template values that are not plain constants. ``ti.reset`` (which empties a kernel's compiled
instances) empties its signatures too. Installed only on the Taichi releases it was checked against
(``_VERSIONS``); ``ONLINEPG_TI_FAST_LAUNCH=0`` keeps Taichi's own path for every call (to time the two, or
to rule the fast path out).
"""
from __future__ import annotations

import importlib.metadata
import os
from typing import Optional

import numpy as np

_ND, _FLOAT, _INT, _UINT, _TEMPLATE = range(5)
_PLAIN = (bool, int, float, str, type(None))
_INT32_MAX = 2 ** 31 - 1
_VERSIONS = ("1.7.",)
_installed = False


def wanted() -> bool:
    """Whether the fast path is asked for: yes unless ``ONLINEPG_TI_FAST_LAUNCH`` is 0 (or false/off)."""
    from .errors import BackendError

    value = os.environ.get("ONLINEPG_TI_FAST_LAUNCH", "1").strip().lower()
    if value not in ("0", "1", "false", "true", "off", "on", ""):
        raise BackendError(f"ONLINEPG_TI_FAST_LAUNCH must be 0 or 1, got {value!r}")
    return value not in ("0", "false", "off")


def _plan(kernel):
    """Per argument of ``kernel``: (kind, element dims), or None when an argument needs Taichi's own path."""
    from taichi.lang.enums import Layout
    from taichi.types import ndarray_type, primitive_types, template
    from taichi.types.utils import is_signed
    from taichi.lang.util import cook_dtype

    if kernel.return_type is not None:
        return None
    plan = []
    for arg in kernel.arguments:
        anno = arg.annotation
        if isinstance(anno, template):
            plan.append((_TEMPLATE, 0))
        elif isinstance(anno, ndarray_type.NdarrayType):
            if anno.layout != Layout.AOS:
                return None
            dims = 0 if anno.dtype is None or id(anno.dtype) in primitive_types.type_ids else anno.dtype.ndim
            plan.append((_ND, dims))
        elif id(anno) in primitive_types.real_type_ids:
            plan.append((_FLOAT, 0))
        elif id(anno) in primitive_types.integer_type_ids:
            plan.append((_INT if is_signed(cook_dtype(anno)) else _UINT, 0))
        else:
            return None
    return tuple(plan)


def _signature(plan, args):
    """The instance key of ``args`` under ``plan``, or None when they need Taichi's own path."""
    sig = []
    for (kind, dims), v in zip(plan, args):
        if kind == _ND:
            if type(v) is not np.ndarray or not v.flags.c_contiguous or v.size > _INT32_MAX:
                return None
            sig.append((v.dtype.num, v.ndim, v.shape[v.ndim - dims:] if dims else ()))
        elif kind == _TEMPLATE:
            if type(v) not in _PLAIN:
                return None
            sig.append((type(v), v))
        elif kind == _FLOAT:
            if not isinstance(v, (float, int, np.floating, np.integer)):
                return None
        elif not isinstance(v, (int, np.integer)):
            return None
    return tuple(sig)


class _Entry:
    """One signature's compiled kernel and how to set each argument on its launch context."""

    __slots__ = ("t_kernel", "setters")

    def __init__(self, t_kernel, plan):
        self.t_kernel = t_kernel
        setters = []
        slot = 0
        for i, (kind, dims) in enumerate(plan):
            if kind == _TEMPLATE:
                continue
            setters.append((i, (slot,), kind, dims))
            slot += 1
        self.setters = tuple(setters)

    def launch(self, prog, args):
        ctx = self.t_kernel.make_launch_context()
        for i, index, kind, dims in self.setters:
            v = args[i]
            if kind == _ND:
                shape = v.shape[:v.ndim - dims] if dims else v.shape
                ctx.set_arg_external_array_with_shape(index, v.ctypes.data, v.nbytes, list(shape), 0)
            elif kind == _FLOAT:
                ctx.set_arg_float(index, float(v))
            elif kind == _INT:
                ctx.set_arg_int(index, int(v))
            else:
                ctx.set_arg_uint(index, int(v))
        prog.launch_kernel(prog.compile_kernel(prog.config(), prog.get_device_caps(), self.t_kernel), ctx)


def install() -> bool:
    """Route every ``ti.kernel`` call through the fast path (once per process); False where it is not
    installed (not asked for, another Taichi release, or a ``Kernel`` without what it relies on: then every
    call keeps Taichi's own path)."""
    global _installed
    if _installed:
        return True
    if not wanted() or not importlib.metadata.version("taichi").startswith(_VERSIONS):
        return False
    from taichi.lang import impl
    from taichi.lang.exception import handle_exception_from_cpp
    from taichi.lang.kernel_impl import Kernel
    from taichi.lang.enums import AutodiffMode

    original = Kernel.__call__
    if not all(hasattr(Kernel, name) for name in ("ensure_compiled", "launch_kernel")):
        return False

    def call(self, *args, **kwargs):
        runtime = self.runtime
        state = self.__dict__.get("_onlinepg_fast")
        if state is None or state[0] is not self.compiled_kernels:
            state = (self.compiled_kernels, _plan(self), {})
            self._onlinepg_fast = state
        plan, entries = state[1], state[2]
        if (plan is None or kwargs or len(args) != len(plan) or self.autodiff_mode != AutodiffMode.NONE
                or runtime.target_tape or runtime.fwd_mode_manager):
            return original(self, *args, **kwargs)
        sig = _signature(plan, args)
        if sig is None:
            return original(self, *args, **kwargs)
        entry: Optional[_Entry] = entries.get(sig)
        if entry is None:
            result = original(self, *args)  # checks, compiles and launches as Taichi does
            if not self.has_print:
                key = self.ensure_compiled(*args)
                entries[sig] = _Entry(self.compiled_kernels[key], plan)
            return result
        try:
            entry.launch(impl.get_runtime().prog, args)
        except Exception as e:  # Taichi's own re-raise of a C++ error
            raise handle_exception_from_cpp(e) from None
        return None

    call.__wrapped__ = original
    Kernel.__call__ = call
    _installed = True
    return True
