"""``onlinepg-ti query`` on a saved run, the text-encoder plug-in, and the full system's run outputs."""
import json
import sys
import types

import cv2
import numpy as np
import pytest

from fixtures import run_cli
from onlinepg_ti.io.priors import read_text_embeddings
from onlinepg_ti.query.relevance import instance_relevance, rank_instances, voxel_relevance

FAST = ["--set", "mapping.keyframe_every=5", "--set", "mapping.render_scale=0.25", "--set", "mapping.iterations=6",
        "--set", "mapping.history_keyframes=2", "--set", "mapping.quality_views=0"]


@pytest.fixture(scope="module")
def full_run(clean_small, tmp_path_factory):
    """The full system (mapping, clustering, matching, fusion) on the small clean scene."""
    out = tmp_path_factory.mktemp("full") / "run"
    from onlinepg_ti.cli import main

    assert main(["run", str(clean_small), "--out", str(out), *FAST]) == 0
    return out


def test_full_run_outputs_and_fusion_stage(full_run):
    t = json.loads((full_run / "timings.json").read_text())
    assert t["fusion"] == "onlinepg" and t["stages_s"]["fuse"] > 0 and t["fuse_s_per_window"] > 0
    windows = json.loads((full_run / "windows.json").read_text())
    assert windows and all("matched" in w and "fuse_s" in w for w in windows)
    assert sum(w["matched"] for w in windows[1:]) > 0  # later windows find the instances of earlier ones
    # the global instances so far against the GT objects, per window (eval/instances.py)
    seen = [w["global_instances"]["gt_instances_seen"] for w in windows]
    assert seen == sorted(seen) and seen[-1] > 0
    assert all(0 < w["global_instances"]["labelled_share"] <= 1 for w in windows)
    scene = next(iter(json.loads((full_run / "metrics.json").read_text())["scenes"].values()))
    assert scene["instances"]["totals"]["gt_instances"] > 0 and "rows" not in scene["instances"]
    q = scene["queries"]  # exact priors: the GT objects' own features name them
    assert q["ceiling"]["precision"] >= 95 and q["ceiling"]["recall"] >= 95 and q["precision"] is not None, q
    m = json.loads((full_run / "metrics.json").read_text())["mean"]
    assert m["mIoU"] >= 90 and m["PRQ_S"] >= 85 and m["PRQ_T"] >= 60, m  # exact priors
    inst = json.loads((full_run / "instances.json").read_text())["instances"]
    g = np.load(full_run / "grid.npz")
    assert {r["id"] for r in inst} == set(np.unique(g["T"][g["T"] >= 0]).tolist())
    assert all(r["voxels"] >= 20 for r in inst)  # fusion.min_instance_voxels
    z = np.load(full_run / "instance_features.npz")
    assert z["features"].shape == (len(inst), g["F"].shape[1])


def test_query_vocabulary_word(full_run, capsys):
    inst = json.loads((full_run / "instances.json").read_text())["instances"]
    cls = next(r["class_name"] for r in sorted(inst, key=lambda r: -r["voxels"]) if r["class_name"] not in
               ("wall", "floor", "ceiling"))
    code, text, err = run_cli(["query", full_run, cls, "--top", 2], capsys)
    assert code == 0, err
    res = json.loads((full_run / "query" / f"{cls}.json").read_text())
    assert res["in_vocabulary"] and res["top"][0]["class_name"] == cls and res["top"][0]["relevance"] > 0.5
    assert cls in text and "relevance" in text
    img = cv2.imread(res["files"]["png"])
    assert img is not None and res["render"]["base"] == "map" and res["render"]["highlighted_pixels"] > 0
    from plyfile import PlyData

    v = PlyData.read(res["files"]["ply"])["vertex"]
    assert {"relevance", "cosine", "instance", "red"} <= set(v.data.dtype.names)
    hi = (v["red"] == 255) & (v["green"] == 225)
    assert set(np.unique(v["instance"][hi])) == set(res["highlighted"]) and res["highlighted"][0] == res["top"][0]["id"]


