"""OnlinePG's panoptic stages: 3D segments, window clustering, local grids (and next, matching and fusion)."""
