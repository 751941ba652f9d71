"""3D panoptic evaluation on ground-truth points (DATA.md §5): mIoU, mAcc, PRQ(T), PRQ(S)."""
