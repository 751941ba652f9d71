"""``onlinepg-ti render``: a saved run's Gaussian map seen from frames of the sequence it mapped."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np

from .config import load_run_config
from .errors import DataError


def write_render_pngs(out_dir: Path, stem: str, color: np.ndarray, depth: np.ndarray, alpha: np.ndarray) -> List[str]:
    """RGB (8-bit), depth (16-bit millimetres, as ScanNet stores it) and silhouette (8-bit) PNGs, atomically."""
    import cv2

    from .io.atomic import atomic_path

    files = []
    images = {
        "rgb": cv2.cvtColor((np.clip(color, 0, 1) * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR),
        "depth": np.clip(depth * 1000.0 + 0.5, 0, 65535).astype(np.uint16),
        "silhouette": (np.clip(alpha, 0, 1) * 255 + 0.5).astype(np.uint8),
    }
    for kind, img in images.items():
        path = out_dir / f"{stem}_{kind}.png"
        ok, buf = cv2.imencode(".png", img)
        if not ok:
            raise DataError(path, "could not be encoded as PNG")
        with atomic_path(path) as tmp:
            tmp.write_bytes(buf.tobytes())
        files.append(str(path))
    return files


def render_frames(run_dir: str, frames: Sequence[int], dataset: Optional[str] = None,
                  out: Optional[str] = None) -> List[dict]:
    """Render ``RUN/map.ply`` at the given frame indices of the run's (strided) sequence; returns one row each."""
    from .io.detect import open_sequence
    from .io.gaussian_ply import read_gaussian_ply
    from .mapping.quality import view_quality
    from .mapping.rasterizer import Camera, RasterConfig, Rasterizer, rendered_depth

    run = Path(run_dir)
    for name in ("config.yaml", "map.ply"):
        if not (run / name).exists():
            raise DataError(run / name, "not found: is this a run folder of a run with mapping enabled?")
    cfg, extra = load_run_config(run / "config.yaml")
    data = dataset or extra.get("dataset")
    if not data:
        raise DataError(run / "config.yaml", "records no dataset; pass --dataset")
    seq = open_sequence(data, cfg.input.format, cfg.input.stride, cfg.input.max_frames, cfg.input.intrinsics)
    g = read_gaussian_ply(run / "map.ply")
    r = Rasterizer(RasterConfig.from_settings(cfg.raster))
    out_dir = Path(out) if out else run / "renders"
    rows = []
    for i in frames:
        if not 0 <= i < len(seq):
            raise DataError(Path(data), f"frame {i} out of range: the sequence has {len(seq)} frames "
                                        f"(stride {cfg.input.stride}, max_frames {cfg.input.max_frames})")
        f = seq.load(i)
        m = cfg.mapping  # the depth the run's map outputs
        o = r.render(g, Camera.from_intrinsics(f.pose, f.intrinsics), median=True,
                     surface=(m.depth_surface_band, m.depth_surface_band_rel))
        files = write_render_pngs(out_dir, f.stem, o.color, rendered_depth(o, m.depth_eval, m.depth_alpha_floor),
                                  o.alpha)
        q = view_quality(o, f.rgb, f.depth, depth_read=m.depth_eval, alpha_floor=m.depth_alpha_floor)
        rows.append({"frame": i, "stem": f.stem, **q, "files": files})
    return rows
