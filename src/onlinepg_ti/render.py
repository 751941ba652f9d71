"""``onlinepg-ti render``: a saved run's Gaussian map seen from frames of the sequence it mapped, or from a
pose in a file; with ``--panoptic`` also its semantic and instance images.

The panoptic images go through the rasterizer's feature path: every Gaussian carries the class and the
instance of the voxel its centre lies in (``gaussian_labels``, written with the map as ``map_tags.npz``), the
one-hot codes of those labels are composited like colour, and a pixel takes the label of largest weight
where the labels it composites hold at least half of it (else none: a pixel of unlabelled Gaussians).
"""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np

from .config import load_run_config
from .errors import DataError

LABEL_CHANNELS = 32  # one-hot channels composited per render; more labels render in several passes
NO_LABEL = (24, 24, 24)  # colour of a pixel no labelled Gaussian holds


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
                  out: Optional[str] = None, panoptic: bool = False, poses: Sequence[str] = ()) -> List[dict]:
    """Render ``RUN/map.ply`` at the given frame indices of the run's (strided) sequence, and at the poses in
    ``poses`` (4x4 camera-to-world text files; the sequence's camera); returns one row each. ``panoptic``:
    also the semantic and instance images."""
    from .io.detect import open_sequence
    from .io.gaussian_ply import read_gaussian_ply
    from .mapping.quality import view_quality
    from .raster.rasterizer import Camera, RasterConfig, Rasterizer, rendered_depth

    run = Path(run_dir)
    need = ("config.yaml", "map.ply") + (("grid.npz", "text_embeddings.npz") if panoptic else ())
    for name in need:
        if not (run / name).exists():
            raise DataError(run / name, "not found: is this a run folder of a run with mapping enabled?")
    cfg, extra = load_run_config(run / "config.yaml")
    data = dataset or extra.get("dataset")
    if not data:
        raise DataError(run / "config.yaml", "records no dataset; pass --dataset")
    seq = open_sequence(data, cfg.input.format, cfg.input.stride, cfg.input.max_frames, cfg.input.intrinsics)
    for i in frames:
        if not 0 <= i < len(seq):
            raise DataError(Path(data), f"frame {i} out of range: the sequence has {len(seq)} frames "
                                        f"(stride {cfg.input.stride}, max_frames {cfg.input.max_frames})")
    views = [(i, None) for i in frames] + [(None, read_pose_file(p)) for p in poses]
    g = read_gaussian_ply(run / "map.ply")
    labels = run_gaussian_labels(run, g) if panoptic else None
    r = Rasterizer(RasterConfig.from_settings(cfg.raster))
    out_dir = Path(out) if out else run / "renders"
    m = cfg.mapping  # the depth the run's map outputs
    rows = []
    for (i, pose), src in zip(views, [None] * len(frames) + list(poses)):
        f = seq.load(i if i is not None else 0)
        stem = f.stem if i is not None else f"pose_{Path(src).stem}"
        cam = Camera.from_intrinsics(f.pose if pose is None else pose, f.intrinsics)
        o = r.render(g, cam, median=True, surface=(m.depth.surface_band, m.depth.surface_band_rel))
        files = write_render_pngs(out_dir, stem, o.color, rendered_depth(o, m.depth.eval, m.depth.alpha_floor),
                                  o.alpha)
        row = {"frame": i, "stem": stem}
        if pose is None:
            row.update(view_quality(o, f.rgb, f.depth, depth_read=m.depth.eval, alpha_floor=m.depth.alpha_floor))
        else:
            row["pose"] = str(src)
        if labels is not None:
            pano = panoptic_images(r, g, cam, *labels, out_dir, stem)
            files += pano["files"]
            row["labelled_share"] = round(float(np.mean(pano["instance"] >= 0)), 4)
        rows.append({**row, "files": files})
    return rows


def voxel_lookup(grid: dict, points: np.ndarray, reach: int = 0) -> np.ndarray:
    """Row of ``grid`` whose voxel holds each point, -1 where none does; with ``reach`` = 1, a point in no
    voxel takes a voxel of its 26-neighbourhood (the first in a fixed order)."""
    from .panoptic.voxels import pack_keys

    keys = pack_keys(grid["coords"])
    order = np.argsort(keys)
    sk = keys[order]
    cell = np.floor(points / float(grid["voxel_size"])).astype(np.int64)
    rows = np.full(len(points), -1, np.int64)
    offsets = [(0, 0, 0)] + ([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
                              if (dx, dy, dz) != (0, 0, 0)] if reach else [])
    for off in offsets:
        todo = rows < 0
        if not todo.any() or not len(sk):
            break
        q = pack_keys(cell[todo] + np.array(off))
        pos = np.minimum(np.searchsorted(sk, q), len(sk) - 1)
        hit = sk[pos] == q
        rows[np.nonzero(todo)[0][hit]] = order[pos[hit]]
    return rows


def gaussian_labels(means: np.ndarray, grid: dict, semantic: np.ndarray):
    """(instance, class) per Gaussian: those of the voxel its centre lies in, or of a 26-neighbour voxel for
    a centre just off the grid's surface; -1 where neither is in the grid."""
    rows = voxel_lookup(grid, np.asarray(means, np.float64), reach=1)
    ok = rows >= 0
    inst = np.full(len(rows), -1, np.int32)
    cls = np.full(len(rows), -1, np.int32)
    inst[ok] = grid["T"][rows[ok]]
    cls[ok] = semantic[rows[ok]]
    return inst, cls


