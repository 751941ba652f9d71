"""Every layout of docs/data.md on tiny generated fixtures, and on the real frames in ../shared/data."""
import logging

import numpy as np
import pytest

from conftest import shared_scene
from fixtures import H, W, pose_of, write_redwood, write_replica, write_scannet, write_tum
from onlinepg_ti.errors import DataError
from onlinepg_ti.io import detect_format, open_sequence


def check_frame(f, i):
    assert f.rgb.dtype == np.uint8 and f.rgb.shape == (H, W, 3)
    assert f.depth.dtype == np.float32 and f.depth.shape == (H, W)
    assert f.depth[0, 0] == 0  # invalid stays 0
    assert f.depth[1, 1] == pytest.approx(1.0 + 0.1 * i, abs=1e-3)
    assert f.pose.dtype == np.float64 and f.pose.shape == (4, 4)


@pytest.mark.parametrize("sub", ["", "frames"])
def test_scannet(tmp_path, sub):
    root = write_scannet(tmp_path / "scene0000_00", sub=sub)
    assert detect_format(root) == "scannet"
    seq = open_sequence(root)
    assert len(seq) == 4 and seq.stems == ["0", "1", "2", "3"]
    frames = list(seq)
    for i, f in enumerate(frames):
        check_frame(f, i)
        np.testing.assert_allclose(f.pose, pose_of(i))
    assert (seq.intrinsics.fx, seq.intrinsics.cx, seq.intrinsics.width) == (5.0, 3.5, W)
    np.testing.assert_allclose(frames[0].rgb[2, 2], (0, 100, 200), atol=8)  # RGB order (JPEG is lossy)


def test_scannet_colour_is_resized_to_depth(tmp_path):
    root = write_scannet(tmp_path / "s", color_size=(16, 12))
    f = open_sequence(root).load(1)
    assert f.rgb.shape == (H, W, 3) and f.intrinsics.width == W


def test_scannet_inf_pose_is_skipped_with_warning(tmp_path, caplog):
    root = write_scannet(tmp_path / "s", bad_pose=2)
    seq = open_sequence(root)
    assert seq.valid_pose_count() == 3
    with caplog.at_level(logging.WARNING, logger="onlinepg_ti"):
        stems = [f.stem for f in seq]
    assert stems == ["0", "1", "3"]
    assert "pose is missing or not finite" in caplog.text and "2.txt" in caplog.text


def test_truncated_depth_is_skipped_and_named(tmp_path, caplog):
    root = write_scannet(tmp_path / "s")
    p = root / "depth" / "1.png"
    p.write_bytes(p.read_bytes()[:20])
    seq = open_sequence(root)
    with pytest.raises(DataError, match="1.png"):
        seq.load(1)
    with caplog.at_level(logging.WARNING, logger="onlinepg_ti"):
        assert [f.stem for f in seq] == ["0", "2", "3"]


def test_missing_colour_named(tmp_path):
    root = write_scannet(tmp_path / "s")
    (root / "color" / "2.jpg").unlink()
    with pytest.raises(DataError, match="2.jpg.*not found"):
        open_sequence(root).load(2)


def test_stride_and_max_frames(tmp_path):
    root = write_scannet(tmp_path / "s", n=7)
    assert open_sequence(root, stride=2).stems == ["0", "2", "4", "6"]
    assert open_sequence(root, stride=2, max_frames=2).stems == ["0", "2"]
    assert open_sequence(write_replica(tmp_path / "r", n=5), stride=3).stems == ["frame000000", "frame000003"]
    assert open_sequence(write_tum(tmp_path / "t", n=5), max_frames=2).stems[-1].startswith("100.1")


@pytest.mark.parametrize("in_parent", [False, True])
def test_replica(tmp_path, in_parent):
    root = write_replica(tmp_path / "room0", cam_in_parent=in_parent)
    assert detect_format(root) == "replica"
    seq = open_sequence(root)
    assert len(seq) == 3 and seq.intrinsics.fx == 6.0 and seq.depth_scale == 6553.5
    for i, f in enumerate(seq):
        check_frame(f, i)
        np.testing.assert_allclose(f.pose, pose_of(i))


