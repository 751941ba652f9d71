"""Ground-truth reader (docs/data.md): ``gt/points.ply`` + ``gt/labels.json``, or ScanNet's native files.

ScanNet native: ``<scene>_vh_clean_2.labels.ply`` (vertex ``label`` = NYU40 id), ``<scene>.aggregation.json``
(object id -> segments) and ``<scene>_vh_clean_2.0.010000.segs.json`` (vertex -> segment). NYU40 ids map to
ScanNet-20; every other id is ignored (-1). Instance ids are the aggregation's objectId (+1 for safety from 0).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import numpy as np

from ..errors import DataError
from ..labels import NYU40_TO_SCANNET20, STUFF_CLASSES, scannet20_labels
from .frame import read_json, require_file


@dataclass
class GroundTruth:
    """GT points with a semantic index into ``labels`` (-1 ignore) and an instance id (-1 none)."""

    points: np.ndarray  # float32 (N, 3)
    colors: Optional[np.ndarray]  # uint8 (N, 3)
    semantic: np.ndarray  # int32 (N,)
    instance: np.ndarray  # int32 (N,)
    labels: List[dict]  # [{"id", "name", "stuff"}], "id" == row
    source: str = ""

    @property
    def names(self) -> List[str]:
        return [lab["name"] for lab in self.labels]

    @property
    def stuff(self) -> np.ndarray:
        return np.array([bool(lab["stuff"]) for lab in self.labels])


def _read_vertex(path: Path):
    from plyfile import PlyData

    require_file(path, "PLY file")
    try:
        ply = PlyData.read(str(path))
        return ply["vertex"].data
    except Exception as exc:  # plyfile raises several types for truncated/garbled files
        raise DataError(path, f"could not read PLY vertices ({type(exc).__name__}: {exc})") from None


def read_labels_json(path: Path) -> List[dict]:
    labels = read_json(path, "labels.json")
    form = "expected a list of {id: int, name: str, stuff: bool}"
    if not isinstance(labels, list):
        raise DataError(path, form)
    out = []
    for l in labels:
        ok = isinstance(l, dict) and isinstance(l.get("id"), int) and not isinstance(l.get("id"), bool) \
            and isinstance(l.get("name"), str) and isinstance(l.get("stuff"), bool)
        if not ok:
            raise DataError(path, f"{form}, got {str(l)[:80]}")
        out.append({"id": l["id"], "name": l["name"], "stuff": l["stuff"]})
    ids = [l["id"] for l in out]
    if sorted(ids) != list(range(len(out))):
        raise DataError(path, "label ids must be 0..N-1 (they index the list)")
    return sorted(out, key=lambda l: l["id"])


def read_points_gt(gt_dir: Path) -> GroundTruth:
    path = gt_dir / "points.ply"
    v = _read_vertex(path)
    names = v.dtype.names or ()
    for need in ("x", "y", "z", "semantic", "instance"):
        if need not in names:
            raise DataError(path, f"vertex property {need!r} missing (has {', '.join(names)})")
    for need, kinds in (("x", "f"), ("y", "f"), ("z", "f"), ("semantic", "iu"), ("instance", "iu")):
        if v.dtype[need].kind not in kinds:
            raise DataError(path, f"vertex property {need!r} must be {'float' if kinds == 'f' else 'an integer'}, "
                                  f"got {v.dtype[need]}")
    labels = read_labels_json(gt_dir / "labels.json")
    pts = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float32)
    if not np.all(np.isfinite(pts)):
        raise DataError(path, "points contain NaN/Inf")
    sem = np.asarray(v["semantic"], dtype=np.int32)
    if sem.size and (sem.max() >= len(labels) or sem.min() < -1):
        raise DataError(path, f"semantic ids must be -1..{len(labels) - 1}, found {sem.min()}..{sem.max()}")
    rgb = all(c in names for c in ("red", "green", "blue"))
    colors = np.stack([v["red"], v["green"], v["blue"]], 1).astype(np.uint8) if rgb else None
    return GroundTruth(pts, colors, sem, np.asarray(v["instance"], dtype=np.int32), labels, str(path))


def read_scannet_gt(scene_dir: Path) -> GroundTruth:
    name = scene_dir.name
    ply = scene_dir / f"{name}_vh_clean_2.labels.ply"
    agg = scene_dir / f"{name}.aggregation.json"
    segs = scene_dir / f"{name}_vh_clean_2.0.010000.segs.json"
    v = _read_vertex(ply)
    if "label" not in (v.dtype.names or ()):
        raise DataError(ply, "vertex property 'label' (NYU40 id) missing")
    pts = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float32)
    nyu = np.asarray(v["label"], dtype=np.int64)
    lut = np.full(max(int(nyu.max(initial=0)), 40) + 1, -1, np.int32)
    for k, s in NYU40_TO_SCANNET20.items():
        lut[k] = s
    sem = lut[np.clip(nyu, 0, len(lut) - 1)]
    inst = np.full(len(pts), -1, np.int32)
    if agg.exists() and segs.exists():
        try:
            seg_idx = np.asarray(read_json(segs)["segIndices"], dtype=np.int64)
        except (ValueError, KeyError, TypeError) as exc:
            raise DataError(segs, f"expected a 'segIndices' list ({exc})") from None
        if len(seg_idx) != len(pts):
            raise DataError(segs, f"{len(seg_idx)} segIndices for {len(pts)} vertices in {ply.name}")
        try:
            groups = read_json(agg)["segGroups"]
        except (ValueError, KeyError, TypeError) as exc:
            raise DataError(agg, f"expected 'segGroups' ({exc})") from None
        seg_to_obj = {}
        for g in groups:
            for s in g.get("segments", []):
                seg_to_obj[int(s)] = int(g.get("objectId", g.get("id", -1))) + 1
        uniq, inv = np.unique(seg_idx, return_inverse=True)
        inst = np.array([seg_to_obj.get(int(s), -1) for s in uniq], np.int32)[inv]
    inst[sem < 0] = -1
    rgb = all(c in v.dtype.names for c in ("red", "green", "blue"))
    colors = np.stack([v["red"], v["green"], v["blue"]], 1).astype(np.uint8) if rgb else None
    return GroundTruth(pts, colors, sem, inst, scannet20_labels(), str(ply))


def read_ground_truth(scene_dir: os.PathLike | str) -> GroundTruth:
    """GT of a scene: ``<scene>/gt/points.ply`` (+ labels.json), else ScanNet's native files in ``<scene>``."""
    scene_dir = Path(scene_dir)
    if (scene_dir / "gt" / "points.ply").exists():
        return read_points_gt(scene_dir / "gt")
    if (scene_dir / "points.ply").exists() and (scene_dir / "labels.json").exists():
        return read_points_gt(scene_dir)
    if (scene_dir / f"{scene_dir.name}_vh_clean_2.labels.ply").exists():
        return read_scannet_gt(scene_dir)
    raise DataError(scene_dir, "no ground truth: expected gt/points.ply + gt/labels.json, or ScanNet's "
                               f"{scene_dir.name}_vh_clean_2.labels.ply")


