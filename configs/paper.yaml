# The paper's method exactly as written (OnlinePG §3): its output instances (eq. 12-15, one class per instance
# by dropping the voxels of another class), instead of the default completion over the class map
# (panoptic/output.py, docs/panoptic.md), and eq. 12 fusing each window's F_l, so the keyframes two windows
# share count twice. And the mapping at the input's full resolution, as the paper optimises (the default's
# render_scale auto halves it on a CPU).
mapping:
  render_scale: 1.0
fusion:
  instances: paper
  feature_keyframes: window
