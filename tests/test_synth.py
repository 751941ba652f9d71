"""The synthetic benchmark: layout per docs/data.md, determinism, and the noise models doing what they claim."""
import dataclasses
import json

import cv2
import numpy as np
import pytest

from onlinepg_ti.io import open_sequence
from onlinepg_ti.io.groundtruth import read_ground_truth
from onlinepg_ti.io.priors import PriorsReader, read_text_embeddings
from onlinepg_ti.synth import SynthOptions, synthesize
from onlinepg_ti.synth.noise import NOISE_PRESETS, noisy_features, noisy_masks, text_prototypes, vocabulary
from onlinepg_ti.synth.scene import CLASSES, build_scene


def tiny(tmp_path, name, **kw):
    opts = dict(scene="small", noise="realistic", seed=1, frames=4, dim=8, prior_every=2, width=160, height=120)
    opts.update(kw)
    out = tmp_path / name
    synthesize(out, SynthOptions(**opts))
    return out


def test_layout_follows_the_contract(tmp_path):
    out = tiny(tmp_path, "a")
    seq = open_sequence(out)
    assert seq.format == "scannet" and len(seq) == 4
    f = seq.load(1)
    assert f.rgb.shape == (120, 160, 3) and f.depth.dtype == np.float32 and (f.depth > 0).mean() > 0.9
    m = cv2.imread(str(out / "priors" / "masks" / "0.png"), cv2.IMREAD_UNCHANGED)
    assert m.dtype == np.uint16 and m.shape == (120, 160)
    feat = np.load(out / "priors" / "features" / "0.npy")
    assert feat.dtype == np.float16 and feat.shape == (30, 40, 8)  # 1/4 resolution
    assert not (out / "priors" / "masks" / "1.png").exists()  # priors every 2nd frame only
    pr = PriorsReader(out / "priors").read("2", 120, 160)
    assert pr.dim == 8 and pr.confidence is not None
    t = read_text_embeddings(out / "priors" / "text_embeddings.npz")
    assert t.names == vocabulary() and t.embeddings.shape == (len(vocabulary()), 8)
    gt = read_ground_truth(out)
    assert gt.names == CLASSES and len(gt.points) > 1000
    assert set(np.unique(gt.semantic)) <= set(range(len(CLASSES)))
    stuff_ids = {CLASSES.index(c) for c in ("wall", "floor", "ceiling")}
    for c in stuff_ids & set(gt.semantic.tolist()):  # a stuff class is one segment
        assert len(np.unique(gt.instance[gt.semantic == c])) == 1
    meta = json.loads((out / "scene.json").read_text())
    assert meta["summary"]["frames"] == 4


def test_deterministic_for_a_seed(tmp_path):
    a, b, c = tiny(tmp_path, "a"), tiny(tmp_path, "b"), tiny(tmp_path, "c", seed=2)
    for rel in ("depth/3.png", "priors/masks/2.png", "priors/features/2.npy", "pose/3.txt", "gt/points.ply"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / "depth/3.png").read_bytes() != (c / "depth/3.png").read_bytes()


def test_scenes_have_what_the_issue_asks():
    for kind, min_rooms in (("small", 1), ("room", 1), ("apartment", 3)):
        sc = build_scene(kind, 0)
        classes = [i.cls for i in sc.instances]
        assert len(sc.rooms) >= min_rooms
        assert {"wall", "floor", "ceiling"} <= set(classes)
        things = [c for c in classes if c not in ("wall", "floor", "ceiling")]
        assert classes.count("chair") >= 2  # several instances of a class
        assert any(i.touches and not i.stuff for i in sc.instances)  # objects that touch
        assert len(set(things)) >= 8
    apt = {i.cls for i in build_scene("apartment", 0).instances}
    assert {"bed", "toilet", "sink", "refrigerator", "bathtub", "desk", "counter"} <= apt


# -- noise models -------------------------------------------------------------------------------------
def block_map():
    """A 120x160 instance map: a wall (1), a floor (2), two touching chairs (3, 4), a small picture (5)."""
    m = np.ones((120, 160), np.int32)
    m[70:] = 2
    m[50:100, 30:60] = 3
    m[50:100, 60:90] = 4
    m[20:26, 120:126] = 5
    return m, {1: True, 2: True, 3: False, 4: False, 5: False}, {3: [4], 4: [3]}


def partition_equal(a, b):
    """Same partition up to relabelling."""
    pairs = set(zip(a.ravel().tolist(), b.ravel().tolist()))
    return len(pairs) == len(np.unique(a)) == len(np.unique(b))


def test_clean_masks_are_exact_with_random_ids():
    m, stuff, touch = block_map()
    rng = np.random.default_rng()
    a = noisy_masks(m, stuff, touch, NOISE_PRESETS["clean"], rng)
    b = noisy_masks(m, stuff, touch, NOISE_PRESETS["clean"], rng)
    assert partition_equal(a, m) and partition_equal(b, m)
    assert not np.array_equal(a, b)  # ids mean nothing across frames