def test_replica_default_intrinsics(tmp_path):
    root = write_replica(tmp_path / "a" / "room0")
    (root / "cam_params.json").unlink()
    seq = open_sequence(root)
    K = seq.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (600, 600, 599.5, 339.5, 1200, 680)
    # depth images are 8x6: intrinsics are rescaled to the depth resolution
    f = seq.load(0)
    assert f.intrinsics.width == W and f.intrinsics.fx == pytest.approx(600 * W / 1200)


@pytest.mark.parametrize("cdir", ["image", "color"])
def test_redwood(tmp_path, cdir):
    root = write_redwood(tmp_path / "r", color_dir=cdir)
    assert detect_format(root) == "redwood"
    seq = open_sequence(root)
    K = seq.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy) == (7.0, 8.0, 3.5, 2.5)  # column-major matrix read right
    for i, f in enumerate(seq):
        check_frame(f, i)
        np.testing.assert_allclose(f.pose, pose_of(i))


def test_a_depth_image_of_another_size_is_skipped_and_named(tmp_path, caplog):
    """One camera per sequence: a frame whose depth differs in size from the others is broken (the sequence's
    size is the most common of the first three, so a broken frame 0 does not set it)."""
    import cv2

    for bad in (0, 2):
        root = write_scannet(tmp_path / f"s{bad}")
        d = cv2.imread(str(root / "depth" / f"{bad}.png"), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(root / "depth" / f"{bad}.png"), cv2.resize(d, (2 * W, 2 * H), interpolation=cv2.INTER_NEAREST))
        seq = open_sequence(root)
        assert seq.intrinsics.width == W
        with caplog.at_level(logging.WARNING, logger="onlinepg_ti"):
            assert [f.stem for f in seq] == [s for s in ("0", "1", "2", "3") if s != str(bad)]
        assert f"{bad}.png" in caplog.text and "differs from the sequence" in caplog.text


@pytest.mark.parametrize("key, value", [("fx", float("nan")), ("w", 0), ("scale", float("inf"))])
def test_replica_bad_camera_values_named(tmp_path, key, value):
    import json

    root = write_replica(tmp_path / "r")
    cam = json.loads((root / "cam_params.json").read_text())
    cam["camera"][key] = value
    (root / "cam_params.json").write_text(json.dumps(cam))
    with pytest.raises(DataError, match="cam_params.json"):
        open_sequence(root)


@pytest.mark.parametrize("name", ["pose/1.txt", "intrinsic/intrinsic_depth.txt"])
def test_a_directory_in_place_of_a_text_file_is_named(tmp_path, caplog, name):
    root = write_scannet(tmp_path / "s")
    (root / name).unlink()
    (root / name).mkdir()
    if name.startswith("pose"):
        with caplog.at_level(logging.WARNING, logger="onlinepg_ti"):
            assert [f.stem for f in open_sequence(root)] == ["0", "2", "3"]
        assert "1.txt" in caplog.text
    else:
        with pytest.raises(DataError, match="intrinsic_depth.txt: file is a directory"):
            open_sequence(root)


def test_tum_frames_without_depth_are_said(tmp_path, caplog):
    root = write_tum(tmp_path / "rgbd_dataset_freiburg1_xyz")
    lines = (root / "depth.txt").read_text().splitlines()
    (root / "depth.txt").write_text("\n".join(lines[:-1]) + "\n")  # the last depth entry cut off
    with caplog.at_level(logging.WARNING, logger="onlinepg_ti"):
        assert len(open_sequence(root)) == 3
    assert "rgb.txt: 1 of 4 colour frames have no depth" in caplog.text and "depth.txt" in caplog.text


def test_redwood_bad_log_named(tmp_path):
    root = write_redwood(tmp_path / "r")
    (root / "trajectory.log").write_text("0 0 1\n1 0 0\n")
    with pytest.raises(DataError, match="trajectory.log"):
        open_sequence(root)


def test_tum(tmp_path):
    root = write_tum(tmp_path / "rgbd_dataset_freiburg1_xyz")
    assert detect_format(root) == "tum"
    seq = open_sequence(root)
    assert len(seq) == 4
    assert seq.intrinsics.fx == pytest.approx(517.3)  # fr1 default from the folder name
    f = seq.load(2)
    check_frame(f, 2)
    R = f.pose[:3, :3]
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-6)  # 90 degrees about z
    np.testing.assert_allclose(f.pose[:3, 3], [0.2, 0, 0])


