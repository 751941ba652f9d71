"""``onlinepg-ti export``: a saved run as a triangle mesh (PLY/OBJ/GLB), and its panoptic voxels and boxes.

The mesh is Open3D's TSDF fusion of what the Gaussian map renders (colour and surface depth) at the run's
keyframes, or at every n-th frame: the map's surface, not the sensor's, so it holds what the run mapped and
nothing it dropped. Vertices are coloured by the rendered RGB, by their voxel's class or by its instance
(``grid.npz``), and the mesh is cropped to the mapped region: a vertex survives only inside or next to a voxel
of the grid.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

import numpy as np

from .config import load_run_config
from .errors import DataError, OnlinePGError

MESH_FORMATS = (".ply", ".obj", ".glb")
COLOR_MODES = ("rgb", "class", "instance")
BOX_EDGES = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


def _o3d():
    from .deps import import_open3d

    import_open3d()
    import open3d as o3d

    return o3d


def _write_atomic(path: Path, write) -> None:
    """``write(tmp)`` to a file of the same name in a temporary folder beside ``path`` (Open3D picks the format
    by the suffix and names the OBJ object after the file), then rename it into place."""
    import shutil

    tmp_dir = path.parent / f".export.tmp{os.getpid()}"
    tmp_dir.mkdir(parents=True, exist_ok=True)
    tmp = tmp_dir / path.name
    try:
        if not write(str(tmp)) or not tmp.exists():
            raise DataError(path, "Open3D could not write it")
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)


def export_frames(cfg, seq, run: Path, every: Optional[int]) -> list:
    """The frames to integrate: every ``every``-th frame, else the run's keyframes (map_tags.npz), else every
    ``mapping.keyframe_every``-th frame."""
    if every:
        return list(range(0, len(seq), every))
    tags = run / "map_tags.npz"
    if tags.exists():
        with np.load(tags) as z:
            if "keyframe_frames" in z.files:
                return [int(i) for i in z["keyframe_frames"] if 0 <= int(i) < len(seq)]
    return list(range(0, len(seq), max(1, cfg.mapping.keyframe_every)))


def export_mesh(run_dir: str, out: Optional[str] = None, color: str = "rgb", every: Optional[int] = None,
                voxel: Optional[float] = None, dataset: Optional[str] = None, progress=None) -> dict:
    """TSDF-fuse the map's renders at the export frames into a mesh, colour and crop it, write it. Returns
    the figures (frames, vertices, triangles, file)."""
    from .io.detect import open_sequence
    from .io.gaussian_ply import read_gaussian_ply
    from .io.outputs import class_colors, instance_colors, read_grid
    from .raster.rasterizer import Camera, RasterConfig, Rasterizer, rendered_depth
    from .render import grid_semantic, voxel_lookup

    if color not in COLOR_MODES:
        raise OnlinePGError(f"--color {color!r}: choose one of {COLOR_MODES}")
    run = Path(run_dir)
    for name in ("config.yaml", "map.ply", "grid.npz"):
        if not (run / name).exists():
            raise DataError(run / name, "not found: is this a run folder of a run with mapping enabled?")
    path = Path(out) if out else run / "export" / "mesh.ply"
    if path.suffix.lower() not in MESH_FORMATS:
        raise DataError(path, f"mesh format {path.suffix or '(none)'}: use one of {', '.join(MESH_FORMATS)}")
    cfg, extra = load_run_config(run / "config.yaml")
    data = dataset or extra.get("dataset")
    if not data:
        raise DataError(run / "config.yaml", "records no dataset; pass --dataset")
    seq = open_sequence(data, cfg.input.format, cfg.input.stride, cfg.input.max_frames, cfg.input.intrinsics)
    grid = read_grid(run / "grid.npz")
    g = read_gaussian_ply(run / "map.ply")
    o3d = _o3d()
    vs = float(grid["voxel_size"])
    voxel = float(voxel) if voxel else vs / 2
    if not voxel > 0:
        raise OnlinePGError("--voxel must be > 0")
    o3c = o3d.core
    cpu = o3c.Device("CPU:0")
    # the tensor API's sparse block grid (the legacy ScalableTSDFVolume of open3d 0.20 gave an empty mesh here
    # for a plane seen five times, where UniformTSDFVolume and this grid did not)
    vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight", "color"),
                                        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
                                        attr_channels=(1, 1, 3), voxel_size=voxel, block_resolution=8,
                                        block_count=50000, device=cpu)
    r = Rasterizer(RasterConfig.from_settings(cfg.raster))
    m = cfg.mapping
    frames = export_frames(cfg, seq, run, every)
    for n, i in enumerate(frames):
        f = seq.load(i)
        o = r.render(g, Camera.from_intrinsics(f.pose, f.intrinsics), median=True,
                     surface=(m.depth.surface_band, m.depth.surface_band_rel))
        depth = rendered_depth(o, m.depth.eval, m.depth.alpha_floor).astype(np.float32)
        depth[(o.alpha < 0.5) | ~np.isfinite(depth) | (depth > cfg.grid.max_depth)] = 0  # what the map holds
        K = f.intrinsics
        intr = o3c.Tensor(np.array([[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1]]), o3c.float64)
        ext = o3c.Tensor(np.linalg.inv(f.pose), o3c.float64)
        d = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth)))
        c = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(np.clip(o.color, 0, 1), np.float32)))
        if (depth > 0).any():
            blocks = vbg.compute_unique_block_coordinates(d, intr, ext, depth_scale=1.0,
                                                          depth_max=float(cfg.grid.max_depth),
                                                          trunc_voxel_multiplier=4.0)
            vbg.integrate(blocks, d, c, intr, intr, ext, depth_scale=1.0, depth_max=float(cfg.grid.max_depth),
                          trunc_voxel_multiplier=4.0)
        if progress:
            progress(n + 1, len(frames))
    try:
        mesh = vbg.extract_triangle_mesh(weight_threshold=0.5).to_legacy()  # a voxel one frame saw
    except RuntimeError:  # no block was ever touched
        mesh = o3d.geometry.TriangleMesh()
    if not len(mesh.vertices):
        raise DataError(run / "map.ply", f"no surface: the map renders no depth at the {len(frames)} export frames")
    V = np.asarray(mesh.vertices)
    rows = voxel_lookup(grid, V, reach=1)
    mesh.remove_vertices_by_mask(rows < 0)  # crop to the mapped region
    rows = rows[rows >= 0]
    if color != "rgb" and len(rows):
        if color == "instance":
            col = instance_colors(grid["T"][rows])
        else:
            col = class_colors(grid_semantic(run, grid)[0][rows])
        mesh.vertex_colors = o3d.utility.Vector3dVector(col.astype(np.float64) / 255.0)
    mesh.compute_vertex_normals()
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_atomic(path, lambda p: o3d.io.write_triangle_mesh(p, mesh, write_ascii=False))
    return {"file": str(path), "frames": len(frames), "vertices": len(mesh.vertices),
            "triangles": len(mesh.triangles), "color": color, "voxel": voxel}


def export_boxes(run_dir: str, out_dir: Optional[str] = None, color: str = "instance") -> dict:
    """The panoptic voxels as a coloured point cloud (``voxels.ply``) and every instance's axis-aligned box as
    a line set (``boxes.ply``) coloured like its instance, with ``boxes.json`` (id, class, box) beside them."""
    from .io.outputs import class_colors, instance_colors, read_grid
    from .render import grid_semantic

    run = Path(run_dir)
    for name in ("grid.npz", "instances.json"):
        if not (run / name).exists():
            raise DataError(run / name, "not found: is this a run folder?")
    out = Path(out_dir) if out_dir else run / "export"
    out.mkdir(parents=True, exist_ok=True)
    grid = read_grid(run / "grid.npz")
    try:
        table = json.loads((run / "instances.json").read_text())
        instances = table["instances"]
        for inst in instances:
            lo, hi = inst["box"]
            int(inst["id"]), [float(x) for x in lo + hi]
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(run / "instances.json", f"not a run's instance table ({exc})") from None
    o3d = _o3d()
    centers = (grid["coords"].astype(np.float64) + 0.5) * float(grid["voxel_size"])
    if color == "class":
        col = class_colors(grid_semantic(run, grid)[0])
    else:
        col = instance_colors(grid["T"])
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centers))
    pc.colors = o3d.utility.Vector3dVector(col.astype(np.float64) / 255.0)
    _write_atomic(out / "voxels.ply", lambda p: o3d.io.write_point_cloud(p, pc))
    pts, lines, cols, rows = [], [], [], []
    for k, inst in enumerate(instances):
        lo, hi = (np.asarray(b, float) for b in inst["box"])
        corners = np.array([[(hi if (c >> a) & 1 else lo)[a] for a in range(3)] for c in range(8)])
        pts.append(corners)
        lines += [(8 * k + a, 8 * k + b) for a, b in BOX_EDGES]
        cols += [instance_colors(np.array([inst["id"]]))[0] / 255.0] * len(BOX_EDGES)
        rows.append({"id": inst["id"], "class": inst.get("class_name"), "box": inst["box"]})
    ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(np.concatenate(pts) if pts else np.zeros((0, 3))),
                              o3d.utility.Vector2iVector(np.array(lines, np.int32).reshape(-1, 2)))
    ls.colors = o3d.utility.Vector3dVector(np.array(cols).reshape(-1, 3))
    _write_atomic(out / "boxes.ply", lambda p: o3d.io.write_line_set(p, ls))
    from .io.outputs import write_json

    write_json(out / "boxes.json", {"instances": rows})
    return {"voxels": str(out / "voxels.ply"), "boxes": str(out / "boxes.ply"), "instances": len(rows)}
