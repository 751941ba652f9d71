"""GT readers (docs/data.md): points.ply + labels.json, and ScanNet's native files with NYU40 -> ScanNet-20."""
import json

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from onlinepg_ti.errors import DataError
from onlinepg_ti.io.groundtruth import read_ground_truth, write_points_gt
from onlinepg_ti.labels import NYU40_TO_SCANNET20


def test_points_roundtrip(tmp_path):
    rng = np.random.default_rng()
    n = 50
    pts = rng.standard_normal((n, 3)).astype(np.float32)
    col = rng.integers(0, 255, (n, 3)).astype(np.uint8)
    sem = rng.integers(-1, 3, n).astype(np.int32)
    ins = rng.integers(-1, 9, n).astype(np.int32)
    labels = [{"id": 0, "name": "wall", "stuff": True}, {"id": 1, "name": "chair", "stuff": False},
              {"id": 2, "name": "table", "stuff": False}]
    write_points_gt(tmp_path / "gt", pts, col, sem, ins, labels)
    ply = PlyData.read(str(tmp_path / "gt" / "points.ply"))
    assert not ply.text  # binary
    props = [p.name for p in ply["vertex"].properties]
    assert props == ["x", "y", "z", "red", "green", "blue", "semantic", "instance"]
    gt = read_ground_truth(tmp_path)
    np.testing.assert_array_equal(gt.points, pts)
    np.testing.assert_array_equal(gt.semantic, sem)
    np.testing.assert_array_equal(gt.instance, ins)
    assert gt.names == ["wall", "chair", "table"] and gt.stuff.tolist() == [True, False, False]


def test_points_bad_semantic_named(tmp_path):
    labels = [{"id": 0, "name": "wall", "stuff": True}]
    write_points_gt(tmp_path / "gt", np.zeros((2, 3)), np.zeros((2, 3)), np.array([0, 5]), np.array([0, 0]), labels)
    with pytest.raises(DataError, match="points.ply.*semantic ids"):
        read_ground_truth(tmp_path)


def test_truncated_ply_named(tmp_path):
    labels = [{"id": 0, "name": "wall", "stuff": True}]
    write_points_gt(tmp_path / "gt", np.zeros((20, 3)), np.zeros((20, 3)), np.zeros(20), np.zeros(20), labels)
    p = tmp_path / "gt" / "points.ply"
    p.write_bytes(p.read_bytes()[:-100])
    with pytest.raises(DataError, match="points.ply"):
        read_ground_truth(tmp_path)


def test_scannet_native(tmp_path):
    scene = tmp_path / "scene0000_00"
    scene.mkdir()
    # 6 vertices: wall(1), chair(5) x2 objects, nyu 13 (pillow: not in ScanNet-20 -> ignore), desk(14), 39
    nyu = np.array([1, 5, 5, 13, 14, 39])
    v = np.zeros(6, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"),
                           ("blue", "u1"), ("alpha", "u1"), ("label", "u2")])
    v["x"] = np.arange(6)
    v["label"] = nyu
    PlyData([PlyElement.describe(v, "vertex")]).write(str(scene / "scene0000_00_vh_clean_2.labels.ply"))
    segs = [10, 11, 12, 13, 14, 15]
    (scene / "scene0000_00_vh_clean_2.0.010000.segs.json").write_text(json.dumps({"segIndices": segs}))
    groups = [{"objectId": 0, "label": "wall", "segments": [10]}, {"objectId": 1, "label": "chair", "segments": [11]},
              {"objectId": 2, "label": "chair", "segments": [12]}, {"objectId": 3, "label": "pillow", "segments": [13]},
              {"objectId": 4, "label": "desk", "segments": [14]}]
    (scene / "scene0000_00.aggregation.json").write_text(json.dumps({"segGroups": groups}))
    gt = read_ground_truth(scene)
    names = gt.names
    assert [names[s] if s >= 0 else None for s in gt.semantic] == [
        "wall", "chair", "chair", None, "desk", "otherfurniture"]
    assert gt.instance[1] != gt.instance[2] and gt.instance[1] >= 0
    assert gt.instance[3] == -1  # ignored class has no instance
    assert gt.instance[5] == -1  # no aggregation group
    assert len(NYU40_TO_SCANNET20) == 20


def test_no_gt_is_clear(tmp_path):
    with pytest.raises(DataError, match="no ground truth"):
        read_ground_truth(tmp_path)
