# ScanNetV2 (640x480 depth, depth/1000). Evaluate the 19 classes: otherfurniture is left out of the means.
input:
  format: scannet
eval:
  exclude_classes: [otherfurniture]
