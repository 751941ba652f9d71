"""``onlinepg-ti synth``: render a procedural scene into the ScanNet layout, with priors and ground truth.

Output (docs/data.md): ``color/<i>.jpg``, ``depth/<i>.png`` (uint16 mm), ``pose/<i>.txt``, ``intrinsic/``,
``priors/{masks,features,confidence}/<i>.*`` for every ``prior_every``-th frame, ``priors/text_embeddings.npz``,
``gt/points.ply`` + ``gt/labels.json``, and ``scene.json`` (the primitives, for inspection).
"""
from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from ..io.atomic import atomic_path, atomic_write_text
from ..io.frame import Intrinsics
from ..io.groundtruth import write_points_gt
from ..labels import STUFF_CLASSES
from .noise import FEATURE_DOWNSAMPLE, NOISE_PRESETS, _random_unit, instance_drifts, modality_offset, \
    instance_mixes, noisy_features, noisy_masks, text_prototypes, vocabulary
from .render import NO_HIT, raycast, shade_points
from .scene import CLASSES, DEFAULT_FRAMES, build_scene
from .trajectory import make_trajectory

log = logging.getLogger("onlinepg_ti")

# ScanNet scene0000's depth intrinsics at 640x480.
SCANNET_K = Intrinsics(577.59, 578.73, 318.91, 242.68, 640, 480)
# Replica's renders (1200x680, 90 degrees across) as the outside Replica scenes come: 640x360.
REPLICA_K = Intrinsics(600.0, 600.0, 599.5, 339.5, 1200, 680).scaled(640, 360)
CAMERAS = {"scannet": SCANNET_K, "replica": REPLICA_K}
GT_VOXEL = 0.02  # GT point spacing (m)
GT_PIXEL_STEP = 3  # GT points come from every 3rd pixel of every frame, then a 2 cm grid
MAX_SENSOR_DEPTH = 8.0


@dataclass
class SynthOptions:
    scene: str = "room"
    noise: str = "realistic"
    seed: int = 0
    frames: int = 0  # 0 = the scene's default
    dim: int = 512
    prior_every: int = 20
    width: int = 0  # 0 = the camera's own size
    height: int = 0
    camera: str = "scannet"  # scannet (640x480, 58 degrees across) or replica (640x360, 90 degrees)
    gt_from: str = "keyframes"  # keyframes: GT = surfaces seen by the frames with priors; all: by every frame


def depth_noise(depth: np.ndarray, normal_dot: np.ndarray, rng: np.random.Generator, clean: bool) -> np.ndarray:
    """Kinect-like axial noise sigma(z) = 1.2 mm + 1.9 mm (z - 0.4)^2, grazing-angle dropouts, mm quantisation."""
    d = depth.copy()
    if not clean:
        sigma = 0.0012 + 0.0019 * (d - 0.4) ** 2
        d = d + rng.standard_normal(d.shape).astype(np.float32) * sigma
        grazing = (normal_dot < 0.12) & (rng.random(d.shape) < 0.5)
        d[grazing] = 0
        d[rng.random(d.shape) < 0.002] = 0
    d[(depth >= MAX_SENSOR_DEPTH) | (depth <= 0)] = 0
    return np.round(d * 1000.0).clip(0, 65535).astype(np.uint16)


