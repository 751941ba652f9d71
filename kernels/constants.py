"""Constants the kernels share with the Python that drives them and with the numpy oracles. Imports nothing.

Rasterizer: the published ones (graphdeco / gsplat): eps2d 0.3, alpha in [1/255, 0.99], stop when the
transmittance would drop below 1e-4, 16x16 tiles, x/z and y/z clamped to 1.3 tan(fov/2) inside the Jacobian.
"""

EPS2D = 0.3
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
TILE = 16
# The kernels keep their per-tile lists at BIN x BIN pixels (a sub-tile of TILE), holding a Gaussian only
# where its exact alpha >= 1/255 box meets the bin: the same pixels composite the same Gaussians as with
# 16x16 lists, but each pixel walks a shorter list.
BIN = 8
FOV_CLAMP = 1.3
LAMBDA_FLOOR = 0.1
# The median depth of a pixel is the depth of the Gaussian whose compositing takes its transmittance from
# above MEDIAN_T to MEDIAN_T or below (the surface the pixel "stops on", as 2DGS and RaDe-GS read depth).
MEDIAN_T = 0.5
# What depth a Gaussian contributes at a pixel (RasterConfig.splat_depth): "centre", its centre's camera z at
# every pixel it covers (graphdeco, SplaTAM), or "affine", z + g . (pixel - mean2d) with g its depth slope
# (``depth_slope``), so a splat lying on a tilted surface reads that surface's depth across its footprint.
SPLAT_DEPTHS = ("centre", "affine")
# The surface depth of a pixel (``surface_depth_band``): the weighted mean depth of the Gaussians it composites
# within max(SURFACE_BAND, SURFACE_BAND_REL x the median depth) of its median depth, the surface the median
# found (the defaults of mapping.depth.surface_band and _rel; the same numbers as the depth cull's margin).
SURFACE_BAND = 0.10
SURFACE_BAND_REL = 0.05
# Which bins list a Gaussian (RasterConfig.bin_cull): "box", every bin its alpha >= 1/255 box meets, or
# "ellipse", only those the ellipse d^T Q d <= -2 log(1/(255 sigma)) itself can reach (``bins_meeting_ellipse``).
# The ellipse test keeps a bin while its least d^T Q d is within the limit widened by BIN_CULL_MARGIN (relative
# and absolute), so float32 rounding in the kernels can only keep a bin more, never drop one a pixel needs.
BIN_CULLS = ("box", "ellipse")
BIN_CULL_MARGIN = 1e-2

# Synthetic renderer's shading (kernels/shade.py and its oracle synth.render.shade): the uint32 value-noise
# hash and the light direction (normalised where it is used).
HASH_X, HASH_Y, HASH_Z, HASH_SEED = 73856093, 19349663, 83492791, 1640531527
HASH_MUL1, HASH_ADD, HASH_MUL2 = 1103515245, 12345, 1274126177
LIGHT = (0.35, 0.25, 0.9)
