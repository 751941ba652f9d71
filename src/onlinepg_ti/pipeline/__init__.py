"""``onlinepg-ti run``: stream -> keyframes -> 3DGS mapping -> fusion -> outputs (the README's outputs).

Per keyframe (every ``mapping.keyframe_every``-th frame of the strided stream, as in the paper): stage #1
reads it, inserts Gaussians (``mapping.mapper``) and lifts its masks to 3D segments, stage #2 optimises the
map; each time the sliding window moves, stage #3 clusters it into a local map (``panoptic.local_map``) and
stage #4 matches and fuses that into the global map (``panoptic.global_map``). ``fusion.method = reference``
replaces #3-#4 by the numpy baseline (every keyframe fused per voxel, no masks); it is also what a run
without priors uses, for the geometry.
Only keyframes are read (and, with ``mapping.insert.every`` > 0, the frames of ``gap_frames``, which insert
Gaussians in stage #1 too), so FPS counts all frames of the stream over the wall time (VLM time excluded).

``checkpoint_every = N`` writes the whole state to ``checkpoint.npz`` (atomically) every N keyframes;
``resume=True`` continues from it and ends with the same map as an uninterrupted run (the history draws are
seeded per keyframe and the CPU kernels are deterministic). The checkpoint is removed when the run ends.

The package: ``session.py`` (``run``: the keyframe loop over a ``Session``), ``stages.py`` (the readers, the
mapper and the global map as stages), ``records.py`` (stage seconds, per-keyframe records, the run's log),
``checkpoint.py``, ``outputs.py`` (files, timings, evaluation) and ``quality.py``.
"""
from .quality import gap_frames, held_out_frame, map_quality
from .records import STAGES, KeyframeRecord, RunResult, peak_rss_mb
from .session import Session, run

__all__ = ["KeyframeRecord", "RunResult", "STAGES", "Session", "gap_frames", "held_out_frame", "map_quality",
           "peak_rss_mb", "run"]