def synthesize(out: os.PathLike | str, opts: SynthOptions, progress: Optional[Callable[[int, int], None]] = None) -> dict:
    """Write a synthetic scene to ``out``; returns a summary dict. Deterministic for ``opts.seed``."""
    import cv2

    if opts.gt_from not in ("keyframes", "all"):
        raise ValueError(f"gt_from must be 'keyframes' or 'all', got {opts.gt_from!r}")
    if opts.noise not in NOISE_PRESETS:
        raise ValueError(f"unknown noise {opts.noise!r}; choose one of {', '.join(NOISE_PRESETS)}")
    t0 = time.time()
    out = Path(out)
    for sub in ("color", "depth", "pose", "intrinsic", "priors/masks", "priors/features", "gt"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    model = NOISE_PRESETS[opts.noise]
    if model.confidence:
        (out / "priors" / "confidence").mkdir(parents=True, exist_ok=True)
    scene = build_scene(opts.scene, opts.seed)
    prims = scene.arrays()
    n_frames = opts.frames or DEFAULT_FRAMES[opts.scene]
    poses = make_trajectory(scene, n_frames, opts.seed)
    if opts.camera not in CAMERAS:
        raise ValueError(f"unknown camera {opts.camera!r}; choose one of {', '.join(CAMERAS)}")
    K0 = CAMERAS[opts.camera]
    K = K0.scaled(opts.width or K0.width, opts.height or K0.height)

    insts = {i.id: i for i in scene.instances}
    n_inst = max(insts) + 1
    class_lut = np.full(n_inst, -1, np.int32)
    albedo_lut = np.zeros((n_inst, 3))
    pattern_lut = np.zeros(n_inst, np.int32)
    for i in scene.instances:
        class_lut[i.id] = CLASSES.index(i.cls)
        albedo_lut[i.id] = i.albedo
        pattern_lut[i.id] = i.pattern
    stuff_of = {i.id: i.stuff for i in scene.instances}
    touches = {i.id: list(i.touches) for i in scene.instances}
    class_of = {i.id: CLASSES.index(i.cls) for i in scene.instances}
    # GT instance ids: things keep their own; every stuff class is one segment.
    gt_inst_lut = np.arange(n_inst, dtype=np.int32)
    for i in scene.instances:
        if i.stuff:
            gt_inst_lut[i.id] = 100000 + CLASSES.index(i.cls)
    gt_inst_lut[0] = -1

    protos = text_prototypes(opts.dim)
    offset = modality_offset(opts.dim)
    rng_inst = np.random.default_rng([opts.seed, 101])
    inst_noise = {i.id: _random_unit(rng_inst, (), opts.dim) for i in scene.instances}
    drifts = instance_drifts(class_of, protos, model, rng_inst)
    mixes = instance_mixes(class_of, stuff_of, drifts, protos, model, np.random.default_rng([opts.seed, 103]))

    intr = np.eye(4)
    intr[0, 0], intr[1, 1], intr[0, 2], intr[1, 2] = K.fx, K.fy, K.cx, K.cy
    for name in ("intrinsic_depth.txt", "intrinsic_color.txt"):
        np.savetxt(out / "intrinsic" / name, intr, fmt="%.6f")
    np.savetxt(out / "intrinsic" / "extrinsic_depth.txt", np.eye(4), fmt="%.6f")
    with atomic_path(out / "priors" / "text_embeddings.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, names=np.array(vocabulary()), embeddings=protos)

    gt_keys, gt_pts, gt_col, gt_sem, gt_ins = [], [], [], [], []
    n_prior = 0
    for fi in range(n_frames):
        pose = poses[fi]
        rng = np.random.default_rng([opts.seed, fi, 7])
        depth, prim, normal = raycast(pose, K, prims)
        hit = prim >= 0
        inst_map = np.where(hit, prims["instance"][np.maximum(prim, 0)], 0).astype(np.int32)
        z = np.where(hit & (depth < NO_HIT), depth, 0.0).astype(np.float32)
        vv, uu = np.nonzero(hit)
        zz = z[vv, uu]
        cam = np.stack([(uu - K.cx) / K.fx * zz, (vv - K.cy) / K.fy * zz, zz], 1)
        world = cam @ pose[:3, :3].T + pose[:3, 3]
        ids = inst_map[vv, uu]
        nrm = normal[vv, uu].astype(np.float64)
        col = shade_points(world, nrm, albedo_lut[ids], pattern_lut[ids]).astype(np.float64)
        rgb = np.zeros((K.height, K.width, 3), np.float64)
        rgb[vv, uu] = col
        rgb8 = np.clip(rgb * 255 + rng.normal(0, 1.5, rgb.shape), 0, 255).astype(np.uint8)
        # cos between the normal and the viewing ray, for grazing-angle depth dropouts
        ray = world - pose[:3, 3]
        cosang = np.zeros((K.height, K.width), np.float32)
        cosang[vv, uu] = np.abs(np.sum(ray * nrm, 1)) / np.maximum(np.linalg.norm(ray, axis=1), 1e-9)
        depth_mm = depth_noise(z, cosang, rng, clean=opts.noise == "clean")

        stem = str(fi)
        cv2.imwrite(str(out / "color" / f"{stem}.jpg"), cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(out / "depth" / f"{stem}.png"), depth_mm)
        np.savetxt(out / "pose" / f"{stem}.txt", pose, fmt="%.8f")

        # Ground-truth points: exact surface points of this view, later thinned to a 2 cm grid. By default only
        # the prior (key)frames contribute: the GT is the surface those views observe, as a GT mesh built from
        # them would be, so an oracle run can reach ~100 and every lost point is the pipeline's doing.
        sel = (vv % GT_PIXEL_STEP == 0) & (uu % GT_PIXEL_STEP == 0) & (zz < MAX_SENSOR_DEPTH)
        if opts.gt_from == "keyframes" and fi % opts.prior_every:
            sel[:] = False
        keys = np.floor(world[sel] / GT_VOXEL).astype(np.int64)
        gt_keys.append(keys)
        gt_pts.append(world[sel].astype(np.float32))
        gt_col.append((col[sel] * 255).astype(np.uint8))
        gt_sem.append(class_lut[ids[sel]])
        gt_ins.append(gt_inst_lut[ids[sel]])

        if fi % opts.prior_every == 0:
            masks = noisy_masks(inst_map, stuff_of, touches, model, rng)
            cv2.imwrite(str(out / "priors" / "masks" / f"{stem}.png"), masks)
            s = FEATURE_DOWNSAMPLE
            small = inst_map[s // 2::s, s // 2::s]
            feat, conf = noisy_features(small, class_of, protos, offset, inst_noise, model, rng, drifts, mixes)
            np.save(out / "priors" / "features" / f"{stem}.npy", feat)
            if conf is not None:
                np.save(out / "priors" / "confidence" / f"{stem}.npy", conf)
            n_prior += 1
        if progress:
            progress(fi + 1, n_frames)

    keys = np.concatenate(gt_keys)
    _, first = np.unique(keys, axis=0, return_index=True)
    pts = np.concatenate(gt_pts)[first]
    labels = [{"id": i, "name": n, "stuff": n in STUFF_CLASSES} for i, n in enumerate(CLASSES)]
    write_points_gt(out / "gt", pts, np.concatenate(gt_col)[first], np.concatenate(gt_sem)[first],
                    np.concatenate(gt_ins)[first], labels)
    summary = dict(options=asdict(opts), frames=n_frames, prior_frames=n_prior, gt_points=int(len(pts)),
                   drifted_instances={str(k): CLASSES[c] for k, (c, _) in drifts.items()},
                   mixed_instances={str(k): CLASSES[c] for k, c in mixes.items()},
                   instances=len(scene.instances),
                   things=sum(1 for i in scene.instances if not i.stuff), seconds=round(time.time() - t0, 2))
    atomic_write_text(out / "scene.json", json.dumps(dict(summary=summary, scene=scene.to_json()), indent=1))
    return summary
