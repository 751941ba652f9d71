"""onlinepg-ti: Taichi-accelerated OnlinePG (online open-vocabulary panoptic mapping with 3D Gaussian Splatting).

Layers, lowest first (README, "Layout of the code"; tests/test_layers.py): kernels (``onlinepg_ti.kernels``)
-> raster -> io (readers) -> config -> synth (benchmark) -> mapping -> panoptic -> render -> query -> eval ->
pipeline; ``reference`` holds the numpy oracles for the tests and benchmarks.
"""
__version__ = "0.1.0"