def test_query_outside_the_vocabulary_needs_an_encoder(full_run, capsys):
    code, _, err = run_cli(["query", full_run, "office chair", "--no-render"], capsys)
    assert code == 2 and "text_embeddings.npz" in err and "--text-encoder" in err
    code, _, err = run_cli(["query", full_run, "x", "--text-encoder", "open_clip:ViT-B-32:/nonexistent.bin"], capsys)
    assert code == 2 and "/nonexistent.bin" in err


def test_query_with_a_plugged_in_encoder(full_run, capsys):
    vocab = read_text_embeddings(full_run / "text_embeddings.npz")
    row = vocab.index("chair")

    class Encoder:  # "seat" -> near the chair embedding, as a real text tower would put it
        def encode(self, texts):
            return np.stack([vocab.embeddings[row] * 2.0 for _ in texts])

    mod = types.ModuleType("fake_text_encoder")
    mod.make = Encoder
    sys.modules["fake_text_encoder"] = mod
    try:
        code, text, err = run_cli(["query", full_run, "seat", "--text-encoder", "fake_text_encoder:make",
                                   "--no-render"], capsys)
    finally:
        del sys.modules["fake_text_encoder"]
    assert code == 0, err
    res = json.loads((full_run / "query" / "seat.json").read_text())
    assert not res["in_vocabulary"] and res["top"][0]["class_name"] == "chair"
    code, _, err = run_cli(["query", full_run, "seat", "--text-encoder", "no_such_module:make"], capsys)
    assert code == 2 and "no_such_module" in err


def test_relevance_and_ranking_by_hand():
    q = np.array([1.0, 0, 0])
    neg = np.array([[0, 1.0, 0], [0, 0, 1.0]])
    F = np.array([[2, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 0]], np.float32)
    C = np.array([1, 1, 1, 0], np.float32)
    cos, rel = voxel_relevance(F, C, q, neg, tau=0.1)
    assert np.allclose(cos, [1, 0, np.sqrt(0.5), 0], atol=1e-6)
    assert rel[0] > 0.99 and rel[1] < 0.01 and rel[3] == 0
    assert np.isclose(rel[2], 1 / (2 + np.exp(-np.sqrt(0.5) / 0.1)), atol=1e-6)  # ties with one negative
    T = np.array([5, 6, 5, -1])
    ids, icos, irel = instance_relevance(F, C, T, np.vstack([q, neg]), tau=0.1)
    z = np.array([3.0, 1.0, 0.0]) / np.sqrt(10)  # instance 5: the confidence-weighted mean of voxels 0 and 2
    assert list(ids) == [5, 6] and np.allclose(icos[0], z, atol=1e-6) and np.allclose(icos[1], [0, 1, 0])
    assert np.isclose(irel[0, 0], np.exp(z[0] / 0.1) / np.exp(z / 0.1).sum(), atol=1e-6)
    ranked = rank_instances(T, ids, icos[:, 0], irel[:, 0], rel)
    assert [r["id"] for r in ranked] == [5, 6] and ranked[0]["voxels"] == 2
    assert ranked[0]["relevant_fraction"] == 0.5 and ranked[1]["relevant_fraction"] == 0.0  # voxel 2: rel < 0.5
    # the mean feature, not the mean of the voxels' relevances: a voxel of another class in instance 5 that
    # is weak (low confidence) moves its score less than it would move a mean of relevances
    C2 = np.array([1, 1, 0.1, 0], np.float32)
    F2 = np.array([[2, 0, 0], [0, 1, 0], [0, 2, 0], [0, 0, 0]], np.float32)
    _, _, r2 = instance_relevance(F2, C2, T, np.vstack([q, neg]), tau=0.1)
    _, vr2 = voxel_relevance(F2, C2, q, neg, tau=0.1)
    assert r2[0, 0] > 0.99 and vr2[[0, 2]].mean() < 0.51


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vocabulary_relevance_is_voxel_relevance_per_word(seed):
    from onlinepg_ti.query.relevance import vocabulary_relevance

    rng = np.random.default_rng(seed)
    E = rng.standard_normal((6, 16))
    E /= np.linalg.norm(E, axis=1, keepdims=True)
    F = rng.standard_normal((300, 16)).astype(np.float16)
    F[:7] = 0
    C = (rng.random(300) > 0.1).astype(np.float32)
    cos, rel = vocabulary_relevance(F, C, E, tau=0.05)
    for c in range(len(E)):
        a, b = voxel_relevance(F, C, E[c], np.delete(E, c, axis=0), tau=0.05)
        assert np.allclose(cos[:, c], a, atol=1e-5) and np.allclose(rel[:, c], b, atol=1e-5), f"seed {seed}, word {c}"


