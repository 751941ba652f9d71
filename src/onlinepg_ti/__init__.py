"""onlinepg-ti: Taichi-accelerated OnlinePG (online open-vocabulary panoptic mapping with 3D Gaussian Splatting).

Pipeline, in the order of the package tree: io (readers) -> synth (benchmark) -> reference (numpy fusion
baseline) -> eval (mIoU, mAcc, PRQ). Taichi kernels live in ``onlinepg_ti.kernels``.
"""
__version__ = "0.1.0"
