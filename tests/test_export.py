"""``onlinepg-ti export``: the mesh of a map whose geometry is known (Gaussians on a plane), its colours, the
crop to the grid, the three formats, the boxes and voxels, and bad input."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from onlinepg_ti.cli import main

PLANE_Z = 1.515  # a voxel centre at 3 cm, so the grid's voxels sit on the plane
VOX = 0.03
GRID_X = (-0.3, 0.6)  # the grid covers part of the plane: the mesh must be cropped to it
SPLIT_X = 0.15  # instance 0 (class "table", red) left of it, instance 1 (class "chair", blue) right


def _dataset(root: Path, n: int = 4, w: int = 64, h: int = 48) -> Path:
    for d in ("color", "depth", "pose", "intrinsic"):
        (root / d).mkdir(parents=True, exist_ok=True)
    K = np.eye(4)
    K[0, 0] = K[1, 1] = 60.0
    K[0, 2], K[1, 2] = (w - 1) / 2, (h - 1) / 2
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", K)
    for i in range(n):
        cv2.imwrite(str(root / "color" / f"{i}.jpg"), np.full((h, w, 3), 90, np.uint8))
        cv2.imwrite(str(root / "depth" / f"{i}.png"), np.full((h, w), round(PLANE_Z * 1000), np.uint16))
        P = np.eye(4)
        P[0, 3] = 0.1 * i
        np.savetxt(root / "pose" / f"{i}.txt", P)
    return root


def _plane_run(tmp: Path) -> Path:
    from onlinepg_ti.config import dump_config, load_config
    from onlinepg_ti.io.gaussian_ply import write_gaussian_ply
    from onlinepg_ti.io.outputs import write_npz
    from onlinepg_ti.raster.rasterizer import GaussianParams

    data = _dataset(tmp / "data")
    run = tmp / "run"
    run.mkdir()
    cfg = load_config([], ["mapping.keyframe_every=1"])
    dump_config(cfg, run / "config.yaml", {"run": {"dataset": str(data)}})
    xs, ys = np.meshgrid(np.arange(-0.8, 1.1, 0.01), np.arange(-0.6, 0.6, 0.01))
    means = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, PLANE_Z)], 1).astype(np.float32)
    n = len(means)
    colors = np.where((means[:, 0] < SPLIT_X)[:, None], [0.9, 0.1, 0.1], [0.1, 0.1, 0.9]).astype(np.float32)
    g = GaussianParams.cast(means, np.log(np.tile([0.008, 0.008, 0.001], (n, 1))).astype(np.float32),
                            np.tile([1.0, 0, 0, 0], (n, 1)).astype(np.float32), np.full(n, 5.0, np.float32), colors)
    write_gaussian_ply(run / "map.ply", g)
    gi, gj = np.meshgrid(np.arange(int(np.floor(GRID_X[0] / VOX)), int(np.floor(GRID_X[1] / VOX))),
                         np.arange(int(np.floor(-0.5 / VOX)), int(np.floor(0.5 / VOX))))
    coords = np.stack([gi.ravel(), gj.ravel(), np.full(gi.size, int(np.floor(PLANE_Z / VOX)))], 1).astype(np.int32)
    centre_x = (coords[:, 0] + 0.5) * VOX
    T = (centre_x >= SPLIT_X).astype(np.int32)
    E = np.eye(3, 4, dtype=np.float32)  # wall, table, chair
    F = E[T + 1].astype(np.float16)  # instance 0 reads "table", 1 "chair"
    write_npz(run / "grid.npz", voxel_size=np.float64(VOX), coords=coords, F=F, C=np.ones(len(T), np.float32), T=T,
              K=np.ones(len(T), np.float32))
    np.savez(run / "text_embeddings.npz", names=np.array(["wall", "table", "chair"]), embeddings=E)
    inst = []
    for t, name in ((0, "table"), (1, "chair")):
        c = (coords[T == t].astype(np.float64) + 0.5) * VOX
        inst.append({"id": t, "class_id": t + 1, "class_name": name, "score": 1.0, "voxels": int((T == t).sum()),
                     "box": [c.min(0).round(4).tolist(), c.max(0).round(4).tolist()]})
    (run / "instances.json").write_text(json.dumps({"vocabulary": ["wall", "table", "chair"], "instances": inst}))
    return run


@pytest.fixture(scope="module")
def plane_run(tmp_path_factory):
    return _plane_run(tmp_path_factory.mktemp("export"))


def _mesh(path: Path):
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(path))
    return np.asarray(m.vertices), np.asarray(m.vertex_colors), np.asarray(m.triangles)


def test_mesh_lies_on_the_plane_cropped_to_the_grid(plane_run, tmp_path, capsys):
    out = tmp_path / "mesh.ply"
    assert main(["export", str(plane_run), "--mesh", "--out", str(out)]) == 0, capsys.readouterr().err
    assert "4 frames" in capsys.readouterr().out  # keyframe_every = 1: every frame
    V, col, tri = _mesh(out)
    assert len(tri) > 1000
    assert np.abs(V[:, 2] - PLANE_Z).max() < VOX / 2  # within a TSDF voxel of the surface
    # cropped: inside or next to a voxel of the grid (the Gaussians reach 0.5 m farther either side)
    assert V[:, 0].min() > GRID_X[0] - 2 * VOX and V[:, 0].max() < GRID_X[1] + 2 * VOX
    assert V[:, 0].min() < GRID_X[0] + VOX and V[:, 0].max() > GRID_X[1] - 2 * VOX  # and it covers the grid
    left, right = V[:, 0] < SPLIT_X - 2 * VOX, V[:, 0] > SPLIT_X + 2 * VOX
    assert (col[left, 0] > 0.7).all() and (col[left, 2] < 0.3).all()  # the rendered RGB: red, then blue
    assert (col[right, 2] > 0.7).all() and (col[right, 0] < 0.3).all()


@pytest.mark.parametrize("mode", ["instance", "class"])
def test_mesh_coloured_by_the_voxel_labels(plane_run, tmp_path, capsys, mode):
    from onlinepg_ti.io.outputs import class_colors, instance_colors

    out = tmp_path / f"{mode}.ply"
    assert main(["export", str(plane_run), "--mesh", "--color", mode, "--out", str(out), "--every", "2"]) == 0
    assert "2 frames" in capsys.readouterr().out
    V, col, _ = _mesh(out)
    want = instance_colors(np.array([0, 1])) if mode == "instance" else class_colors(np.array([1, 2]))
    got = np.round(col * 255).astype(int)
    left, right = V[:, 0] < SPLIT_X - VOX, V[:, 0] >= SPLIT_X + VOX
    assert (got[left] == want[0]).all() and (got[right] == want[1]).all() and not (want[0] == want[1]).all()


def _glb_positions(path: Path) -> np.ndarray:
    """The POSITION accessor of a GLB's first primitive, read by the glTF 2.0 layout (Open3D's own reader
    cannot read the data-URI buffers its writer puts in a GLB; other tools can)."""
    import base64
    import struct

    b = path.read_bytes()
    magic, version, length = struct.unpack("<III", b[:12])
    assert magic == 0x46546C67 and version == 2 and length == len(b)
    n = struct.unpack("<I", b[12:16])[0]
    gltf = json.loads(b[20:20 + n])
    bins = []
    rest = 20 + n
    while rest < len(b):  # further chunks: the BIN chunk, if any
        clen, ctype = struct.unpack("<II", b[rest:rest + 8])
        bins.append(b[rest + 8:rest + 8 + clen])
        rest += 8 + clen
    buffers = [base64.b64decode(buf["uri"].split(",", 1)[1]) if "uri" in buf else bins[0] for buf in gltf["buffers"]]
    acc = gltf["accessors"][gltf["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    view = gltf["bufferViews"][acc["bufferView"]]
    assert acc["componentType"] == 5126 and acc["type"] == "VEC3"  # float32 xyz
    stride = view.get("byteStride", 12)
    raw = buffers[view["buffer"]][view.get("byteOffset", 0) + acc.get("byteOffset", 0):]
    return np.array([struct.unpack_from("<3f", raw, i * stride) for i in range(acc["count"])])


@pytest.mark.parametrize("suffix", [".obj", ".glb"])
def test_mesh_formats(plane_run, tmp_path, capsys, suffix):
    out = tmp_path / f"mesh{suffix}"
    assert main(["export", str(plane_run), "--mesh", "--out", str(out), "--every", "3"]) == 0
    n = int(capsys.readouterr().out.split("mesh: ")[1].split(" vertices")[0])
    if suffix == ".obj":
        V, _, tri = _mesh(out)
        assert len(tri) > 500 and "object name: mesh" in out.read_text()[:200]
    else:
        V = _glb_positions(out)
        assert len(V) == n
    assert len(V) > 500 and np.abs(V[:, 2] - PLANE_Z).max() < VOX / 2
    assert [p.name for p in tmp_path.iterdir()] == [out.name]  # no temporary left


def test_boxes_and_voxels(plane_run, tmp_path, capsys):
    import open3d as o3d

    out = tmp_path / "x" / "mesh.ply"
    assert main(["export", str(plane_run), "--boxes", "--out", str(out)]) == 0, capsys.readouterr().err
    assert not out.exists()  # --boxes alone writes no mesh
    ls = o3d.io.read_line_set(str(out.parent / "boxes.ply"))
    P, L = np.asarray(ls.points), np.asarray(ls.lines)
    assert len(P) == 16 and len(L) == 24
    table = json.loads((plane_run / "instances.json").read_text())["instances"]
    for k, inst in enumerate(table):
        lo, hi = (np.array(b) for b in inst["box"])
        box = P[8 * k:8 * k + 8]
        assert np.allclose(box.min(0), lo, atol=1e-6) and np.allclose(box.max(0), hi, atol=1e-6)
        edges = P[L[12 * k:12 * k + 12, 0]] - P[L[12 * k:12 * k + 12, 1]]
        assert ((np.abs(edges) > 1e-9).sum(1) <= 1).all()  # each edge runs along one axis (z: the plane's 0)
        assert len(np.unique(np.sort(L[12 * k:12 * k + 12], axis=1), axis=0)) == 12  # 12 distinct edges
    boxes = json.loads((out.parent / "boxes.json").read_text())["instances"]
    assert [b["class"] for b in boxes] == ["table", "chair"]
    pc = o3d.io.read_point_cloud(str(out.parent / "voxels.ply"))
    with np.load(plane_run / "grid.npz") as z:
        assert len(pc.points) == len(z["coords"])


def test_export_bad_input(plane_run, tmp_path, capsys):
    assert main(["export", str(plane_run)]) == 2
    assert "--mesh" in capsys.readouterr().err
    assert main(["export", str(plane_run), "--mesh", "--out", str(tmp_path / "mesh.stl")]) == 2
    assert "mesh.stl" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["export", str(empty), "--mesh"]) == 2
    err = capsys.readouterr().err
    assert "config.yaml" in err and "Traceback" not in err