def grid_semantic(run: Path, grid: dict):
    """Each voxel's class (the argmax cosine of its feature with the run's vocabulary), and the names."""
    from .io.priors import read_text_embeddings
    from .panoptic.voxels import classify_voxels

    text = read_text_embeddings(run / "text_embeddings.npz")
    return classify_voxels(grid["F"], grid["C"], text), text.names


def run_gaussian_labels(run: Path, g):
    """The Gaussians' (instance, class) of a run: from ``map_tags.npz`` where the run wrote them, else
    transferred from ``grid.npz`` now (runs written before the tags held them). Also the class names."""
    from .io.outputs import read_grid

    grid = read_grid(run / "grid.npz")
    sem, names = grid_semantic(run, grid)
    tags = run / "map_tags.npz"
    if tags.exists():
        with np.load(tags) as z:
            if {"instance", "semantic"} <= set(z.files) and len(z["instance"]) == len(g):
                return z["instance"].astype(np.int32), z["semantic"].astype(np.int32), names
    inst, cls = gaussian_labels(g.means, grid, sem)
    return inst, cls, names


def render_labels(ras, g, cam, labels: np.ndarray) -> np.ndarray:
    """Label image (H, W) of per-Gaussian ``labels`` (-1 none) through the feature path (module docstring)."""
    ids = np.unique(labels[labels >= 0])
    chunks = [ids[a:a + LABEL_CHANNELS] for a in range(0, len(ids), LABEL_CHANNELS)] or [ids]
    best = best_w = total = alpha = None
    for chunk in chunks:
        onehot = np.zeros((len(labels), max(len(chunk), 1)), np.float32)
        if len(chunk):
            at = np.minimum(np.searchsorted(chunk, labels), len(chunk) - 1)
            hit = (labels >= 0) & (chunk[at] == labels)
            onehot[np.nonzero(hit)[0], at[hit]] = 1.0
        o = ras.render(g, cam, features=onehot)
        k = np.argmax(o.features, axis=2)
        wk = np.take_along_axis(o.features, k[..., None], axis=2)[..., 0]
        lab = chunk[k] if len(chunk) else np.full(k.shape, -1)
        if best is None:
            best, best_w, total, alpha = lab, wk, o.features.sum(axis=2), o.alpha
        else:
            better = wk > best_w
            best, best_w = np.where(better, lab, best), np.where(better, wk, best_w)
            total = total + o.features.sum(axis=2)
    keep = (alpha > 0.5) & (best_w > 0) & (total >= 0.5 * alpha)
    return np.where(keep, best, -1).astype(np.int32)


def label_image(labels: np.ndarray, colors) -> np.ndarray:
    """RGB (H, W, 3) uint8 of a label image, ``colors(ids)`` per label, ``NO_LABEL`` where -1."""
    img = np.empty(labels.shape + (3,), np.uint8)
    img[:] = NO_LABEL
    ok = labels >= 0
    if ok.any():
        img[ok] = colors(labels[ok])
    return img


def with_legend(img: np.ndarray, labels: np.ndarray, names, colors) -> np.ndarray:
    """``img`` with a legend column on the right: a swatch and the name of each class the image shows, most
    pixels first."""
    import cv2

    ids, cnt = np.unique(labels[labels >= 0], return_counts=True)
    ids = ids[np.argsort(-cnt, kind="stable")]
    H = img.shape[0]
    row = max(12, min(22, H // max(len(ids), 1)))
    width = 8 + row + 6 + 8 * max([len(str(names[i])) for i in ids] + [4])
    legend = np.full((H, width, 3), 255, np.uint8)
    for k, i in enumerate(ids[:max(1, H // row)]):
        y = 4 + k * row
        col = tuple(int(c) for c in colors(np.array([i]))[0])
        cv2.rectangle(legend, (6, y), (6 + row - 4, y + row - 4), col, -1)
        cv2.putText(legend, str(names[i]), (6 + row + 2, y + row - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.35 * row / 16,
                    (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([img, legend], axis=1)


def write_png(path: Path, rgb: np.ndarray) -> str:
    import cv2

    from .io.atomic import atomic_path

    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise DataError(path, "could not be encoded as PNG")
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())
    return str(path)


def panoptic_images(ras, g, cam, inst: np.ndarray, cls: np.ndarray, names, out_dir: Path, stem: str) -> dict:
    """``{stem}_semantic.png`` (class colours with a legend) and ``{stem}_instance.png`` of the map at ``cam``;
    returns the files and the label images."""
    from .io.outputs import class_colors, instance_colors

    sem = render_labels(ras, g, cam, cls)
    ins = render_labels(ras, g, cam, inst)
    files = [write_png(out_dir / f"{stem}_semantic.png", with_legend(label_image(sem, class_colors), sem, names,
                                                                     class_colors)),
             write_png(out_dir / f"{stem}_instance.png", label_image(ins, instance_colors))]
    return {"files": files, "semantic": sem, "instance": ins}


def read_pose_file(path) -> np.ndarray:
    """A 4x4 camera-to-world matrix from a text file (ScanNet's pose layout: 4 rows of 4 numbers)."""
    from .io.frame import read_text

    path = Path(path)
    try:
        P = np.array([[float(x) for x in line.split()] for line in read_text(path).splitlines() if line.strip()])
    except ValueError as exc:
        raise DataError(path, f"not a 4x4 pose matrix ({exc})") from None
    if P.shape != (4, 4) or not np.all(np.isfinite(P)) or not np.allclose(P[3], [0, 0, 0, 1], atol=1e-6):
        raise DataError(path, f"not a 4x4 camera-to-world pose (shape {P.shape}, last row [0 0 0 1])")
    R = P[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
        raise DataError(path, "the rotation part is not orthonormal")
    return P
