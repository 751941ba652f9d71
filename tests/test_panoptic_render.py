"""Panoptic renders: the label transfer to the Gaussians and the semantic / instance images through the
rasterizer's feature path, on the plane of test_export.py whose labels are known (instance 0, "table", left of
x = 0.15; instance 1, "chair", right of it; no voxel beyond the grid)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from onlinepg_ti.cli import main
from test_export import GRID_X, PLANE_Z, SPLIT_X, VOX, _plane_run


@pytest.fixture(scope="module")
def plane_run(tmp_path_factory):
    return _plane_run(tmp_path_factory.mktemp("pano"))


def _column_x(u: np.ndarray, cam_x: float) -> np.ndarray:
    """World x on the plane seen at image column u from a camera at (cam_x, 0, 0) looking down +z (fx 60)."""
    return cam_x + (u - 31.5) / 60.0 * PLANE_Z


def test_gaussian_labels_are_their_voxels():
    from onlinepg_ti.render import gaussian_labels

    coords = np.array([[0, 0, 0], [1, 0, 0], [5, 5, 5]], np.int32)
    grid = {"coords": coords, "voxel_size": np.float64(0.1), "T": np.array([3, 4, -1], np.int32)}
    sem = np.array([7, 8, 9], np.int32)
    means = np.array([[0.05, 0.05, 0.05], [0.15, 0.02, 0.08], [0.25, 0.05, 0.05],  # in voxels 0, 1; next to 1
                      [0.55, 0.55, 0.55], [0.9, 0.9, 0.9]])  # in voxel 2 (no instance); far from all
    inst, cls = gaussian_labels(means, grid, sem)
    assert inst.tolist() == [3, 4, 4, -1, -1] and cls.tolist() == [7, 8, 8, 9, -1]


def test_panoptic_render_of_a_known_scene(plane_run, tmp_path, capsys):
    from onlinepg_ti.io.outputs import class_colors, instance_colors
    from onlinepg_ti.render import NO_LABEL

    out = tmp_path / "r"
    assert main(["render", str(plane_run), "--frame", "0", "--panoptic", "--out", str(out)]) == 0, \
        capsys.readouterr().err
    assert "labelled" in capsys.readouterr().out
    ins = cv2.imread(str(out / "0_instance.png"))[..., ::-1]
    sem = cv2.imread(str(out / "0_semantic.png"))[..., ::-1]
    assert ins.shape == (48, 64, 3) and sem.shape[0] == 48 and sem.shape[1] > 64  # the legend on the right
    x = _column_x(np.arange(64), 0.0)
    left = (x > GRID_X[0] + VOX) & (x < SPLIT_X - VOX)
    right = (x > SPLIT_X + VOX) & (x < GRID_X[1] - VOX)
    off = (x < GRID_X[0] - 2 * VOX) | (x > GRID_X[1] + 2 * VOX)  # Gaussians there, but no voxel: no label
    rows = slice(6, 42)  # the grid spans y in [-0.5, 0.5): every row of this view
    ic, cc = instance_colors(np.array([0, 1])), class_colors(np.array([1, 2]))  # instances; "table", "chair"
    assert (ins[rows][:, left] == ic[0]).all() and (ins[rows][:, right] == ic[1]).all()
    assert (ins[rows][:, off] == NO_LABEL).all() and off.any()
    assert (sem[rows, :64][:, left] == cc[0]).all() and (sem[rows, :64][:, right] == cc[1]).all()
    legend = sem[:, 64:].reshape(-1, 3)
    for c in cc:  # a swatch of each class shown, none of the class not shown ("wall")
        assert (legend == c).all(1).sum() > 20
    assert not (legend == class_colors(np.array([0]))[0]).all(1).any()


def test_panoptic_render_from_a_pose_file(plane_run, tmp_path, capsys):
    from onlinepg_ti.io.outputs import instance_colors

    P = np.eye(4)
    P[0, 3] = 0.45  # a camera no frame of the sequence had
    (tmp_path / "novel.txt").write_text("\n".join(" ".join(map(str, r)) for r in P))
    out = tmp_path / "r"
    assert main(["render", str(plane_run), "--pose", str(tmp_path / "novel.txt"), "--panoptic", "--out", str(out)]) == 0
    assert "novel view" in capsys.readouterr().out
    ins = cv2.imread(str(out / "pose_novel_instance.png"))[..., ::-1]
    x = _column_x(np.arange(64), 0.45)
    ic = instance_colors(np.array([0, 1]))
    left, right = (x > GRID_X[0] + VOX) & (x < SPLIT_X - VOX), (x > SPLIT_X + VOX) & (x < GRID_X[1] - VOX)
    assert left.any() and right.any()
    assert (ins[10:38][:, left] == ic[0]).all() and (ins[10:38][:, right] == ic[1]).all()
    assert (out / "pose_novel_rgb.png").exists()
    bad = tmp_path / "bad.txt"
    bad.write_text("1 0 0\n0 1 0\n")
    assert main(["render", str(plane_run), "--pose", str(bad)]) == 2
    assert "bad.txt" in capsys.readouterr().err
    assert main(["render", str(plane_run)]) == 2
    assert "--frame" in capsys.readouterr().err


def test_label_passes_agree(plane_run, monkeypatch):
    """Labels composited one channel per pass give the same image as all in one pass."""
    from onlinepg_ti import backend, render
    from onlinepg_ti.io.gaussian_ply import read_gaussian_ply
    from onlinepg_ti.raster.rasterizer import Camera, RasterConfig, Rasterizer
    from onlinepg_ti.io.frame import Intrinsics

    backend.init("cpu")
    g = read_gaussian_ply(plane_run / "map.ply")
    rng = np.random.default_rng()
    seed = int(rng.integers(1 << 31))
    labels = np.random.default_rng(seed).integers(-1, 5, len(g)).astype(np.int32)  # salt: many label edges
    ras = Rasterizer(RasterConfig())
    cam = Camera.from_intrinsics(np.eye(4), Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48))
    one = render.render_labels(ras, g, cam, labels)
    monkeypatch.setattr(render, "LABEL_CHANNELS", 1)
    assert np.array_equal(render.render_labels(ras, g, cam, labels), one), f"seed {seed}"
    assert set(np.unique(one)) <= set(range(-1, 5)) and (one >= 0).mean() > 0.9, f"seed {seed}"
