"""Small numpy oracles: the reference voxel fusion (baseline and test oracle for the grid kernels)."""
