"""What holds a run's memory: the bytes of the numpy arrays an object reaches (timings.json's ``memory_mb``)."""
from __future__ import annotations

import dataclasses

import numpy as np

MB = 1024.0 * 1024.0


def array_bytes(obj, _seen=None, _depth: int = 0) -> int:
    """Bytes of the numpy arrays reachable from ``obj`` through dataclass fields, attributes, dicts, lists and
    tuples, each buffer counted once (a view counts its base array: what it keeps alive)."""
    seen = set() if _seen is None else _seen
    if _depth > 8 or id(obj) in seen:
        return 0
    if isinstance(obj, np.ndarray):
        root = obj
        while isinstance(root.base, np.ndarray):
            root = root.base
        if id(root) in seen:
            return 0
        seen.add(id(root))
        return int(root.nbytes)
    if isinstance(obj, (str, bytes, int, float, bool)) or obj is None:
        return 0
    seen.add(id(obj))
    if isinstance(obj, dict):
        items = obj.values()
    elif isinstance(obj, (list, tuple, set)):
        items = obj
    elif dataclasses.is_dataclass(obj):
        items = [getattr(obj, f.name) for f in dataclasses.fields(obj)]
    elif hasattr(obj, "__dict__"):
        items = vars(obj).values()
    else:
        return 0
    return sum(array_bytes(v, seen, _depth + 1) for v in items)


def array_mb(obj) -> float:
    return round(array_bytes(obj) / MB, 1)
