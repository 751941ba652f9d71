"""Tiny generated datasets in every layout of docs/data.md (a few 8x6 frames each), a scene rewritten from the ScanNet
layout into the others (`relayout`), and constructed voxel grids."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from onlinepg_ti.panoptic.grids import LocalGrid

W, H = 8, 6


def frame_images(i: int, w: int = W, h: int = H):
    rgb = np.full((h, w, 3), 10 * i, np.uint8)
    rgb[..., 1] = 100
    rgb[..., 2] = 200  # distinguishes RGB from BGR
    depth_m = np.full((h, w), 1.0 + 0.1 * i, np.float32)
    depth_m[0, 0] = 0  # one invalid pixel
    return rgb, depth_m


def pose_of(i: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (0.1 * i, 0.0, 0.0)
    return T


def write_scannet(root: Path, n: int = 4, sub: str = "", color_size=(W, H), bad_pose: int = -1) -> Path:
    base = root / sub if sub else root
    for d in ("color", "depth", "pose", "intrinsic"):
        (base / d).mkdir(parents=True, exist_ok=True)
    K = np.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = 5.0, 5.0, 3.5, 2.5
    np.savetxt(base / "intrinsic" / "intrinsic_depth.txt", K)
    for i in range(n):
        rgb, d = frame_images(i)
        cv2.imwrite(str(base / "color" / f"{i}.jpg"), cv2.resize(rgb, color_size)[..., ::-1])
        cv2.imwrite(str(base / "depth" / f"{i}.png"), np.round(d * 1000).astype(np.uint16))
        P = pose_of(i)
        if i == bad_pose:
            P = np.full((4, 4), -np.inf)
        np.savetxt(base / "pose" / f"{i}.txt", P)
    return root


def write_replica(root: Path, n: int = 3, cam_in_parent: bool = False, scale: float = 6553.5) -> Path:
    (root / "results").mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(n):
        rgb, d = frame_images(i)
        cv2.imwrite(str(root / "results" / f"frame{i:06d}.jpg"), rgb[..., ::-1])
        cv2.imwrite(str(root / "results" / f"depth{i:06d}.png"), np.round(d * scale).astype(np.uint16))
        rows.append(pose_of(i))
    cam = {"w": W, "h": H, "fx": 6.0, "fy": 6.0, "cx": 3.5, "cy": 2.5, "scale": scale}
    _replica_meta(root, rows, cam, root.parent if cam_in_parent else root)
    return root


def _replica_meta(root: Path, poses, cam: dict, cam_dir: Path) -> None:
    """Replica's trajectory (one flattened 4x4 pose per line) and camera file."""
    np.savetxt(root / "traj.txt", np.array([P.reshape(-1) for P in poses]))
    (cam_dir / "cam_params.json").write_text(json.dumps({"camera": cam}))


def write_redwood(root: Path, n: int = 3, color_dir: str = "image") -> Path:
    (root / color_dir).mkdir(parents=True, exist_ok=True)
    (root / "depth").mkdir(parents=True, exist_ok=True)
    for i in range(n):
        rgb, d = frame_images(i)
        cv2.imwrite(str(root / color_dir / f"{i:05d}.jpg"), rgb[..., ::-1])
        cv2.imwrite(str(root / "depth" / f"{i:05d}.png"), np.round(d * 1000).astype(np.uint16))
    _redwood_meta(root, [pose_of(i) for i in range(n)], W, H, (7.0, 8.0, 3.5, 2.5))
    return root


def _redwood_meta(root: Path, poses, w: int, h: int, fxfycxcy) -> None:
    """Redwood's trajectory.log (a 'i i i+1' line, then the 4x4 pose) and camera_intrinsic.json
    (column-major K)."""
    lines = []
    for i, P in enumerate(poses):
        lines += [f"{i} {i} {i + 1}"] + [" ".join(f"{v:.9f}" for v in row) for row in P]
    (root / "trajectory.log").write_text("\n".join(lines) + "\n")
    fx, fy, cx, cy = fxfycxcy
    intr = {"width": w, "height": h, "intrinsic_matrix": [fx, 0, 0, 0, fy, 0, cx, cy, 1]}
    (root / "camera_intrinsic.json").write_text(json.dumps(intr))


def write_tum(root: Path, n: int = 4) -> Path:
    (root / "rgb").mkdir(parents=True, exist_ok=True)
    (root / "depth").mkdir(parents=True, exist_ok=True)
    rgb_stamps, depth_stamps, gt_rows = [], [], []
    for i in range(n):
        t = 100.0 + i * 0.1
        rgb, d = frame_images(i)
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), rgb[..., ::-1])
        cv2.imwrite(str(root / "depth" / f"{t + 0.005:.6f}.png"), np.round(d * 5000).astype(np.uint16))
        rgb_stamps.append(f"{t:.6f}")
        depth_stamps.append(f"{t + 0.005:.6f}")
        # 90 degrees about z: q = (0, 0, sin 45, cos 45)
        gt_rows.append(f"{t + 0.003:.6f} {0.1 * i} 0 0 0 0 0.7071068 0.7071068")
    _tum_lists(root, rgb_stamps, depth_stamps, gt_rows)
    return root


def _tum_lists(root: Path, rgb_stamps, depth_stamps, gt_rows) -> None:
    """TUM's rgb.txt and depth.txt (stamp, then rgb/STAMP.png or depth/STAMP.png) and groundtruth.txt
    (rows 'stamp tx ty tz qx qy qz qw')."""
    for name, rows in (("rgb", [f"{t} rgb/{t}.png" for t in rgb_stamps]),
                       ("depth", [f"{t} depth/{t}.png" for t in depth_stamps]),
                       ("groundtruth", gt_rows)):
        head = "# timestamp tx ty tz qx qy qz qw" if name == "groundtruth" else f"# {name}"
        (root / f"{name}.txt").write_text("\n".join([head, *rows]) + "\n")


