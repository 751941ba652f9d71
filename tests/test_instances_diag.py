"""Per-instance diagnostics (eval/instances.py): fragments, merges, best IoU and what eval and windows.json
report, on hand-built cases."""
import json

import numpy as np
import pytest

from onlinepg_ti.eval.instances import format_instances, instance_diagnostics
from onlinepg_ti.eval.local import global_map_diagnostics
from onlinepg_ti.panoptic.voxels import pack_keys


def test_fragments_merges_and_best_iou_by_hand():
    # GT: object 1 (10 elements), object 2 (10), object 3 (5, never labelled)
    gt = np.array([1] * 10 + [2] * 10 + [3] * 5)
    # prediction: object 1 split 6/4 into instances 7 and 8; instance 8 also holds 5 of object 2;
    # the other 5 of object 2 in instance 9; object 3 unlabelled
    pred = np.array([7] * 6 + [8] * 4 + [8] * 5 + [9] * 5 + [-1] * 5)
    d = instance_diagnostics(gt, pred)
    rows = {r["id"]: r for r in d["rows"]}
    assert rows[1]["fragments"] == 2 and rows[1]["main"] == 7
    assert rows[1]["best_iou"] == pytest.approx(6 / 10)  # 7 holds 6 of 1's 10 and nothing else
    assert rows[2]["fragments"] == 2 and rows[2]["best_iou"] == pytest.approx(5 / 10)
    assert rows[3]["fragments"] == 0 and rows[3]["labelled"] == 0 and rows[3]["best_iou"] == 0
    assert rows[1]["merged"] and rows[2]["merged"] and not rows[3]["merged"]
    t = d["totals"]
    assert (t["gt_instances"], t["split"], t["merged"], t["merges"], t["unlabelled"]) == (3, 2, 2, 1, 1)
    assert t["labelled_share"] == pytest.approx(20 / 25)
    assert d["merges"] == [{"pred": 8, "gt": [1, 2]}]
    table = format_instances(d)
    assert "merge: predicted instance 8 holds GT instances [1, 2]" in table
    assert table.splitlines()[1].split()[0] == "3"  # worst best IoU first


def test_small_share_is_not_a_fragment_and_hit_limits_labelled():
    gt = np.array([1] * 20)
    pred = np.array([5] * 19 + [6])  # 6 holds 5 % < FRAGMENT_SHARE
    hit = np.array([True] * 10 + [False] * 10)
    pred[:2] = -1
    d = instance_diagnostics(gt, pred, hit)
    r = d["rows"][0]
    assert r["fragments"] == 1 and not r["merged"]
    assert r["labelled"] == pytest.approx(8 / 10)  # over the hit elements only


def test_class_aware_best_iou_and_wrong_class():
    gt = np.array([1] * 10)
    pred = np.array([4] * 10)
    gt_sem = np.zeros(10, int)
    pred_sem = np.array([1] * 7 + [0] * 3)  # the instance reads as class 1 on 7 points; GT is class 0
    d = instance_diagnostics(gt, pred, None, {1: 0}, pred_sem, gt_sem, {}, ["table", "desk"])
    r = d["rows"][0]
    assert r["best_iou"] == pytest.approx(3 / 10) and r["class"] == "table" and r["main_class"] == "desk"
    assert d["totals"]["wrong_class"] == 1 and d["totals"]["missed"] == 1


def test_global_map_diagnostics_on_voxels():
    ijk = np.array([[i, 0, 0] for i in range(8)])
    gt_keys = pack_keys(ijk)
    gt_inst = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    map_keys = np.sort(gt_keys[:6])  # the map has not seen the last two voxels yet
    T = np.array([3, 3, 3, 3, 3, 3])  # one instance over both objects
    d = global_map_diagnostics(map_keys, T, gt_keys, gt_inst)
    assert d["gt_instances_seen"] == 2 and d["merges"] == 1 and d["split"] == 0
    assert d["labelled_share"] == pytest.approx(1.0)  # over the voxels the map has


def test_eval_instances_table_and_metrics(tmp_path, capsys):
    """``onlinepg-ti eval --instances`` prints the table and keeps its rows; totals are always there."""
    from onlinepg_ti.cli import main
    from onlinepg_ti.io.groundtruth import write_points_gt
    from onlinepg_ti.io.outputs import write_npz

    vs = 0.1
    coords = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [5, 0, 0]], np.int32)
    centers = (coords + 0.5) * vs
    e_wall, e_chair = np.array([1, 0], np.float32), np.array([0, 1], np.float32)
    F = np.stack([e_chair, e_chair, e_chair, e_wall])
    write_npz(tmp_path / "run" / "grid.npz", voxel_size=np.float64(vs), coords=coords, F=F.astype(np.float16),
              C=np.ones(4, np.float32), T=np.array([3, 3, 4, -1], np.int32), K=np.ones(4, np.float32))
    write_npz(tmp_path / "run" / "text_embeddings.npz", names=np.array(["wall", "chair"]),
              embeddings=np.stack([e_wall, e_chair]))
    labels = [{"id": 0, "name": "wall", "stuff": True}, {"id": 1, "name": "chair", "stuff": False}]
    write_points_gt(tmp_path / "scene" / "gt", centers + 0.01, np.zeros((4, 3)), np.array([1, 1, 1, 0]),
                    np.array([7, 7, 7, 9]), labels)
    assert main(["eval", str(tmp_path / "run"), "--gt", str(tmp_path / "scene"), "--instances"]) == 0
    out = capsys.readouterr().out
    assert "GT instances" in out and "totals: gt_instances 1" in out
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    inst = next(iter(m["scenes"].values()))["instances"]
    assert inst["totals"]["split"] == 1 and inst["rows"][0]["fragments"] == 2
    assert main(["eval", str(tmp_path / "run"), "--gt", str(tmp_path / "scene")]) == 0
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert "rows" not in next(iter(m["scenes"].values()))["instances"]
