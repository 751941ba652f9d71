# Quick look: fewer frames, every second pixel. Not the paper's settings.
input:
  stride: 2
grid:
  pixel_stride: 2
mapping:
  iterations: 10
  history_keyframes: 2
