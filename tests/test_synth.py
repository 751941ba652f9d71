"""The synthetic benchmark: layout per DATA.md, determinism, and the noise models doing what they claim."""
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