def test_tum_given_intrinsics(tmp_path):
    root = write_tum(tmp_path / "mine")
    seq = open_sequence(root, intrinsics=[400, 401, 3, 2])
    assert (seq.intrinsics.fx, seq.intrinsics.fy) == (400, 401)


def test_unknown_layout_is_clear(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(DataError, match="unknown layout"):
        detect_format(tmp_path / "x")
    with pytest.raises(DataError, match="not a folder"):
        detect_format(tmp_path / "missing")


def test_forced_format(tmp_path):
    root = write_scannet(tmp_path / "s")
    assert open_sequence(root, format="scannet").format == "scannet"
    with pytest.raises(DataError):
        open_sequence(root, format="replica")


# -- the real frames ----------------------------------------------------------------------------------
def test_real_redwood_livingroom():
    root = shared_scene("redwood-livingroom1-micro")
    seq = open_sequence(root)
    assert seq.format == "redwood" and len(seq) == 211
    K = seq.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (525, 525, 319.5, 239.5, 640, 480)
    f0 = seq.load(0)
    np.testing.assert_allclose(f0.pose, np.eye(4), atol=1e-6)  # frame 0 is the identity
    assert f0.rgb.shape == (480, 640, 3) and 0.3 < np.median(f0.depth[f0.depth > 0]) < 6
    assert len(open_sequence(root, stride=10, max_frames=5)) == 5


def test_real_redwood_rgbd5():
    root = shared_scene("redwood-rgbd-5")
    seq = open_sequence(root)
    assert seq.format == "redwood" and len(seq) == 5
    frames = list(seq)
    assert len(frames) == 5 and all(np.isfinite(f.pose).all() for f in frames)


def test_real_other_formats_depth_scales():
    """The single TUM frame in other_formats reads with TUM's scale 5000 (metres in a sane range)."""
    from onlinepg_ti.io.frame import read_depth

    root = shared_scene("redwood-rgbd-5") / "other_formats"
    if not (root / "TUM_depth.png").exists():
        pytest.skip("other_formats/TUM_depth.png absent")
    d = read_depth(root / "TUM_depth.png", 5000.0)
    assert 0.3 < np.median(d[d > 0]) < 8


def test_prefetched_frames_and_priors_are_the_ones_read_in_place(clean_small, tmp_path):
    """``Readers.prefetch`` reads a keyframe and its priors on a thread while the caller works: the frame and
    priors it hands over are the files' own, and a bad prior file it met raises its DataError (naming the
    file) only when the caller asks for those priors, as a read in place would."""
    import shutil

    from onlinepg_ti.config import load_config
    from onlinepg_ti.pipeline.records import RunLog
    from onlinepg_ti.pipeline.stages import Readers

    scene = tmp_path / "scene"
    shutil.copytree(clean_small, scene)
    rd = Readers(str(scene), load_config(), tmp_path)
    i, j = 5, 10  # frames with priors
    log = RunLog()
    want = rd.frame(i, "keyframe", log)
    want_pri = rd.read_priors(want, log)
    bad = scene / "priors" / "features" / f"{rd.seq.refs[j].stem}.npy"
    bad.write_bytes(b"not a numpy file")
    rd.prefetch(i)
    rd.prefetch(j)
    for ahead in rd._ahead.values():
        ahead.result()  # both read: frame i's files can go, its frame was read ahead
    rd.seq.refs[i].depth.rename(tmp_path / "gone.png")
    got = rd.frame(i, "keyframe", log)
    got_pri = rd.read_priors(got, log)
    assert got is not want and np.array_equal(got.rgb, want.rgb) and np.array_equal(got.depth, want.depth)
    assert np.array_equal(got_pri.masks, want_pri.masks) and np.array_equal(got_pri.features, want_pri.features)
    frame_j = rd.frame(j, "keyframe", log)  # the frame itself is fine
    assert frame_j is not None and frame_j.index == j
    with pytest.raises(DataError, match=bad.name):
        rd.read_priors(frame_j, log)
    assert not log.degraded and not rd._ahead
    rd.close()
