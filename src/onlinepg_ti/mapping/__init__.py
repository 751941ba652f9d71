"""3D Gaussian mapping: the rasterizer wrapper (render / backward), Gaussian storage, Adam."""