def test_realistic_masks_over_and_under_segment():
    m, stuff, touch = block_map()
    rng = np.random.default_rng(5)
    merged = split = dropped = 0
    for _ in range(60):
        out = noisy_masks(m, stuff, touch, NOISE_PRESETS["realistic"], rng)
        c3, c4 = np.bincount(out[60:90, 35:55].ravel()).argmax(), np.bincount(out[60:90, 65:85].ravel()).argmax()
        merged += c3 == c4 and c3 != 0
        split += len(np.unique(out[:40])) > 1  # the wall's top band in several masks
        assert not partition_equal(out, m)  # boundaries always move
        # with boundaries and spurious blobs held still, is the small picture dropped?
        still = dataclasses.replace(NOISE_PRESETS["realistic"], boundary_px=0.0, spurious=0.0)
        dropped += np.all(noisy_masks(m, stuff, touch, still, rng)[20:26, 120:126] == 0)
    assert 5 < merged < 40 and split > 15 and 10 < dropped < 45
    harsh = [len(np.unique(noisy_masks(m, stuff, touch, NOISE_PRESETS["harsh"], rng))) for _ in range(30)]
    real = [len(np.unique(noisy_masks(m, stuff, touch, NOISE_PRESETS["realistic"], rng))) for _ in range(30)]
    assert np.mean(harsh) > np.mean(real)


def test_text_prototypes_have_designed_similarities():
    E = text_prototypes(64)
    V = vocabulary()
    s = lambda a, b: float(E[V.index(a)] @ E[V.index(b)])
    assert s("table", "desk") == pytest.approx(0.8, abs=0.05)
    assert s("cabinet", "bookshelf") == pytest.approx(0.7, abs=0.05)
    assert s("wall", "ceiling") == pytest.approx(0.75, abs=0.05)
    assert s("toilet", "window") == pytest.approx(0.2, abs=0.05)
    np.testing.assert_allclose(np.linalg.norm(E, axis=1), 1, atol=1e-5)


def test_features_clean_exact_and_realistic_noisy():
    from onlinepg_ti.synth.noise import _random_unit, modality_offset

    D = 128
    E = text_prototypes(D)
    m = np.zeros((30, 40), np.int32)
    m[:, :20], m[:, 20:] = 1, 2
    cls = {1: CLASSES.index("table"), 2: CLASSES.index("sofa")}
    rng = np.random.default_rng()
    inst = {k: _random_unit(rng, (), D) for k in (1, 2)}
    f, conf = noisy_features(m, cls, E, modality_offset(D), inst, NOISE_PRESETS["clean"], rng)
    np.testing.assert_allclose(f[5, 5].astype(np.float32), E[cls[1]], atol=2e-3)
    assert conf is None

    def as_class(drifts, c, scenes=12, views=15):
        """Fraction of the table's pixels classified as class c, over scenes (instance noise) and views."""
        out = []
        for _ in range(scenes):
            inst = {k: _random_unit(rng, (), D) for k in (1, 2)}
            for _ in range(views):
                f, conf = noisy_features(m, cls, E, modality_offset(D), inst, NOISE_PRESETS["realistic"], rng, drifts)
                assert conf.min() < 1 and conf.max() == 1
                assert f[5, 5].astype(np.float32) @ E[cls[1]] < 0.95  # the modality gap and noise are there
                pred = np.argmax(f.astype(np.float32).reshape(-1, D) @ E.T, 1).reshape(30, 40)
                out.append(np.mean(pred[:, 2:18] == c))
        return float(np.mean(out))

    right = as_class(None, cls[1])
    assert 0.6 < right < 0.99  # mostly right, sometimes confused (seen: ~0.92 at D = 64)
    # A drifted instance is seen as the other class far more often, and in every view alike, so fusing views
    # cannot average it away (table and desk are 0.8 similar: a 0.6 mix flips about half the pixels).
    desk = CLASSES.index("desk")
    assert as_class({1: (desk, 0.6)}, desk) > as_class(None, desk) + 0.2


def test_drifts_are_per_instance_and_deterministic():
    from onlinepg_ti.synth.noise import instance_drifts

    E = text_prototypes(32)
    cls = {i: i % 10 for i in range(1, 200)}
    a = instance_drifts(cls, E, NOISE_PRESETS["realistic"], np.random.default_rng(1))
    b = instance_drifts(cls, E, NOISE_PRESETS["realistic"], np.random.default_rng(1))
    assert a == b and 0.15 < len(a) / len(cls) < 0.35
    assert all(c2 != cls[m] and 0.35 <= w <= 0.65 for m, (c2, w) in a.items())
    assert instance_drifts(cls, E, NOISE_PRESETS["clean"], np.random.default_rng(1)) == {}


