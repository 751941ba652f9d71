"""Taichi backend selection: ``ti.init`` once per process, never a silent fallback.

Taichi itself falls back to the CPU with only a log line when CUDA or Vulkan is missing; here a requested
arch that does not come up is a :class:`BackendError`. ``auto`` tries cuda, then vulkan, then cpu.

Taichi's fast math stays on (its default): turning it off doubled the CPU rasterizer's forward+backward in
`bench raster` (docs/rasterizer.md). The price is that two kernels computing the same expression may round
it differently, so a pixel within an ulp of a compositing threshold can differ between schedules. Set
``ONLINEPG_TI_FAST_MATH=0`` to turn it off, e.g. to time that choice or to get schedules that agree bit for bit.

Taichi's front end formats a source excerpt for every AST node it compiles (``get_pos_info``, for error
messages and debug info), again at every inlined call and unrolled ``ti.static`` iteration of the same
function; ``memoise_source_positions`` caches that pure function, which took about 3 s of every process's
kernel compilation (the offline cache skips the back end, not this). ``launch.install`` likewise skips
Taichi's per-call argument processing for a kernel called again with arguments of the same kinds.
"""
from __future__ import annotations

import contextlib
import os
from typing import Optional

from . import launch
from .errors import BackendError

ARCHS = ("cpu", "cuda", "vulkan")
_current: Optional[str] = None


def _ti():
    import taichi as ti

    return ti


def _arch_name(arch) -> str:
    name = getattr(arch, "name", str(arch))
    return {"x64": "cpu", "arm64": "cpu"}.get(name, name)


def fast_math() -> bool:
    """Whether kernels compile with Taichi's fast math: on unless ``ONLINEPG_TI_FAST_MATH`` is 0 (or false/off)."""
    value = os.environ.get("ONLINEPG_TI_FAST_MATH", "1").strip().lower()
    if value not in ("0", "1", "false", "true", "off", "on", ""):
        raise BackendError(f"ONLINEPG_TI_FAST_MATH must be 0 or 1, got {value!r}")
    return value not in ("0", "false", "off")


_POS_INFO_VERSIONS = ("1.7.",)  # Taichi releases whose get_pos_info reads only what the memo key holds


def memoise_source_positions() -> bool:
    """Cache Taichi's per-node source excerpt (``ASTTransformerContext.get_pos_info``) on everything it reads:
    the file, the function's first line and indent, the node's type and span (and its body's first line, where
    the excerpt stops there) and the source lines of the span, so a function re-transformed at another call site
    gets the same text without formatting it again. Returns whether it is installed: only on the Taichi
    versions it was checked against (``_POS_INFO_VERSIONS``), once per process."""
    import importlib.metadata

    try:
        from taichi.lang.ast import ast_transformer_utils as atu
    except ImportError:
        return False
    ctx_cls = getattr(atu, "ASTTransformerContext", None)
    original = getattr(ctx_cls, "get_pos_info", None)
    if getattr(original, "memoised", False):
        return True
    if original is None or not importlib.metadata.version("taichi").startswith(_POS_INFO_VERSIONS):
        return False
    memo = {}

    def get_pos_info(self, node):
        body = getattr(node, "body", None)
        try:
            key = (self.file, self.lineno_offset, self.indent, self.func.func.__name__, type(node).__name__,
                   node.lineno, node.col_offset, node.end_lineno, node.end_col_offset,
                   body[0].lineno if isinstance(body, list) and body else None,
                   tuple(self.src[node.lineno - 1:node.end_lineno]))
        except (AttributeError, IndexError, TypeError):  # not a node the excerpt was written for: no cache
            return original(self, node)
        text = memo.get(key)
        if text is None:
            text = memo[key] = original(self, node)
        return text

    get_pos_info.memoised = True
    get_pos_info.original = original
    ctx_cls.get_pos_info = get_pos_info
    return True


def _try_init(name: str) -> bool:
    ti = _ti()
    memoise_source_positions()
    launch.install()
    target = {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan}[name]
    ti.reset()
    kw = {}
    if os.environ.get("ONLINEPG_TI_THREADS"):  # the CPU threads of one process (batch: the cores a scene got)
        kw["cpu_max_num_threads"] = max(1, int(os.environ["ONLINEPG_TI_THREADS"]))
    ti.init(arch=target, offline_cache=True, log_level=os.environ.get("ONLINEPG_TI_LOG", "warn"),
            default_fp=ti.f32, random_seed=0, fast_math=fast_math(), **kw)
    got = _arch_name(ti.lang.impl.current_cfg().arch)
    return got == name


def init(arch: str = "cpu") -> str:
    """Initialise Taichi on ``arch`` (cpu|cuda|vulkan|auto) and return the arch actually running.

    Re-initialising with the arch already running is free; another arch resets Taichi (fields are lost,
    kernels recompile). Kernels here take ndarrays, so nothing else needs rebuilding.
    """
    global _current
    fast_math()  # a bad ONLINEPG_TI_FAST_MATH is its own error, not "arch not available"
    if arch not in ARCHS + ("auto",):
        raise BackendError(f"unknown arch {arch!r}; choose one of cpu, cuda, vulkan, auto")
    if arch != "auto" and _current == arch:
        return arch
    if arch == "auto":
        if _current is not None:
            return _current
        for name in ("cuda", "vulkan", "cpu"):
            if _try_init(name):
                _current = name
                return name
        raise BackendError("no Taichi arch could be initialised")
    if not _try_init(arch):
        _current = None
        hint = {
            "cuda": "no CUDA device or driver was found",
            "vulkan": "no Vulkan device was found (on Debian/Ubuntu: apt-get install mesa-vulkan-drivers)",
        }.get(arch, "")
        raise BackendError(f"--arch {arch} is not available on this machine: {hint}")
    _current = arch
    return arch


def current() -> Optional[str]:
    return _current


def available() -> list:
    """The archs that initialise here (probes each; resets Taichi, then restores the previous arch)."""
    global _current
    fast_math()
    previous = _current
    found = []
    for name in ARCHS:
        with contextlib.suppress(Exception):  # a broken driver is "not available", whatever it raises
            if _try_init(name):
                found.append(name)
    _current = None
    if previous is not None:
        init(previous)
    return found
