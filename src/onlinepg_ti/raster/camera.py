"""Pinhole intrinsics, a posed camera, and the per-Gaussian bound the ellipse bin cull tests against."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..kernels.constants import ALPHA_MIN, BIN_CULL_MARGIN


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the depth camera, in pixels, for an image of ``width`` x ``height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    def scaled(self, width: int, height: int) -> "Intrinsics":
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height)


@dataclass(frozen=True, eq=False)
class Camera(Intrinsics):
    """A pinhole camera: intrinsics and image size (``Intrinsics``'), a camera-to-world ``pose`` (OpenCV axes)
    and the near plane. Frozen, as its intrinsics are: ``dataclasses.replace`` makes a changed copy."""

    pose: np.ndarray
    near: float = 0.01

    @classmethod
    def from_intrinsics(cls, pose: np.ndarray, K, near: float = 0.01) -> "Camera":
        """A camera from a reader's ``Intrinsics`` and a camera-to-world pose."""
        return cls(K.fx, K.fy, K.cx, K.cy, K.width, K.height, np.asarray(pose, np.float64), near)

    def world_to_camera(self):
        R = self.pose[:3, :3].T
        return R, -R @ self.pose[:3, 3]


def bin_cull_limit(opacity_logits: np.ndarray) -> np.ndarray:
    """Per Gaussian, the bound on d^T Q d within which its alpha can reach 1/255, -2 log(1/(255 sigma)), widened
    by BIN_CULL_MARGIN (float32, for ``bin_meets_ellipse``); -1 where sigma < 1/255 (no pixel at all)."""
    # the formula below, -2 log(ALPHA_MIN / sigmoid(x)) * (1 + M) + M, done in place on one float64 copy: it runs
    # on every render, and the temporaries of the plain expression cost a third of its time (the same operations
    # in the same order, so the same bits)
    t = np.array(opacity_logits, np.float64)
    np.negative(t, out=t)
    np.exp(t, out=t)
    t += 1.0
    np.divide(1.0, t, out=t)  # sigma
    np.divide(ALPHA_MIN, t, out=t)
    np.log(t, out=t)
    t *= -2.0  # q
    reach = t > 0
    t *= 1.0 + BIN_CULL_MARGIN
    t += BIN_CULL_MARGIN
    t[~reach] = -1.0
    return t.astype(np.float32)
