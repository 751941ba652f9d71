"""The evaluator (docs/data.md) on hand-computed cases."""
import numpy as np
import pytest

from onlinepg_ti.eval.evaluate import evaluate_run
from onlinepg_ti.eval.metrics import panoptic_scores, semantic_scores, summarize
from onlinepg_ti.io.groundtruth import write_points_gt
from onlinepg_ti.io.outputs import write_npz

NAMES = ["wall", "chair"]
STUFF = [True, False]
GT_SEM = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 1])
GT_INS = np.array([100, 100, 100, 100, 1, 1, 1, 2, 2, 2])


def score(ps, pi, gs=GT_SEM, gi=GT_INS, names=NAMES, stuff=STUFF):
    sem = semantic_scores(gs, ps, len(names))
    pano = panoptic_scores(gs, gi, ps, pi, stuff)
    return summarize(sem, pano, names)


def test_perfect_is_100():
    r = score(GT_SEM, GT_INS)
    assert (r["mIoU"], r["mAcc"], r["PRQ_T"], r["PRQ_S"]) == (100, 100, 100, 100)


def test_hand_computed_case():
    # point 3 (wall) predicted chair in instance 6; point 9 (chair B) void.
    ps = np.array([0, 0, 0, 1, 1, 1, 1, 1, 1, -1])
    pi = np.array([-1, -1, -1, 6, 5, 5, 5, 6, 6, -1])
    r = score(ps, pi)
    # wall IoU 3/4, Acc 3/4; chair IoU 5/7 (TP 4..8, FP 3, FN 9), Acc 5/6
    assert r["mIoU"] == pytest.approx(100 * (0.75 + 5 / 7) / 2, abs=0.01)
    assert r["mAcc"] == pytest.approx(100 * (0.75 + 5 / 6) / 2, abs=0.01)
    # wall: one stuff segment, IoU 3/4 -> PRQ 75. chair: A~5 IoU 1, B~6 IoU 2/4 -> (1 + 0.5) / 2
    assert r["PRQ_S"] == pytest.approx(75.0)
    assert r["PRQ_T"] == pytest.approx(75.0)
    c = r["per_class"]["chair"]
    assert (c["TP"], c["FP"], c["FN"]) == (2, 0, 0)


def test_low_iou_match_is_fp_and_fn():
    # chair B predicted as one instance that also swallows chair A: IoU(B, big) = 3/6 > 0.25, A unmatched.
    ps = GT_SEM.copy()
    pi = np.array([-1, -1, -1, -1, 7, 7, 7, 7, 7, 7])
    r = score(ps, pi)
    c = r["per_class"]["chair"]
    assert (c["TP"], c["FP"], c["FN"]) == (1, 0, 1)
    assert r["PRQ_T"] == pytest.approx(100 * 0.5 / (1 + 0.5), abs=0.01)


def test_void_counts_against_its_class():
    r = score(np.full(10, -1), np.full(10, -1))
    assert r["mIoU"] == 0 and r["mAcc"] == 0 and r["PRQ_T"] == 0 and r["PRQ_S"] == 0


def test_ignored_points_do_not_count():
    gs = np.concatenate([GT_SEM, [-1, -1]])
    gi = np.concatenate([GT_INS, [-1, -1]])
    ps = np.concatenate([GT_SEM, [1, 0]])
    pi = np.concatenate([GT_INS, [1, 100]])
    r = score(ps, pi, gs, gi)
    assert r["mIoU"] == 100 and r["PRQ_T"] == 100


def test_shuffled_instances_score_low():
    rng = np.random.default_rng()
    n_obj, per = 12, 40
    gs = np.concatenate([np.zeros(200, int), np.ones(n_obj * per, int)])
    gi = np.concatenate([np.full(200, 999), np.repeat(np.arange(n_obj), per)])
    pi = gi.copy()
    pi[200:] = rng.permutation(pi[200:])  # same semantics, instance ids scattered over the objects
    r = score(gs, pi, gs, gi)
    assert r["mIoU"] == 100
    assert r["PRQ_T"] < 15


def test_evaluate_run_projection(tmp_path):
    """Voxels on the chair and wall points; one wall point beyond the radius is void. Names, not vocabulary
    order, decide which embedding is which class."""
    vs = 0.1
    coords = np.array([[0, 0, 0], [1, 0, 0], [5, 0, 0], [6, 0, 0]], np.int32)
    centers = (coords + 0.5) * vs
    e_wall, e_chair = np.array([1, 0], np.float32), np.array([0, 1], np.float32)
    F = np.stack([e_chair, e_chair, e_wall, e_wall])
    write_npz(tmp_path / "run" / "grid.npz", voxel_size=np.float64(vs), coords=coords, F=F.astype(np.float16),
              C=np.ones(4, np.float32), T=np.array([3, 3, -1, -1], np.int32), K=np.ones(4, np.float32))
    labels = [{"id": 0, "name": "wall", "stuff": True}, {"id": 1, "name": "chair", "stuff": False}]
    pts = np.vstack([centers + 0.01, [[5.0, 5.0, 5.0]]])
    write_points_gt(tmp_path / "scene" / "gt", pts, np.zeros((5, 3)), np.array([1, 1, 0, 0, 0]),
                    np.array([4, 4, 9, 9, 9]), labels)
    for names, emb in ((["wall", "chair"], [e_wall, e_chair]), (["Chair", "lamp", "wall"], [e_chair, [0.6, 0.8], e_wall])):
        write_npz(tmp_path / "run" / "text_embeddings.npz", names=np.array(names), embeddings=np.array(emb, np.float32))
        r = evaluate_run(tmp_path / "run", tmp_path / "scene", radius=0.05)
        assert r["coverage"] == pytest.approx(80.0)
        pc = r["per_class"]
        assert pc["chair"]["IoU"] == 100 and pc["chair"]["PRQ"] == 100
        assert pc["wall"]["IoU"] == pytest.approx(100 * 2 / 3, abs=0.01)
        assert r["PRQ_S"] == pytest.approx(100 * 2 / 3, abs=0.01)
    # A label with no embedding is an error naming the file.
    write_npz(tmp_path / "run" / "text_embeddings.npz", names=np.array(["wall", "sofa"]), embeddings=np.eye(2, dtype=np.float32))
    from onlinepg_ti.errors import DataError
    with pytest.raises(DataError, match="text_embeddings.npz.*chair"):
        evaluate_run(tmp_path / "run", tmp_path / "scene")
