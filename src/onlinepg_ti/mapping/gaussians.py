"""Growable Gaussian storage and its Adam optimiser.

``GaussianStore`` keeps every parameter group (and its Adam moments) in arrays of a capacity that doubles
when full, so appending a keyframe's Gaussians is amortised O(new) and no kernel is recompiled for a new
size (kernels take ndarrays of any length). ``prune`` compacts in place. Each Gaussian also remembers the
keyframe and the 2D mask id it came from (the 3D segments of the local map).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional

import numpy as np

from ..config import MappingConfig
from ..raster.rasterizer import GaussianParams, Gradients

GROUPS = {"means": 3, "log_scales": 3, "quats": 4, "opacity_logits": 1, "colors": 3}
TAGS = {"keyframe": np.int32, "mask_id": np.int32}


_PAPER = MappingConfig()  # the learning rates are named once, in the config


@dataclass
class AdamConfig:
    """Adam per parameter group; defaults are the paper's rates (``mapping.lr_*`` in configs/default.yaml)."""

    lr_means: float = _PAPER.lr.position
    lr_opacity_logits: float = _PAPER.lr.opacity
    lr_log_scales: float = _PAPER.lr.scale
    lr_colors: float = _PAPER.lr.color
    lr_quats: float = _PAPER.lr.rotation
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-15  # as 3DGS' optimiser

    def lr(self, group: str) -> float:
        return getattr(self, f"lr_{group}")

    @staticmethod
    def from_mapping(m: MappingConfig) -> "AdamConfig":
        """The rates of a resolved config (so ``--set mapping.lr.position=...`` reaches the optimiser)."""
        return AdamConfig(m.lr.position, m.lr.opacity, m.lr.scale, m.lr.color, m.lr.rotation)


