import builtins

import pytest

from onlinepg_ti.deps import import_open3d
from onlinepg_ti.errors import OnlinePGError


def test_open3d_imports_here():
    assert hasattr(import_open3d(), "geometry")


def test_missing_libusb_says_what_to_install(monkeypatch):
    real = builtins.__import__

    def fake(name, *a, **k):
        if name == "open3d":
            raise OSError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")
        return real(name, *a, **k)

    monkeypatch.delitem(__import__("sys").modules, "open3d", raising=False)
    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(OnlinePGError, match="apt-get install libusb-1.0-0"):
        import_open3d()


def test_every_subpackage_is_installed():
    """A regular (non-editable) install ships only the packages pyproject.toml lists."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    text = (root / "pyproject.toml").read_text()
    subs = [p.parent.name for p in (root / "src" / "onlinepg_ti").glob("*/__init__.py")]
    assert subs and all(f'"onlinepg_ti.{s}"' in text for s in subs), subs
