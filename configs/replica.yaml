# Replica (NICE-SLAM export, depth/6553.5). The paper evaluates at 640x360; other furniture and ceiling included.
input:
  format: replica
grid:
  max_depth: 8.0
