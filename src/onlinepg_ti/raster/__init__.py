"""The Gaussian splat rasterizer: camera, Gaussian parameters and the render / backward passes over the Taichi
kernels (``kernels/``). A low layer: it imports only the kernels, their constants and the errors, and the
mapping, the renders, the queries and the readers build on it."""
