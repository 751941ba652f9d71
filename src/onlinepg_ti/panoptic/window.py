"""The sliding window over keyframes (paper §3.2, supplement Fig. "Illustration of Sliding Window").

The window holds the last ``size`` (12) keyframe observations and moves every ``step`` (7) keyframes: after
keyframes 7, 14, 21, ... a local map is built from the (up to) 12 latest keyframes, so consecutive windows
share ``size - step`` keyframes. When the stream ends, a last window covers the keyframes added since the
previous move, if any. Older observations are dropped, so memory stays bounded by ``size`` keyframes.
"""
from __future__ import annotations

from collections import deque
from typing import Deque, List, Optional

from .segments import KeyframeObservation


class SlidingWindow:
    def __init__(self, size: int = 12, step: int = 7):
        if size < 1 or step < 1:
            raise ValueError("window size and step must be >= 1")
        self.size, self.step = size, step
        self.items: Deque[KeyframeObservation] = deque(maxlen=size)
        self.added = 0  # keyframes pushed so far
        self.since_move = 0

    def push(self, obs: KeyframeObservation) -> Optional[List[KeyframeObservation]]:
        """Add a keyframe; returns the window's keyframes when the window moves now, else None."""
        self.items.append(obs)
        self.added += 1
        self.since_move += 1
        if self.since_move >= self.step:
            self.since_move = 0
            return list(self.items)
        return None

    def flush(self) -> Optional[List[KeyframeObservation]]:
        """At the end of the stream: the last window if keyframes were added since the last move."""
        if self.since_move == 0 or not self.items:
            return None
        self.since_move = 0
        return list(self.items)
