"""Shared fixtures: Taichi archs present here, the real frames in ../shared/data, small synthetic scenes."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("ONLINEPG_SHARED_DATA", ROOT.parent / "shared" / "data"))


def _probe_archs():
    from onlinepg_ti import backend

    found = backend.available()
    backend.init("cpu")
    return found


ARCHS = _probe_archs()


def arch_params():
    """cpu always; vulkan and cuda when they initialise here (skipped with the reason otherwise)."""
    out = []
    for a in ("cpu", "vulkan", "cuda"):
        marks = [] if a in ARCHS else [pytest.mark.skip(reason=f"Taichi arch {a} is not available on this machine")]
        out.append(pytest.param(a, marks=marks, id=a))
    return out


@pytest.fixture(params=arch_params())
def arch(request):
    from onlinepg_ti import backend

    backend.init(request.param)
    yield request.param
    backend.init("cpu")


def shared_scene(name: str) -> Path:
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"real test frames not found at {path} (set ONLINEPG_SHARED_DATA)")
    return path


def _small_scene(tmp_path_factory, noise: str):
    """A small scene (40 frames, priors every 5th, D = 24), rendered once per session."""
    from onlinepg_ti import backend
    from onlinepg_ti.synth import SynthOptions, synthesize

    backend.init("cpu")
    out = tmp_path_factory.mktemp(f"{noise}_small")
    synthesize(out, SynthOptions(scene="small", noise=noise, seed=3, frames=40, dim=24, prior_every=5))
    return out


@pytest.fixture(scope="session")
def clean_small(tmp_path_factory):
    return _small_scene(tmp_path_factory, "clean")


@pytest.fixture(scope="session")
def realistic_small(tmp_path_factory):
    return _small_scene(tmp_path_factory, "realistic")
