"""Benchmarks behind ``onlinepg-ti bench``: each times the library's own code paths, beside the numpy reference
where one exists, in one process or (``run``) in fresh processes alternated.

- ``raster``: the rasterizer's forward and backward (``bench raster``);
- ``panoptic``: a window's clustering and local grids, and the fusion (``bench cluster``, ``bench fuse``);
- ``keyframe``: one keyframe's insertion and optimisation at probes through a stream (``bench keyframe``);
- ``run``: whole ``onlinepg-ti run`` s, the defaults and other settings in turn (``bench run``);
- ``scene``: the benchmark room's Gaussians for the rasterizer's cases; ``timing``: medians, alternated.
"""