def relayout(src: Path, dst: Path, fmt: str) -> Path:
    """The ScanNet-layout scene ``src`` (a synthetic one: priors and GT) rewritten in the ``fmt`` layout of
    docs/data.md (``replica``, ``redwood`` or ``tum``): the same images, depths (in that layout's scale) and
    poses, the priors renamed to that layout's file stems, the GT copied. TUM carries no intrinsics: pass
    ``tum_intrinsics(src)`` as ``--intrinsics``."""
    import shutil

    from scipy.spatial.transform import Rotation

    n = len(list((src / "color").glob("*.jpg")))
    K = np.loadtxt(src / "intrinsic" / "intrinsic_depth.txt")
    stems, poses = [], [np.loadtxt(src / "pose" / f"{i}.txt") for i in range(n)]
    depth = lambda i: cv2.imread(str(src / "depth" / f"{i}.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000
    h, w = depth(0).shape
    if fmt == "replica":
        (dst / "results").mkdir(parents=True)
        for i in range(n):
            shutil.copy(src / "color" / f"{i}.jpg", dst / "results" / f"frame{i:06d}.jpg")
            cv2.imwrite(str(dst / "results" / f"depth{i:06d}.png"), np.round(depth(i) * 6553.5).astype(np.uint16))
            stems.append(f"frame{i:06d}")
        cam = {"w": w, "h": h, "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "scale": 6553.5}
        _replica_meta(dst, poses, cam, dst)
    elif fmt == "redwood":
        (dst / "image").mkdir(parents=True)
        (dst / "depth").mkdir()
        for i in range(n):
            shutil.copy(src / "color" / f"{i}.jpg", dst / "image" / f"{i:05d}.jpg")
            shutil.copy(src / "depth" / f"{i}.png", dst / "depth" / f"{i:05d}.png")  # millimetres in both
            stems.append(f"{i:05d}")
        _redwood_meta(dst, poses, w, h, tum_intrinsics(src))
    elif fmt == "tum":
        (dst / "rgb").mkdir(parents=True)
        (dst / "depth").mkdir()
        depth_stamps, gt_rows = [], []
        for i, P in enumerate(poses):
            t = f"{1305031102.0 + i / 30:.6f}"  # TUM's stems are timestamps, dots included
            td = f"{1305031102.0 + i / 30 + 0.004:.6f}"
            cv2.imwrite(str(dst / "rgb" / f"{t}.png"), cv2.imread(str(src / "color" / f"{i}.jpg")))
            cv2.imwrite(str(dst / "depth" / f"{td}.png"), np.round(depth(i) * 5000).astype(np.uint16))
            stems.append(t)
            depth_stamps.append(td)
            q = Rotation.from_matrix(P[:3, :3]).as_quat()  # x y z w, TUM's order
            gt_rows.append(f"{1305031102.0 + i / 30 + 0.002:.6f} " + " ".join(f"{v:.9f}" for v in [*P[:3, 3], *q]))
        _tum_lists(dst, stems, depth_stamps, gt_rows)
    else:
        raise ValueError(fmt)
    for sub in ("masks", "features", "confidence"):
        if (src / "priors" / sub).is_dir():
            (dst / "priors" / sub).mkdir(parents=True)
            for f in (src / "priors" / sub).iterdir():
                shutil.copy(f, dst / "priors" / sub / f"{stems[int(f.stem)]}{f.suffix}")
    shutil.copy(src / "priors" / "text_embeddings.npz", dst / "priors" / "text_embeddings.npz")
    shutil.copytree(src / "gt", dst / "gt")
    return dst


def tum_intrinsics(src: Path) -> list:
    """fx fy cx cy of the ScanNet-layout scene ``src`` (what a TUM copy of it needs as ``--intrinsics``)."""
    K = np.loadtxt(src / "intrinsic" / "intrinsic_depth.txt")
    return [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]


def run_cli(args, capsys):
    """Run ``onlinepg-ti ARGS`` in-process: (exit code, stdout, stderr)."""
    from onlinepg_ti.cli import main

    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def constructed_grid(parts, D=16, C=1.0, K=1.0):
    """parts: (voxel key range, local instance id or -1, feature axis) -> LocalGrid with sorted keys."""
    keys, T, F, Kl = [], [], [], []
    for rng_, inst, f, *k in parts:
        kk = np.asarray(list(rng_), np.int64)
        keys.append(kk)
        T.append(np.full(len(kk), inst, np.int32))
        e = np.zeros((len(kk), D), np.float32)
        e[:, f] = 1.0
        F.append(e)
        Kl.append(np.full(len(kk), k[0] if k else K, np.float32))
    keys, T, F, Kl = (np.concatenate(a) for a in (keys, T, F, Kl))
    o = np.argsort(keys)
    return LocalGrid(0.03, keys[o], F[o].astype(np.float16), np.full(len(keys), C, np.float32), T[o],
                     np.where(T[o] >= 0, Kl[o], 0).astype(np.float32))


def whole_outputs(out) -> None:
    """Every output present in ``out`` reads back whole (a torn file fails to parse)."""
    import yaml

    for f in Path(out).iterdir():
        if f.suffix == ".npz":
            with np.load(f) as z:
                for k in z.files:
                    z[k]
        elif f.suffix == ".json":
            json.loads(f.read_text())
        elif f.suffix == ".yaml":
            yaml.safe_load(f.read_text())