def test_class_queries_scored_on_the_gt_by_hand():
    """Two chairs and a table on the GT points; the run's voxels (one per point) answer 'chair' with instances 1
    and 2 (chair features) and 'table' with instance 3, which also covers half of chair 2's points."""
    from onlinepg_ti.eval.queries import class_query_scores
    from onlinepg_ti.io.groundtruth import GroundTruth

    labels = [{"id": 0, "name": "floor", "stuff": True}, {"id": 1, "name": "chair", "stuff": False},
              {"id": 2, "name": "table", "stuff": False}]
    sem = np.array([1] * 10 + [1] * 10 + [2] * 10 + [0] * 5)
    inst = np.array([1] * 10 + [2] * 10 + [3] * 10 + [-1] * 5)
    gt = GroundTruth(np.zeros((35, 3), np.float32), None, sem.astype(np.int32), inst.astype(np.int32), labels)
    E = np.eye(3)
    pred = np.array([10] * 10 + [11] * 5 + [12] * 5 + [12] * 10 + [-1] * 5)  # chair 2 half in the table's instance
    F = E[np.where(pred == 12, 2, np.where(pred >= 0, 1, 0))].astype(np.float16)
    C = np.ones(35, np.float32)
    q = class_query_scores(F, C, pred, ["floor", "chair", "table"], E, gt, pred, top=5)
    chair, table = q["classes"]["chair"], q["classes"]["table"]
    assert sorted(chair["highlighted"]) == [10, 11] and chair["precision"] == 100.0 and chair["recall"] == 100.0
    assert table["highlighted"] == [12] and table["precision"] == pytest.approx(100 * 10 / 15, abs=0.01)
    assert table["recall"] == 100.0 and q["precision"] == pytest.approx((100 + 100 * 10 / 15) / 2, abs=0.01)
    q1 = class_query_scores(F, C, pred, ["floor", "chair", "table"], E, gt, pred, top=1)
    assert q1["classes"]["chair"]["recall"] == 50.0  # one answer finds one of the two chairs
    # the ceiling: the GT objects as the instances, on the same voxels (one per point here); chair 2's points
    # in the table's instance carry its feature at half the confidence, so chair 2 reads two thirds chair
    assert "ceiling" not in q
    C[15:20] = 0.5
    args = (F, C, pred, ["floor", "chair", "table"], E, gt, pred)
    qc = class_query_scores(*args, top=5, point_voxel=np.arange(35))
    assert qc["precision"] == q["precision"] and qc["ceiling"] == {"precision": 100.0, "recall": 100.0}
    assert class_query_scores(*args, top=1, point_voxel=np.arange(35))["ceiling"]["recall"] == 75.0  # chair 1 of 2
    far = np.arange(35)
    far[:10] = -1  # chair 1's points without a voxel: not found, and nothing of it highlighted
    qf = class_query_scores(*args, top=5, point_voxel=far)["ceiling"]
    assert qf == {"precision": 100.0, "recall": 75.0}


def test_query_scores_tool_agrees_with_eval(full_run, clean_small):
    """tools/query_scores.py (how the instance score was chosen) reads the default score and the ceiling as
    eval does, and gives the earlier voxel-mean score beside them."""
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1] / "tools"))
    import query_scores

    got = query_scores.scores(full_run, clean_small)
    q = next(iter(json.loads((full_run / "metrics.json").read_text())["scenes"].values()))["queries"]
    assert got["instance_feature"] == {"precision": q["precision"], "recall": q["recall"]}
    assert got["ceiling"] == q["ceiling"]
    assert 0 <= got["voxel_mean"]["precision"] <= 100 and 0 <= got["voxel_mean"]["recall"] <= 100
