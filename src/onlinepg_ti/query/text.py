"""Text -> embedding: the run's vocabulary first, then a pluggable text encoder.

``--text-encoder`` takes one of
  - ``open_clip:MODEL:WEIGHTS`` (e.g. ``open_clip:ViT-B-32:/models/clip.bin``): an open_clip model loaded
    from a local weights file (``pip install 'onlinepg-ti[clip]'``; nothing is downloaded). It must be the
    text tower of the model that made the run's language features, or the cosines mean nothing.
  - ``MODULE:FACTORY``: ``FACTORY()`` from an importable module returns an object with
    ``encode(texts: list[str]) -> (N, D) array``: any other model, wrapped by the user.
"""
from __future__ import annotations

import importlib
from typing import List, Optional, Protocol

import numpy as np

from ..errors import DataError, OnlinePGError
from ..io.priors import TextEmbeddings


class TextEncoder(Protocol):
    def encode(self, texts: List[str]) -> np.ndarray: ...


class OpenClipEncoder:
    def __init__(self, model: str, weights: str):
        try:
            import open_clip
            import torch
        except ImportError:
            raise OnlinePGError("--text-encoder open_clip:... needs open_clip and torch: "
                                "pip install 'onlinepg-ti[clip]'") from None
        self._torch = torch
        self.model, _, _ = open_clip.create_model_and_transforms(model, pretrained=weights)
        self.model.eval()
        self.tokenizer = open_clip.get_tokenizer(model)

    def encode(self, texts: List[str]) -> np.ndarray:
        with self._torch.no_grad():
            return self.model.encode_text(self.tokenizer(texts)).float().cpu().numpy()


def load_text_encoder(spec: str) -> TextEncoder:
    """An encoder from a ``--text-encoder`` spec (module docstring)."""
    if spec.startswith("open_clip:"):
        parts = spec.split(":", 2)
        if len(parts) != 3 or not parts[1] or not parts[2]:
            raise OnlinePGError(f"--text-encoder {spec!r}: expected open_clip:MODEL:WEIGHTS_PATH")
        from pathlib import Path

        if not Path(parts[2]).exists():
            raise DataError(parts[2], "text encoder weights not found (nothing is downloaded)")
        return OpenClipEncoder(parts[1], parts[2])
    module, _, attr = spec.partition(":")
    if not module or not attr:
        raise OnlinePGError(f"--text-encoder {spec!r}: expected open_clip:MODEL:WEIGHTS or MODULE:FACTORY")
    try:
        factory = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise OnlinePGError(f"--text-encoder {spec!r}: cannot load {module}.{attr} ({exc})") from None
    enc = factory()
    if not hasattr(enc, "encode"):
        raise OnlinePGError(f"--text-encoder {spec!r}: {module}.{attr}() has no encode(texts) method")
    return enc


def query_embedding(text: str, vocab: TextEmbeddings, source: str,
                    encoder: Optional[TextEncoder] = None) -> np.ndarray:
    """Unit embedding of ``text``: its row of the vocabulary when it is a word of it, else the encoder's."""
    row = vocab.index(text)
    if row is not None:
        return vocab.embeddings[row].astype(np.float64)
    if encoder is None:
        shown = ", ".join(vocab.names[:12]) + (" ..." if len(vocab.names) > 12 else "")
        raise DataError(source, f"{text!r} is not in the run's vocabulary ({shown}); pass --text-encoder "
                                "(open_clip:MODEL:WEIGHTS or MODULE:FACTORY) to encode new text")
    e = np.asarray(encoder.encode([text]), np.float64).reshape(-1)
    if e.shape[0] != vocab.embeddings.shape[1]:
        raise OnlinePGError(f"the text encoder gives {e.shape[0]}-d embeddings, the run's features are "
                            f"{vocab.embeddings.shape[1]}-d: it is not the model that made them")
    n = np.linalg.norm(e)
    if not np.isfinite(n) or n == 0:
        raise OnlinePGError(f"the text encoder returned an unusable embedding for {text!r}")
    return e / n