def find_ground_truth(scene_dir: os.PathLike | str) -> Optional[str]:
    """Describe the GT found in a scene (for ``info``), or None."""
    scene_dir = Path(scene_dir)
    if (scene_dir / "gt" / "points.ply").exists():
        return "points.ply + labels.json"
    if (scene_dir / f"{scene_dir.name}_vh_clean_2.labels.ply").exists():
        return "scannet native (labels.ply + aggregation + segs)"
    return None


def write_points_gt(gt_dir: os.PathLike | str, points: np.ndarray, colors: np.ndarray, semantic: np.ndarray,
                    instance: np.ndarray, labels: List[dict]) -> None:
    """Write ``points.ply`` + ``labels.json`` in the docs/data.md layout (used by the synthetic benchmark)."""
    from .atomic import atomic_write_text
    from .ply import write_vertex_ply

    gt_dir = Path(gt_dir)
    write_vertex_ply(gt_dir / "points.ply", [
        ("x", points[:, 0].astype(np.float32)), ("y", points[:, 1].astype(np.float32)),
        ("z", points[:, 2].astype(np.float32)),
        ("red", colors[:, 0].astype(np.uint8)), ("green", colors[:, 1].astype(np.uint8)),
        ("blue", colors[:, 2].astype(np.uint8)),
        ("semantic", semantic.astype(np.int32)), ("instance", instance.astype(np.int32)),
    ])
    atomic_write_text(gt_dir / "labels.json", json.dumps(labels, indent=1))


__all__ = ["GroundTruth", "read_ground_truth", "find_ground_truth", "write_points_gt", "STUFF_CLASSES"]
