"""The global map (paper §3.3): each window's local grids matched (eq. 10-11) and fused (eq. 12-15) into it.

Storage is the local grids' layout grown over the run: one row per voxel in arrival order, with a sorted
key index beside it (``sorted_keys``/``sorted_rows``) for lookups; F in float16 (rows padded to the kernels'
16-channel block), C, T, K. Appending a voxel never moves the rows, so the D-wide arrays are only copied
when the capacity doubles. The per-voxel arithmetic runs in ``kernels/global_fuse.py``.

Choices where the paper is terse (see also ``matching.py``):
  - Eq. 12 says "each voxel occupied by a clustered instance". ``feature_voxels = all`` (default) fuses the
    features of every voxel the window observed, so floor or wall pixels that no mask covered still get a
    class; ``instances`` restricts eq. 12 to the voxels of the window's instances.
  - Eq. 13-15 per voxel of a local instance whose global id is g (its match, or a new id when unmatched):
    a voxel no instance holds takes g with K_l; a voxel g already holds gains K_l (eq. 13); a voxel another
    instance holds keeps it with K_g - K_l when K_l <= K_g (eq. 14), else passes to g with K_l - K_g (eq. 15).
    So a matched instance does not overwrite a voxel held more firmly by another instance.
  - ``feature_grid = False`` (paper Table 3 #2) keeps one feature per global instance (the confidence-
    weighted mean of everything fused into it) instead of the voxel grid F; matching and the output grid
    then read that feature at each of the instance's voxels, and voxels of no instance have none.
"""
from __future__ import annotations

import mmap
import time
from typing import Callable, Dict, Optional

import numpy as np

from ..config import FusionConfig
from .voxels import Grid, classify_voxels, unpack_keys
from .grids import LocalGrid
from .output import INSTANCE_MODES, complete_instances
from .matching import (MODES, block_rows, instance_feature_sums, instance_sums, match_instances, padded_dim,
                       padded_rows, unit_rows)


def permute_rows_inplace(A: np.ndarray, perm: np.ndarray, chunk: int = 1 << 14) -> None:
    """A[:] = A[perm] in place, for ``perm`` a permutation of range(len(A)), with a chunk of rows of extra
    memory (twice, at most) instead of a copy of A. Destination chunks are filled front to back; the rows a
    chunk displaces, which later chunks still need, move into the places its rows came from, and ``loc``
    keeps where each original row now is (every place before the chunk is already final)."""
    n = len(A)
    if perm.shape != (n,) or not np.array_equal(np.bincount(perm, minlength=n), np.ones(n, np.int64)):
        raise ValueError(f"permute_rows_inplace: perm is not a permutation of range({n})")
    owner = np.arange(n)  # the original row now at each place
    loc = np.arange(n)  # the place of each original row
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        want = perm[s:e]
        at = loc[want]  # all >= s
        rows = A[at]
        outside = at[at >= e]
        if len(outside):
            displaced = np.ones(e - s, bool)
            displaced[at[at < e] - s] = False
            held = s + np.nonzero(displaced)[0]  # as many as ``outside``
            A[outside] = A[held]
            owner[outside] = owner[held]
            loc[owner[outside]] = outside
        A[s:e] = rows
        owner[s:e] = want
        loc[want] = np.arange(s, e)