class GaussianStore:
    """Parameters, Adam state and tags of a growing set of Gaussians."""

    def __init__(self, capacity: int = 1024):
        self.n = 0
        self.step_count = 0
        self._cap = 0
        self._p: Dict[str, np.ndarray] = {}
        self._m: Dict[str, np.ndarray] = {}
        self._v: Dict[str, np.ndarray] = {}
        self._tags: Dict[str, np.ndarray] = {}
        self._reserve(capacity)

    def __len__(self) -> int:
        return self.n

    @property
    def capacity(self) -> int:
        return self._cap

    def _reserve(self, need: int) -> None:
        if need <= self._cap:
            return
        cap = max(need, 2 * self._cap, 16)
        for name, d in GROUPS.items():
            for store in (self._p, self._m, self._v):
                new = np.zeros((cap, d) if d > 1 else cap, np.float32)
                if name in store:
                    new[:self.n] = store[name][:self.n]
                store[name] = new
        for name, dt in TAGS.items():
            new = np.full(cap, -1, dt)
            if name in self._tags:
                new[:self.n] = self._tags[name][:self.n]
            self._tags[name] = new
        self._cap = cap

    def append(self, params: GaussianParams, keyframe: int = -1, mask_id: Optional[np.ndarray] = None) -> slice:
        """Add Gaussians (Adam moments start at zero); returns their slice."""
        k = len(params)
        self._reserve(self.n + k)
        s = slice(self.n, self.n + k)
        for name in GROUPS:
            self._p[name][s] = getattr(params, name)
        for store in (self._m, self._v):
            for name in GROUPS:
                store[name][s] = 0
        self._tags["keyframe"][s] = keyframe
        self._tags["mask_id"][s] = -1 if mask_id is None else mask_id
        self.n += k
        return s

    def prune(self, keep: np.ndarray) -> int:
        """Keep the Gaussians where ``keep`` (bool, length n) is true; returns how many were removed."""
        keep = np.asarray(keep, bool)
        if keep.shape != (self.n,):
            raise ValueError(f"keep must have shape ({self.n},)")
        idx = np.nonzero(keep)[0]
        m = len(idx)
        for store in (self._p, self._m, self._v, self._tags):
            for name, arr in store.items():
                arr[:m] = arr[idx]
        removed = self.n - m
        self.n = m
        return removed

    def subset(self, idx: np.ndarray) -> "GaussianStore":
        """A store of copies of the Gaussians ``idx`` (parameters, Adam moments, step count; no tags), to be
        optimised on its own and written back with ``assign``."""
        s = GaussianStore(max(len(idx), 16))
        s.n = len(idx)
        s.step_count = self.step_count
        for (_, mine), (_, theirs) in zip(self._stores(False), s._stores(False)):
            for name in GROUPS:
                theirs[name][:s.n] = mine[name][idx]
        return s

    def assign(self, idx: np.ndarray, sub: "GaussianStore") -> None:
        """Write a ``subset(idx)`` back (parameters, moments, step count)."""
        if sub.n != len(idx):
            raise ValueError("subset of another size")
        for (_, mine), (_, theirs) in zip(self._stores(False), sub._stores(False)):
            for name in GROUPS:
                mine[name][idx] = theirs[name][:sub.n]
        self.step_count = sub.step_count

    def params(self) -> GaussianParams:
        """Views (no copies) of the live parameters."""
        return GaussianParams(*(self._p[name][:self.n] for name in GROUPS))

    def tag(self, name: str) -> np.ndarray:
        return self._tags[name][:self.n]

    def step(self, grads: Gradients, config: AdamConfig) -> None:
        """One Adam step of every group with its own learning rate (bias-corrected)."""
        from onlinepg_ti.kernels.adam import adam_kernel

        self.step_count += 1
        t = self.step_count
        b1, b2 = 1 - config.beta1 ** t, 1 - config.beta2 ** t
        for name, d in GROUPS.items():
            n = self.n * d
            if n == 0:
                continue
            g = np.ascontiguousarray(getattr(grads, name), np.float32).reshape(-1)
            p = self._p[name][:self.n].reshape(-1)
            m = self._m[name][:self.n].reshape(-1)
            v = self._v[name][:self.n].reshape(-1)
            adam_kernel(p, g, m, v, n, config.lr(name), config.beta1, config.beta2, config.eps, b1, b2)

    def _stores(self, with_tags: bool = True):
        stores = [("p", self._p), ("m", self._m), ("v", self._v)]
        return stores + [("tag", self._tags)] if with_tags else stores

    def state_dict(self, with_tags: bool = True) -> Dict[str, np.ndarray]:
        """Everything needed to continue optimising exactly where this store stands (for checkpoints)."""
        d = {"step_count": np.array(self.step_count, np.int64)}
        for prefix, store in self._stores(with_tags):
            for name, arr in store.items():
                d[f"{prefix}/{name}"] = arr[:self.n].copy()
        return d

    @staticmethod
    def from_state(d: Dict[str, np.ndarray]) -> "GaussianStore":
        n = len(d["p/means"])
        s = GaussianStore(max(n, 1024))
        s.n = n
        s.restore(d)
        return s

    def snapshot(self) -> Dict[str, np.ndarray]:
        """A copy of what a step changes (parameters, moments, step count), to undo a step that went non-finite."""
        return self.state_dict(with_tags=False)

    def restore(self, snap: Dict[str, np.ndarray]) -> None:
        """Put back a ``snapshot`` or ``state_dict`` of a store of the same size (tags only if it has them)."""
        if len(snap["p/means"]) != self.n:
            raise ValueError("snapshot of a store of another size")
        for prefix, store in self._stores(with_tags="tag/keyframe" in snap):
            for name, arr in store.items():
                arr[:self.n] = snap[f"{prefix}/{name}"]
        self.step_count = int(snap["step_count"])

    def finite(self) -> bool:
        return all(np.isfinite(self._p[name][:self.n]).all() for name in GROUPS)
