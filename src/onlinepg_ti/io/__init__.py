"""Readers (RGB-D layouts, priors, ground truth) behind one Frame record, and atomic output writers."""
from .frame import Frame, Intrinsics
from .detect import open_sequence, detect_format

__all__ = ["Frame", "Intrinsics", "open_sequence", "detect_format"]
