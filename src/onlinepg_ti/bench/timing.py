"""Timing of benchmarked calls: medians, and several calls timed in turn so the machine's drift hits each alike."""
from __future__ import annotations

import time
from typing import Callable, List, Sequence

import numpy as np


def interleaved_ms(fns: Sequence[Callable[[], object]], repeat: int) -> List[float]:
    """Median milliseconds of each of ``fns``, timed in turn within each of ``repeat`` rounds (after one warm-up
    round), so a drift of the machine's speed during the benchmark hits every one of them alike."""
    for fn in fns:
        fn()  # warm-up / compile
    ts: List[List[float]] = [[] for _ in fns]
    for _ in range(repeat):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t0)
    return [1000.0 * float(np.median(t)) for t in ts]


def median_ms(fn: Callable[[], object], repeat: int) -> float:
    return interleaved_ms([fn], repeat)[0]
