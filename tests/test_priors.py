"""The priors reader (docs/data.md): every accepted form, and a clear error naming the file for each bad one."""
import cv2
import numpy as np
import pytest

from onlinepg_ti.errors import DataError
from onlinepg_ti.io.priors import PriorsReader, read_text_embeddings

H, W = 12, 16


def make_priors(root, stem="0", mask_dtype=np.uint16, feat=None, conf=None, mask_size=(W, H)):
    (root / "masks").mkdir(parents=True, exist_ok=True)
    (root / "features").mkdir(parents=True, exist_ok=True)
    m = np.zeros((H, W), mask_dtype)
    m[:, :8] = 3
    m[:, 8:] = 700 if mask_dtype == np.uint16 else 7
    cv2.imwrite(str(root / "masks" / f"{stem}.png"), cv2.resize(m, mask_size, interpolation=cv2.INTER_NEAREST))
    if feat is None:
        feat = np.random.default_rng(0).standard_normal((3, 4, 5)).astype(np.float16)
    if feat is not False:
        np.save(root / "features" / f"{stem}.npy", feat)
    if conf is not None:
        (root / "confidence").mkdir(exist_ok=True)
        np.save(root / "confidence" / f"{stem}.npy", conf)
    return root


def test_dense_features_and_masks(tmp_path):
    r = PriorsReader(make_priors(tmp_path))
    p = r.read("0", H, W)
    assert p.masks.shape == (H, W) and set(np.unique(p.masks)) == {3, 700}
    assert p.features.shape == (3, 4, 5) and p.features.dtype == np.float32 and p.dim == 5
    table, conf, cell = p.pixel_lookup(np.array([0, 11]), np.array([0, 15]), H, W)
    assert cell.tolist() == [0, 11] and conf.tolist() == [1, 1]  # (0,0) -> cell 0; (11,15) -> (2,3)
    np.testing.assert_allclose(table[cell[1]], p.features[2, 3])


def test_uint8_masks_and_nearest_resize(tmp_path):
    r = PriorsReader(make_priors(tmp_path, mask_dtype=np.uint8, mask_size=(32, 24)))
    m = r.read("0", H, W).masks
    assert m.shape == (H, W) and set(np.unique(m)) == {3, 7}  # nearest: no blended ids


def test_per_mask_features(tmp_path):
    make_priors(tmp_path, feat=False)
    np.savez(tmp_path / "features" / "0.npz", mask_ids=np.array([700, 3]),
             mask_features=np.array([[1, 0], [0, 1]], np.float32))
    p = PriorsReader(tmp_path).read("0", H, W)
    assert p.dim == 2 and p.features is None
    table, conf, cell = p.pixel_lookup(np.array([0, 0]), np.array([0, 12]), H, W)
    np.testing.assert_allclose(table[cell], [[0, 1], [1, 0]])  # id 3 on the left, 700 on the right
    assert conf.tolist() == [1, 1]


def test_confidence(tmp_path):
    conf = np.full((6, 8), 0.5, np.float32)
    p = PriorsReader(make_priors(tmp_path, conf=conf)).read("0", H, W)
    _, c, _ = p.pixel_lookup(np.array([3]), np.array([3]), H, W)
    assert c.tolist() == [0.5]


def test_missing_priors_is_none(tmp_path):
    r = PriorsReader(make_priors(tmp_path))
    assert r.read("42", H, W) is None and not r.has("42") and r.has("0")


@pytest.mark.parametrize("case, words", [
    ("nan", "NaN"),
    ("shape2d", r"shape \(h, w, D\)"),
    ("aspect", "does not cover"),
    ("truncated", "could not read"),
    ("int", "float16 or float32"),
])
def test_bad_features_named(tmp_path, case, words):
    feat = np.random.default_rng(0).standard_normal((3, 4, 5)).astype(np.float32)
    if case == "nan":
        feat[1, 1, 1] = np.nan
    elif case == "shape2d":
        feat = feat[..., 0]
    elif case == "aspect":
        feat = np.zeros((4, 4, 5), np.float32)
    elif case == "int":
        feat = np.zeros((3, 4, 5), np.int32)
    make_priors(tmp_path, feat=feat)
    path = tmp_path / "features" / "0.npy"
    if case == "truncated":
        path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(DataError, match=words) as exc:
        PriorsReader(tmp_path).read("0", H, W)
    assert str(path) in str(exc.value)


def test_dimension_change_between_frames(tmp_path):
    make_priors(tmp_path, stem="0")
    make_priors(tmp_path, stem="1", feat=np.zeros((3, 4, 6), np.float16))
    r = PriorsReader(tmp_path)
    r.read("0", H, W)
    with pytest.raises(DataError, match="dimension 6 differs from 5") as exc:
        r.read("1", H, W)
    assert "1.npy" in str(exc.value)


def test_bad_mask_named(tmp_path):
    make_priors(tmp_path)
    cv2.imwrite(str(tmp_path / "masks" / "0.png"), np.zeros((H, W, 3), np.uint8))
    with pytest.raises(DataError, match="0.png.*single-channel"):
        PriorsReader(tmp_path).read("0", H, W)
    cv2.imwrite(str(tmp_path / "masks" / "0.png"), np.zeros((H, H), np.uint8))
    with pytest.raises(DataError, match="does not cover"):
        PriorsReader(tmp_path).read("0", H, W)


def test_bad_confidence_named(tmp_path):
    make_priors(tmp_path, conf=np.full((6, 8), 1.5, np.float32))
    with pytest.raises(DataError, match="confidence.*within"):
        PriorsReader(tmp_path).read("0", H, W)


def test_text_embeddings(tmp_path):
    np.savez(tmp_path / "t.npz", names=np.array(["chair", "office chair"]), embeddings=np.array([[3, 4], [1, 0]], np.float32))
    t = read_text_embeddings(tmp_path / "t.npz")
    np.testing.assert_allclose(t.embeddings[0], [0.6, 0.8])
    assert t.index("Office_Chair") == 1 and t.index("sofa") is None
    np.savez(tmp_path / "bad.npz", names=np.array(["a"]), embeddings=np.zeros((2, 3), np.float32))
    with pytest.raises(DataError, match="bad.npz"):
        read_text_embeddings(tmp_path / "bad.npz")
