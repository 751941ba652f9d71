"""3D panoptic evaluation on ground-truth points (docs/data.md): mIoU, mAcc, PRQ(T), PRQ(S)."""
