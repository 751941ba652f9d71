"""Optional heavy imports, loaded lazily with an install hint instead of a bare ImportError."""
from __future__ import annotations

from .errors import OnlinePGError


def import_open3d():
    """Import open3d, or say exactly what is missing (its wheel links the system library libusb-1.0)."""
    try:
        import open3d  # noqa: F401
    except OSError as exc:  # a shared library the wheel links is missing
        if "libusb" in str(exc):
            raise OnlinePGError(
                f"open3d could not load libusb-1.0 ({exc}). Install it: apt-get install libusb-1.0-0 "
                "(Debian/Ubuntu), dnf install libusb1 (Fedora), brew install libusb (macOS)") from None
        raise OnlinePGError(f"open3d failed to load a system library: {exc}") from None
    except ImportError as exc:
        raise OnlinePGError(f"open3d is not installed ({exc}): pip install open3d-cpu (Linux x86_64) "
                            "or pip install open3d") from None
    return open3d
