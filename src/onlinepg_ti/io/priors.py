"""2D priors reader (docs/data.md): instance masks, language features, confidences, text embeddings.

Everything is validated where it is read, so a bad file is reported by name with what is wrong, instead
of surfacing as a shape error deep inside the fusion. Features keep their own resolution (LSeg features
are usually 1/2 or 1/4 of the image); callers look them up per pixel with :meth:`Priors.pixel_lookup`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from ..errors import DataError

ASPECT_TOLERANCE = 0.02  # relative: a mask or feature map must cover the same field of view as the image


@dataclass
class Priors:
    """One keyframe's priors, at their own resolutions."""

    stem: str
    masks: Optional[np.ndarray]  # int32 (H, W) at depth resolution, 0 = none
    features: Optional[np.ndarray]  # float32 (h, w, D) dense, or None
    confidence: Optional[np.ndarray]  # float32 (h, w) or None (= 1)
    mask_features: Optional[Tuple[np.ndarray, np.ndarray]] = None  # (ids (M,), feats (M, D)) per-mask style

    @property
    def dim(self) -> Optional[int]:
        if self.features is not None:
            return int(self.features.shape[2])
        if self.mask_features is not None:
            return int(self.mask_features[1].shape[1])
        return None

    def pixel_lookup(self, v: np.ndarray, u: np.ndarray, height: int, width: int):
        """Features and confidences of depth-image pixels (v, u); rows with no feature get weight 0.

        Dense maps are sampled at the nearest feature cell; per-mask features are expanded through the
        mask of each pixel. Returns ``(feat (N, D) float32, conf (N,) float32, cell (N,) int64)``, where
        ``cell`` identifies the source feature (so equal cells can be pooled before any D-wide work).
        """
        if self.features is not None:
            fh, fw, _ = self.features.shape
            fv = np.minimum((v.astype(np.int64) * fh) // height, fh - 1)
            fu = np.minimum((u.astype(np.int64) * fw) // width, fw - 1)
            cell = fv * fw + fu
            conf = np.ones(len(v), np.float32)
            if self.confidence is not None:
                ch, cw = self.confidence.shape
                cv_ = np.minimum((v.astype(np.int64) * ch) // height, ch - 1)
                cu_ = np.minimum((u.astype(np.int64) * cw) // width, cw - 1)
                conf = self.confidence[cv_, cu_].astype(np.float32)
            return self.features.reshape(fh * fw, -1), conf, cell
        if self.mask_features is not None and self.masks is not None:
            ids, feats = self.mask_features
            order = np.argsort(ids)
            sorted_ids = ids[order]
            mids = self.masks[v, u]
            pos = np.minimum(np.searchsorted(sorted_ids, mids), len(ids) - 1)
            found = (sorted_ids[pos] == mids) & (mids != 0) if len(ids) else np.zeros(len(mids), bool)
            cell = np.where(found, order[pos] if len(ids) else 0, 0).astype(np.int64)
            conf = found.astype(np.float32)
            if self.confidence is not None:
                ch, cw = self.confidence.shape
                conf = conf * self.confidence[np.minimum((v.astype(np.int64) * ch) // height, ch - 1),
                                              np.minimum((u.astype(np.int64) * cw) // width, cw - 1)]
            return feats, conf, cell
        raise DataError(None, f"keyframe {self.stem}: no features to look up")


def _check_aspect(path: Path, shape, height: int, width: int, what: str) -> None:
    h, w = shape[:2]
    if h <= 0 or w <= 0:
        raise DataError(path, f"{what} is empty: shape {tuple(shape)}")
    if abs((w / h) / (width / height) - 1.0) > ASPECT_TOLERANCE:
        raise DataError(path, f"{what} of {w}x{h} does not cover the {width}x{height} image "
                              "(different aspect ratio)")


def _load_npy(path: Path) -> np.ndarray:
    try:
        a = np.load(path, allow_pickle=False)
    except Exception as exc:  # numpy raises ValueError, OSError, EOFError, SyntaxError... for a garbled file
        raise DataError(path, f"could not read .npy (truncated or not a numpy file: {type(exc).__name__}: "
                              f"{str(exc)[:200]})") from None
    if not isinstance(a, np.ndarray):
        raise DataError(path, "is an .npz archive, expected one .npy array")
    return a


def _load_npz(path: Path, names) -> tuple:
    """The arrays ``names`` of an .npz; errors (missing array, garbled archive) name the file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return tuple(z[n] for n in names)
    except KeyError as exc:
        raise DataError(path, f"needs arrays {', '.join(names)} ({exc})") from None
    except Exception as exc:  # a garbled zip raises BadZipFile, ValueError, OSError, EOFError, zlib.error...
        raise DataError(path, f"could not read .npz ({type(exc).__name__}: {str(exc)[:200]})") from None


def _require_kind(path: Path, a: np.ndarray, kinds: str, what: str) -> None:
    if a.dtype.kind not in kinds:
        need = {"f": "float16 or float32", "iu": "an integer type"}.get(kinds, kinds)
        raise DataError(path, f"{what} must be {need}, got {a.dtype}")


class PriorsReader:
    """Reads ``<priors>/masks``, ``features``, ``confidence`` and ``text_embeddings.npz`` by frame stem."""

    def __init__(self, root: os.PathLike | str):
        self.root = Path(root)
        self.dim: Optional[int] = None  # fixed by the first features read; must not change
        self._dim_source: Optional[Path] = None

    @property
    def exists(self) -> bool:
        return (self.root / "masks").is_dir() or (self.root / "features").is_dir()

    def has(self, stem: str) -> bool:
        return (self.root / "masks" / f"{stem}.png").exists() or self._feature_path(stem) is not None

    def available_stems(self) -> set:
        stems = set()
        for sub, pattern in (("masks", "*.png"), ("features", "*.np[yz]")):
            d = self.root / sub
            if d.is_dir():
                stems |= {p.stem for p in d.glob(pattern)}
        return stems

    def _feature_path(self, stem: str) -> Optional[Path]:
        for ext in (".npy", ".npz"):
            p = self.root / "features" / f"{stem}{ext}"
            if p.exists():
                return p
        return None

    def read_masks(self, stem: str, height: int, width: int) -> Optional[np.ndarray]:
        import cv2

        path = self.root / "masks" / f"{stem}.png"
        if not path.exists():
            return None
        m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
        if m is None:
            raise DataError(path, "mask image could not be decoded (truncated or not a PNG)")
        if m.ndim != 2:
            raise DataError(path, f"mask must be a single-channel uint16/uint8 id image, got shape {m.shape}")
        if m.dtype not in (np.uint8, np.uint16):
            raise DataError(path, f"mask must be uint16 or uint8, got {m.dtype}")
        _check_aspect(path, m.shape, height, width, "mask")
        if m.shape != (height, width):
            m = cv2.resize(m, (width, height), interpolation=cv2.INTER_NEAREST)
        return m.astype(np.int32)

    def _check_dim(self, path: Path, dim: int) -> None:
        if self.dim is None:
            self.dim, self._dim_source = dim, path
        elif dim != self.dim:
            raise DataError(path, f"feature dimension {dim} differs from {self.dim} in {self._dim_source}")

    def read(self, stem: str, height: int, width: int) -> Optional[Priors]:
        """Priors of one frame, or None if it has none. Raises DataError for a malformed file."""
        masks = self.read_masks(stem, height, width)
        fpath = self._feature_path(stem)
        if masks is None and fpath is None:
            return None
        features = mask_features = None
        if fpath is not None and fpath.suffix == ".npy":
            f = _load_npy(fpath)
            if f.ndim != 3:
                raise DataError(fpath, f"dense features must have shape (h, w, D), got {f.shape}")
            _require_kind(fpath, f, "f", "features")
            _check_aspect(fpath, f.shape, height, width, "feature map")
            f = f.astype(np.float32)
            if not np.all(np.isfinite(f)):
                raise DataError(fpath, f"features contain {int((~np.isfinite(f)).sum())} NaN/Inf values")
            self._check_dim(fpath, f.shape[2])
            features = f
        elif fpath is not None:
            ids, feats = _load_npz(fpath, ("mask_ids", "mask_features"))
            _require_kind(fpath, ids, "iu", "mask_ids")
            _require_kind(fpath, feats, "f", "mask_features")
            if ids.ndim != 1 or feats.ndim != 2 or len(ids) != len(feats):
                raise DataError(fpath, f"mask_ids (M,) and mask_features (M, D) disagree: {ids.shape} vs {feats.shape}")
            feats = feats.astype(np.float32)
            if not np.all(np.isfinite(feats)):
                raise DataError(fpath, "mask_features contain NaN/Inf values")
            if masks is None:
                raise DataError(fpath, "per-mask features need the frame's mask in masks/")
            self._check_dim(fpath, feats.shape[1])
            mask_features = (ids.astype(np.int64), feats)
        conf = None
        cpath = self.root / "confidence" / f"{stem}.npy"
        if cpath.exists():
            c = _load_npy(cpath)
            _require_kind(cpath, c, "f", "confidence")
            if c.ndim != 2:
                raise DataError(cpath, f"confidence must have shape (h, w), got {c.shape}")
            _check_aspect(cpath, c.shape, height, width, "confidence map")
            c = c.astype(np.float32)
            if not np.all(np.isfinite(c)) or c.min() < 0 or c.max() > 1:
                raise DataError(cpath, "confidence must be finite and within [0, 1]")
            conf = c
        return Priors(stem=stem, masks=masks, features=features, confidence=conf, mask_features=mask_features)


@dataclass
class TextEmbeddings:
    names: list
    embeddings: np.ndarray  # float32 (N, D), rows L2-normalised

    def index(self, name: str) -> Optional[int]:
        from ..labels import canonical_name

        key = canonical_name(name)
        for i, n in enumerate(self.names):
            if canonical_name(n) == key:
                return i
        return None


def read_text_embeddings(path: os.PathLike | str) -> TextEmbeddings:
    """Read ``text_embeddings.npz`` (``names (N,)``, ``embeddings (N, D)``); rows are L2-normalised."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "text embeddings not found")
    names, emb = _load_npz(path, ("names", "embeddings"))
    if names.ndim != 1 or names.dtype.kind not in "US":
        raise DataError(path, f"names must be a 1-D array of strings, got {names.dtype} {names.shape}")
    _require_kind(path, emb, "f", "embeddings")
    names, emb = [str(n) for n in names], emb.astype(np.float32)
    if emb.ndim != 2 or emb.shape[0] != len(names):
        raise DataError(path, f"embeddings must be (N, D) with N = len(names) = {len(names)}, got {emb.shape}")
    if not np.all(np.isfinite(emb)):
        raise DataError(path, "embeddings contain NaN/Inf")
    norm = np.linalg.norm(emb, axis=1, keepdims=True)
    if np.any(norm == 0):
        raise DataError(path, "an embedding row is all zeros")
    return TextEmbeddings(names=names, embeddings=emb / norm)