# -- the hard preset and the cluttered scene (issue 29) -----------------------------------------------
def test_cluttered_scene_has_rows_of_touching_objects_and_objects_on_objects():
    sc = build_scene("cluttered", 0)
    by_id = {i.id: i for i in sc.instances}
    classes = [i.cls for i in sc.instances]
    assert classes.count("chair") >= 6 and classes.count("bookshelf") >= 2 and classes.count("cabinet") >= 2
    # same-class neighbours that touch: the rows the issue asks for
    same = [(i.cls, by_id[j].cls) for i in sc.instances if not i.stuff for j in i.touches
            if j in by_id and by_id[j].cls == i.cls]
    assert {"chair", "bookshelf"} <= {a for a, _ in same}
    # objects on objects: a sink on the counter, monitors (otherfurniture: ScanNet-20 has no monitor) on desks
    on = {(i.cls, by_id[j].cls) for i in sc.instances for j in i.touches if j in by_id}
    assert {("sink", "counter"), ("otherfurniture", "desk")} <= on


def test_hard_masks_split_big_objects_in_parts_independently_per_view():
    m, stuff, touch = block_map()
    rng = np.random.default_rng(11)
    still = dict(boundary_px=0.0, spurious=0.0, merge_touching=0.0, drop_any=0.0, drop_small=0.0)
    hard = dataclasses.replace(NOISE_PRESETS["hard"], bleed_prob=0.0, **still)  # the splits alone
    real = dataclasses.replace(NOISE_PRESETS["realistic"], **still)
    parts = lambda out: len(np.unique(out[52:98, 32:58]))  # masks over the inside of chair 3
    h = [parts(noisy_masks(m, stuff, touch, hard, rng)) for _ in range(80)]
    r = [parts(noisy_masks(m, stuff, touch, real, rng)) for _ in range(80)]
    # chair 3 covers 7.8 % of the image: "big" for hard (3 %), and for realistic (6 %) too, but hard splits
    # about half the views, into up to 4 parts, and a view is split or not independently of the others
    split = np.mean(np.array(h) > 1)
    assert 0.3 < split < 0.85 and max(h) >= 3 and np.mean(h) > np.mean(r)


def test_bleed_grows_or_shrinks_a_mask_by_a_few_pixels():
    from onlinepg_ti.synth.noise import _bleed

    m, _, _ = block_map()
    model = dataclasses.replace(NOISE_PRESETS["clean"], bleed_px=3, bleed_prob=1.0)
    rng = np.random.default_rng(2)
    out = _bleed(m.astype(np.int64), model, rng)
    changed = out != m
    assert changed.any()
    # only pixels within bleed_px of a boundary move
    edge = np.zeros_like(m, bool)
    edge[:, 1:] |= m[:, 1:] != m[:, :-1]
    edge[1:] |= m[1:] != m[:-1]
    near = cv2.dilate(edge.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    assert not (changed & ~near).any()


def test_hard_features_mix_a_confusable_class_inside_objects_only():
    from onlinepg_ti.synth.noise import _random_unit, instance_mixes, modality_offset

    D = 128
    E = text_prototypes(D)
    cls = {i: CLASSES.index("table") for i in range(1, 400)}
    stuff = {i: i % 2 == 0 for i in cls}
    mixes = instance_mixes(cls, stuff, {}, E, NOISE_PRESETS["hard"], np.random.default_rng(0))
    assert mixes and all(not stuff[k] for k in mixes)
    assert 0.2 < len(mixes) / 200 < 0.5  # about mix_field of the objects
    assert instance_mixes(cls, stuff, {}, E, NOISE_PRESETS["realistic"], np.random.default_rng(0)) == {}
    # a mixed table reads as its partner over part of it, in some views more than in others
    m = np.ones((30, 40), np.int32)
    partner = next(iter(mixes.values()))
    rng = np.random.default_rng(3)
    inst = {1: _random_unit(rng, (), D)}
    share = []
    for _ in range(12):
        f, _ = noisy_features(m, {1: cls[1]}, E, modality_offset(D), inst, NOISE_PRESETS["hard"], rng,
                              None, {1: partner})
        pred = np.argmax(f.astype(np.float32).reshape(-1, D) @ E.T, 1)
        share.append(np.mean(pred == partner))
    assert max(share) > 0.2 and max(share) - min(share) > 0.1


def test_replica_camera_writes_its_intrinsics(tmp_path):
    out = tiny(tmp_path, "rep", camera="replica", width=0, height=0, frames=2)
    seq = open_sequence(out)
    K = seq.intrinsics if hasattr(seq, "intrinsics") else seq[0].intrinsics
    assert (K.width, K.height) == (640, 360) and K.fx == pytest.approx(320.0)