class GlobalMap:
    def __init__(self, voxel_size: float, mode: str = "bidirectional", feature_grid: bool = True,
                 feature_voxels: str = "all", feature_samples: int = 512):
        if mode not in MODES:
            raise ValueError(f"matching.mode {mode!r}: choose one of {MODES}")
        if feature_voxels not in ("all", "instances"):
            raise ValueError(f"fusion.feature_voxels {feature_voxels!r}: choose all or instances")
        self.voxel_size = float(voxel_size)
        self.mode = mode
        self.feature_grid = bool(feature_grid)
        self.feature_voxels = feature_voxels
        self.feature_samples = int(feature_samples)  # voxels per instance read for z (0 = all; matching.py)
        self.D: Optional[int] = None
        self.n = 0
        self.next_id = 0
        self.keys = np.zeros(0, np.int64)
        self.F = np.zeros(0, np.float16)  # (capacity * Dp,), a view of _F_map once it has grown
        self._F_map: Optional[mmap.mmap] = None
        self.C = np.zeros(0, np.float32)
        self.T = np.zeros(0, np.int32)
        self.K = np.zeros(0, np.float32)
        self.sorted_keys = np.zeros(0, np.int64)
        self.sorted_rows = np.zeros(0, np.int64)
        self.inst_sum = np.zeros((0, 0), np.float64)  # feature_grid = False: sum C F per global id
        self.inst_w = np.zeros(0, np.float64)
        self.last_output = None  # the CompletedInstances of the last ``grid(instances="completed")``
        self.released = False  # grid(release=True) freed the feature rows: no more windows

    def __len__(self) -> int:
        return self.n

    @property
    def Dp(self) -> int:
        return padded_dim(self.D) if self.D else 0

    # -- storage ----------------------------------------------------------------------------------------
    def _grow(self, need: int) -> None:
        cap = len(self.keys)
        if need <= cap:
            return
        cap = max(need + need // 2, 2 * cap, 4096)  # headroom: the first windows do not copy the D-wide rows

        def grow(a, size, fill=0):
            # np.zeros maps the headroom lazily; _rows_for pre-faults the feature rows it hands out
            b = np.zeros(size, a.dtype) if fill == 0 else np.full(size, fill, a.dtype)
            b[:len(a)] = a
            return b

        self.keys = grow(self.keys, cap)
        self.C, self.K = grow(self.C, cap), grow(self.K, cap)
        self.T = grow(self.T, cap, -1)
        if self.D:
            self._grow_features(cap * self.Dp)

    def _grow_features(self, size: int) -> None:
        """F to ``size`` float16 numbers, its rows kept. F lives in a private anonymous mmap where the OS has one
        (Linux, macOS): resizing it moves the pages (mremap) instead of copying them, so the map does not hold
        its old and its new rows at once (a copy did: on the 1000-frame apartment that was the run's peak). A
        map that cannot move (another view of F alive, no mremap) is copied into a new one, as numpy would."""
        if self._F_map is not None:
            try:
                self.F = None  # our view would block the resize
                self._F_map.resize(max(size, 1) * 2)
                self.F = np.frombuffer(self._F_map, np.float16)
                return
            except (BufferError, ValueError, OSError, SystemError):
                self.F = np.frombuffer(self._F_map, np.float16)
        old = self.F
        try:
            mm = mmap.mmap(-1, max(size, 1) * 2, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
            F = np.frombuffer(mm, np.float16)
        except (AttributeError, OSError, ValueError):  # no anonymous private maps here
            mm, F = None, np.zeros(max(size, 1), np.float16)
        F[:len(old)] = old
        self._F_map, self.F = mm, F

    def memory_mb(self) -> float:
        """MB the map's n rows hold (the arrays' headroom beyond n is reserved by ``_grow`` but not touched)."""
        per_row = sum(a.itemsize for a in (self.keys, self.C, self.T, self.K, self.sorted_keys, self.sorted_rows))
        return round((self.n * (per_row + self.Dp * self.F.itemsize) + self.inst_sum.nbytes + self.inst_w.nbytes)
                     / 2**20, 1)

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        """Row of each key, -1 where the voxel is not in the map."""
        rows = np.full(len(keys), -1, np.int64)
        if self.n == 0 or len(keys) == 0:
            return rows
        pos = np.minimum(np.searchsorted(self.sorted_keys, keys), self.n - 1)
        hit = self.sorted_keys[pos] == keys
        rows[hit] = self.sorted_rows[pos[hit]]
        return rows

    def _rows_for(self, keys: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """``rows`` (from ``lookup``) with rows appended for the keys not yet in the map."""
        new = np.nonzero(rows < 0)[0]
        if len(new):
            n = self.n
            self._grow(n + len(new))
            rows = rows.copy()
            rows[new] = np.arange(n, n + len(new))
            self.keys[n:n + len(new)] = keys[new]
            if self.D:  # zeros over zeros: touches the fresh pages here, in one thread; page faults taken
                self.F[n * self.Dp:(n + len(new)) * self.Dp] = 0  # inside the kernel's threads measured slower
            self.n = n + len(new)
            at = np.searchsorted(self.sorted_keys, keys[new])  # keys are sorted: one merge, no re-sort
            self.sorted_keys = np.insert(self.sorted_keys, at, keys[new])
            self.sorted_rows = np.insert(self.sorted_rows, at, rows[new])
        return rows

    def _features_at(self, rows: np.ndarray) -> np.ndarray:
        if not self.D:
            return np.zeros((len(rows), 0), np.float16)
        if not self.feature_grid:
            return self._instance_feature_at(self.T[rows]).astype(np.float16)
        return self.F.reshape(-1, self.Dp)[rows, :self.D]

    def _features_in_order_in_place(self, rows: np.ndarray) -> np.ndarray:
        """The map's n feature rows in the order of ``rows`` (a permutation of them), as (n, D), moved within the
        map's own buffer (``permute_rows_inplace``), which the caller then takes over: the end of a run holds
        one copy of the features, where a gather into key order held two (on the 1000-frame apartment, 1 GB
        more at the run's peak)."""
        n, D, Dp = self.n, self.D, self.Dp
        flat = self.F
        A = flat[:n * Dp].reshape(n, Dp)
        permute_rows_inplace(A, rows)
        if Dp != D:  # drop the padding in place: row i's D numbers go to i * D <= i * Dp, front to back
            step = max(1, (1 << 24) // (2 * Dp))
            for s in range(0, n, step):
                e = min(n, s + step)
                flat[s * D:e * D] = A[s:e, :D].ravel()  # a copy of the chunk first: ravel of a strided view
            A = flat[:n * D].reshape(n, D)
        return A

    def _instance_feature_at(self, T: np.ndarray) -> np.ndarray:
        Z = np.zeros((len(T), self.D or 0), np.float32)
        ok = (T >= 0) & (T < len(self.inst_w))
        ok[ok] &= self.inst_w[T[ok]] > 0
        Z[ok] = self.inst_sum[T[ok]] / self.inst_w[T[ok], None]
        return Z

    def region(self, keys: np.ndarray, features: bool = True, rows: Optional[np.ndarray] = None) -> LocalGrid:
        """The part of the global map at these (sorted) voxel keys, as a grid: what a window is matched to.
        ``features = False`` leaves F empty (matching reads it in place through ``instance_sums``); ``rows``
        is ``lookup(keys)`` when the caller has it."""
        rows = self.lookup(keys) if rows is None else rows
        r = rows[rows >= 0]
        C = self.C[r] if self.feature_grid else (self.T[r] >= 0).astype(np.float32)
        F = self._features_at(r) if features else np.zeros((len(r), 0), np.float16)
        return LocalGrid(self.voxel_size, keys[rows >= 0], F, C, self.T[r], self.K[r])

    def _global_features(self, region_rows: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """ids -> z_g: the instance's mean feature over its voxels inside the window's region (the part both
        maps hold), or its one feature when ``feature_grid`` is off."""
        def z(ids: np.ndarray) -> np.ndarray:
            if not self.D:
                return np.zeros((len(ids), 0))
            if not self.feature_grid:
                return unit_rows(self.inst_sum[ids] if len(self.inst_sum) else np.zeros((len(ids), self.D)))
            return unit_rows(instance_sums(self.F, self.Dp, self.C, region_rows, self.T[region_rows], ids,
                                           self.feature_samples)[:, :self.D])
        return z

    # -- one window -------------------------------------------------------------------------------------
    def fuse(self, local: LocalGrid) -> Dict[str, object]:
        """Match ``local`` to the map (eq. 10-11) and fuse it in (eq. 12-15). Returns the window's figures."""
        from onlinepg_ti.kernels.global_fuse import (add_confidence_kernel, fuse_features_kernel,
                                                     update_labels_kernel)

        if self.released:
            raise RuntimeError("GlobalMap.fuse after grid(release=True): the map's features were freed")
        t0 = time.perf_counter()
        D = local.dim
        if D and self.D is None:
            self.D = D
            self.F = np.zeros(len(self.keys) * self.Dp, np.float16)
            self.inst_sum = np.zeros((len(self.inst_w), D), np.float64)
        if D and D != self.D:
            raise ValueError(f"feature dimension changed from {self.D} to {D}")
        found = self.lookup(local.keys)  # one lookup serves the region, the features and the update
        region_rows = found[found >= 0]
        Fp = padded_rows(local.F) if D and local.F is not None else None
        if local.Z is not None:  # z read when the grid was built
            zl = lambda ids: local.Z[np.searchsorted(local.Z_ids, ids)]
        else:
            zl = (lambda ids: unit_rows(instance_sums(Fp, self.Dp, local.C, np.arange(len(local.keys)), local.T,
                                                      ids, self.feature_samples)[:, :D])) if D else None
        match = match_instances(local, self.region(local.keys, features=False, rows=found), self.mode, zl,
                                self._global_features(region_rows), in_glob=found >= 0)
        t1 = time.perf_counter()
        # local id -> global id: its match, else a new instance
        l_ids = np.unique(local.T[local.T >= 0])
        to_global = dict(match.pairs)  # in ``nn`` mode several local instances may share one global id
        new_ids = [int(a) for a in l_ids if int(a) not in to_global]
        for a in new_ids:
            to_global[a] = self.next_id
            self.next_id += 1
        lut = np.full(int(l_ids.max()) + 1 if len(l_ids) else 1, -1, np.int32)
        for a, g in to_global.items():
            lut[a] = g
        T_mapped = np.where(local.T >= 0, lut[np.maximum(local.T, 0)], -1).astype(np.int32)

        rows = self._rows_for(local.keys, found).astype(np.int32)
        # what enters the map: F_l, or the features of the keyframes no earlier window carried (grids.py)
        F_in, C_in = (local.F, local.C) if local.C_fuse is None else (local.F_fuse, local.C_fuse)
        if D and self.feature_grid:
            C_l = C_in if self.feature_voxels == "all" else np.where(local.T >= 0, C_in, 0).astype(np.float32)
            C_l = np.ascontiguousarray(C_l, np.float32)
            Fp_in = Fp if local.C_fuse is None else padded_rows(F_in)
            fuse_features_kernel(rows, block_rows(Fp_in, self.Dp), C_l, block_rows(self.F, self.Dp), self.C)
            add_confidence_kernel(rows, C_l, self.C)
        elif D:  # one feature per instance: sum C F of each local instance into its global instance
            need = self.next_id
            if len(self.inst_w) < need:
                grow = max(need, 2 * len(self.inst_w), 64)
                self.inst_sum = np.vstack([self.inst_sum, np.zeros((grow - len(self.inst_w), D))])
                self.inst_w = np.concatenate([self.inst_w, np.zeros(grow - len(self.inst_w))])
            sums = instance_feature_sums(F_in, C_in, local.T, l_ids)
            g = lut[l_ids]
            np.add.at(self.inst_sum, g, sums)
            np.add.at(self.inst_w, g, np.bincount(np.searchsorted(l_ids, local.T[local.T >= 0]),
                                                  weights=C_in[local.T >= 0], minlength=len(l_ids)))
            self.C[rows] += C_in  # rows are unique
        before = self.T[rows].copy()
        update_labels_kernel(rows, T_mapped, np.ascontiguousarray(local.K, np.float32), self.T, self.K)
        t2 = time.perf_counter()
        changed = (before >= 0) & (self.T[rows] != before)
        return {"matched": len(match.pairs), "new_instances": len(new_ids), "candidates": int(len(match.global_ids)),
                "relabelled_voxels": int(changed.sum()), "global_voxels": self.n,
                "match_s": round(t1 - t0, 4), "update_s": round(t2 - t1, 4), "fuse_s": round(t2 - t0, 4)}

    # -- outputs ----------------------------------------------------------------------------------------
    def grid(self, text, out: Optional[FusionConfig] = None, views=(), visibility=None,
             release: bool = False) -> Grid:
        """The fused grid in key order, with each voxel's class (argmax cosine of F with the vocabulary).

        ``out``: the ``fusion.*`` output settings (None: the paper's layer, ``instances=paper``).
        ``out.instances``: ``paper`` as below, or ``completed`` (``output.py``), which replaces the split and the
        size floor by the completion of the instances over the class map (its steps 5 and 7 read the keyframe
        ``views``, which see a voxel as ``visibility`` says: clustering.visibility).

        The panoptic segments the grid's (T, class) pairs spell out (``out.split_instances``):
          - ``none``: T as fused; an instance whose voxels read as several classes is several segments.
          - ``class``: one class per instance. Its class is the argmax cosine of its mean feature; its voxels
            of another class keep their class but leave the instance (a wall voxel read as "picture" is part
            of neither the wall instance nor a picture instance).
          (Measured and not kept: splitting each (instance, class) part into connected pieces, or giving
          the voxels that leave an instance same-class components of their own; both add more fragments
          than they recover on the realistic rooms, docs/panoptic.md.)
        Then segments with fewer than ``out.min_instance_voxels`` voxels get no instance.

        ``release``: the grid's features are the map's own rows, moved into key order within the map's buffer,
        which the map gives up (the end of a run: one copy of the features, not two; the map takes no more
        windows).
        """
        out = out if out is not None else FusionConfig(instances="paper")
        split, instances, min_instance_voxels = out.split_instances, out.instances, out.min_instance_voxels
        if split not in ("none", "class"):
            raise ValueError(f"fusion.split_instances {split!r}: choose none or class")
        if instances not in INSTANCE_MODES:
            raise ValueError(f"fusion.instances {instances!r}: choose one of {INSTANCE_MODES}")
        r = self.sorted_rows[:self.n]
        keys = self.sorted_keys[:self.n]
        T = self.T[r].astype(np.int64)
        if release and self.D and self.feature_grid:
            F = self._features_in_order_in_place(r)
        else:
            F = self._features_at(r) if self.D else np.zeros((len(r), 0), np.float16)
        if release:
            self.F, self._F_map, self.released = np.zeros(0, np.float16), None, True
        C = self.C[r]
        if self.D and not self.feature_grid:
            C = np.where(T >= 0, C, 0).astype(np.float32)
        F = np.ascontiguousarray(F, np.float16)
        sem = classify_voxels(F, C, text)
        if instances == "completed" and text is not None and self.D:
            from ..labels import is_stuff
            done = complete_instances(keys, sem, T, F, C, text.embeddings, [is_stuff(nm) for nm in text.names],
                                      min_instance_voxels, fragment_ratio=out.fragment_ratio, views=views,
                                      consensus=out.consensus, voxel_size=self.voxel_size,
                                      min_new_voxels=out.min_new_instance_voxels,
                                      split_consensus=out.split_consensus,
                                      inplace=True, visibility=visibility,  # F is this call's copy
                                      cross_consensus=out.cross_consensus, single_class=out.single_class)
            self.last_output = done
            T = done.T
            if done.absorbed:  # step 2 gave the absorbed voxels their instance's feature: they are read again
                F, k = done.F, done.absorbed_rows
                sem[k] = classify_voxels(F[k], C[k], text)
            return Grid(self.voxel_size, unpack_keys(keys).astype(np.int32), F, C, T,
                        np.where(T >= 0, self.K[r], 0).astype(np.float32), sem)
        has = T >= 0
        if split == "class" and text is not None and self.D and has.any():
            ids = np.unique(T[has])
            z = unit_rows(instance_feature_sums(F, C, T, ids))
            cls = np.argmax(z @ text.embeddings.T.astype(np.float64), axis=1)
            own = cls[np.searchsorted(ids, T[has])]
            T[np.nonzero(has)[0][sem[has] != own]] = -1
        if np.any(T >= 0):
            _, inv, counts = np.unique(T[T >= 0], return_inverse=True, return_counts=True)
            small = np.nonzero(T >= 0)[0][counts[inv] < min_instance_voxels]
            T[small] = -1
        T = T.astype(np.int32)
        return Grid(self.voxel_size, unpack_keys(keys).astype(np.int32), F, C, T,
                    np.where(T >= 0, self.K[r], 0).astype(np.float32), sem)

    # -- checkpoints --------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        n = self.n
        return {"keys": self.keys[:n].copy(), "F": self.F[:n * self.Dp].copy(), "C": self.C[:n].copy(),
                "T": self.T[:n].copy(), "K": self.K[:n].copy(), "inst_sum": self.inst_sum.copy(),
                "inst_w": self.inst_w.copy(),
                "ints": np.array([-1 if self.D is None else self.D, self.next_id], np.int64)}

    def __getstate__(self) -> dict:
        """Pickling copies the feature rows out of the mmap (which cannot be pickled) into a plain array."""
        d = self.__dict__.copy()
        d["F"], d["_F_map"] = np.array(self.F), None
        return d

    def load_state(self, d: dict) -> None:
        D, self.next_id = (int(x) for x in d["ints"])
        self.D = None if D < 0 else D
        self.n = len(d["keys"])
        self.keys, self.C, self.T, self.K = (np.array(d[k]) for k in ("keys", "C", "T", "K"))
        self.F, self._F_map = np.array(d["F"]), None
        self.inst_sum, self.inst_w = np.array(d["inst_sum"]), np.array(d["inst_w"])
        order = np.argsort(self.keys, kind="stable")
        self.sorted_keys, self.sorted_rows = self.keys[order], order
