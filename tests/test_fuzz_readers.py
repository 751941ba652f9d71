"""Property-based corruption of every file a layout reads, through the whole ``onlinepg-ti run``.

For each file type, hypothesis draws a fault (truncation, random bytes, wrong dtype, wrong shape, NaN/Inf, an
empty file, a directory in place of the file) and, for per-frame files, the frame it hits. Each run must:
  - never raise and never print a traceback; exit 0 (the run went on) or 2 (it stopped on bad input);
  - name the file whenever the fault is visible: a stop (exit 2) always names it; a run that went on names it in a
    warning, or ends with exactly the clean run's map and metrics (a fault that changes nothing needs no word), or
    the fault left a valid file of the same form (``signature``: digits turned into other digits, JPEG data bytes,
    float bits of an array, a list cut between two lines; no reader can tell those from real data);
  - lose nothing already computed: every output reads back whole; a run stopped by a frame's file keeps the
    keyframes before it (PARTIAL.json) and, once the file is restored, ``--resume`` ends with the clean map.

Every (file type, fault) pair is a test. CI runs a fixed, derandomised budget (ONLINEPG_FUZZ_EXAMPLES, default 2
per pair: the frame and the fault's bytes); a longer local run, random:
``ONLINEPG_FUZZ=long python -m pytest tests/test_fuzz_readers.py`` (25 examples per pair).
``ONLINEPG_FUZZ_REPORT=FILE`` writes the case count per file type and fault, and the outcomes, as JSON.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Tuple

import cv2
import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from fixtures import relayout, run_cli, tum_intrinsics, whole_outputs  # noqa: E402

LONG = os.environ.get("ONLINEPG_FUZZ") == "long"
EXAMPLES = int(os.environ.get("ONLINEPG_FUZZ_EXAMPLES", 25 if LONG else 2))
FAULTS = ("truncate", "random_bytes", "wrong_dtype", "wrong_shape", "nan_inf", "empty", "directory")
FRAMES, KEYFRAMES = tuple(range(8)), (0, 2, 4, 6)
BASE_ARGS = ["--set", "mapping.enabled=false", "--set", "mapping.keyframe_every=2"]
REPORT: dict = defaultdict(Counter)


# -- the scenes: one tiny synthetic scene (8 frames of 64x48, priors every 2nd, D = 8) in every layout ----------

def _per_mask(scene: Path) -> None:
    """Dense features -> per-mask features (``features/<stem>.npz``: each mask's mean feature)."""
    for f in sorted((scene / "priors" / "features").glob("*.npy")):
        dense = np.load(f).astype(np.float32)
        m = cv2.imread(str(scene / "priors" / "masks" / f"{f.stem}.png"), cv2.IMREAD_UNCHANGED).astype(np.int64)
        fh, fw = dense.shape[:2]
        cells = dense[(np.arange(m.shape[0]) * fh // m.shape[0])[:, None], (np.arange(m.shape[1]) * fw // m.shape[1])]
        ids = np.unique(m[m > 0])
        feats = np.stack([cells[m == i].mean(0) for i in ids]) if len(ids) else np.zeros((0, dense.shape[2]))
        np.savez(f.with_suffix(".npz"), mask_ids=ids, mask_features=feats.astype(np.float32))
        f.unlink()


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    from onlinepg_ti import backend
    from onlinepg_ti.synth import SynthOptions, synthesize

    backend.init("cpu")
    root = tmp_path_factory.mktemp("fuzz")
    scannet = root / "scannet"
    synthesize(scannet, SynthOptions(scene="small", noise="realistic", seed=3, frames=len(FRAMES), dim=8,
                                     prior_every=2, width=64, height=48))
    scenes = {"scannet": (scannet, [])}
    shutil.copytree(scannet, root / "per_mask")
    _per_mask(root / "per_mask")
    scenes["per_mask"] = (root / "per_mask", [])
    for fmt in ("replica", "redwood", "tum"):
        extra = ["--intrinsics", *tum_intrinsics(scannet)] if fmt == "tum" else []
        scenes[fmt] = (relayout(scannet, root / fmt, fmt), extra)
    clean = {}
    for name, (scene, extra) in scenes.items():
        out = root / f"clean_{name}"
        code = run_cli(["run", scene, "--out", out, *BASE_ARGS, *extra], _NoCapture())[0]
        assert code == 0, name
        clean[name] = _grid(out)
    yield {"root": root, "scenes": scenes, "clean": clean}
    path = os.environ.get("ONLINEPG_FUZZ_REPORT")
    if path:
        rows = {t: dict(sorted(c.items())) for t, c in sorted(REPORT.items())}
        Path(path).write_text(json.dumps({"examples_per_pair": EXAMPLES, "long": LONG, "types": rows}, indent=1))


class _NoCapture:
    def readouterr(self):
        return type("Out", (), {"out": "", "err": ""})()


def _grid(out: Path):
    with np.load(out / "grid.npz") as z:
        got = {k: z[k].copy() for k in ("coords", "F", "C", "T")}
    m = out / "metrics.json"
    got["metrics"] = np.array(json.dumps(json.loads(m.read_text())["mean"], sort_keys=True) if m.exists() else "")
    return got


# -- the file types: where each file lies in its layout, and how a fault is written into it ---------------------

@dataclass(frozen=True)
class FileType:
    layout: str
    locate: Callable[[Path, int], Path]  # (scene, frame) -> the file
    kind: str  # image8 | depth | mask | text | json | npy | npz | ply: how wrong dtype/shape/NaN are written
    per_frame: Tuple[int, ...] = ()  # frames it exists for; () = one file per scene
    stage: str = "map"  # map: read while mapping; eval: read after the outputs (GT)

    @property
    def faults(self) -> Tuple[str, ...]:
        # an 8/16-bit image holds no NaN/Inf
        return tuple(f for f in FAULTS if not (f == "nan_inf" and self.kind in ("image8", "depth", "mask")))


def _tum_stem(scene: Path, listing: str, i: int) -> Path:
    rows = [l.split() for l in (scene / listing).read_text().splitlines() if l and not l.startswith("#")]
    return scene / rows[i][1]


TYPES = {
    "colour JPEG (scannet color/)": FileType("scannet", lambda s, i: s / "color" / f"{i}.jpg", "image8", FRAMES),
    "colour PNG (tum rgb/)": FileType("tum", lambda s, i: _tum_stem(s, "rgb.txt", i), "image8", FRAMES),
    "depth PNG (scannet depth/)": FileType("scannet", lambda s, i: s / "depth" / f"{i}.png", "depth", FRAMES),
    "depth PNG (replica results/)": FileType("replica", lambda s, i: s / "results" / f"depth{i:06d}.png", "depth",
                                             FRAMES),
    "pose (scannet pose/)": FileType("scannet", lambda s, i: s / "pose" / f"{i}.txt", "text", FRAMES),
    "intrinsics (scannet intrinsic_depth.txt)": FileType("scannet", lambda s, i: s / "intrinsic" /
                                                         "intrinsic_depth.txt", "text"),
    "replica traj.txt": FileType("replica", lambda s, i: s / "traj.txt", "text"),
    "replica cam_params.json": FileType("replica", lambda s, i: s / "cam_params.json", "json"),
    "redwood trajectory.log": FileType("redwood", lambda s, i: s / "trajectory.log", "text"),
    "redwood camera_intrinsic.json": FileType("redwood", lambda s, i: s / "camera_intrinsic.json", "json"),
    "tum rgb.txt": FileType("tum", lambda s, i: s / "rgb.txt", "text"),
    "tum depth.txt": FileType("tum", lambda s, i: s / "depth.txt", "text"),
    "tum groundtruth.txt": FileType("tum", lambda s, i: s / "groundtruth.txt", "text"),
    "masks PNG": FileType("scannet", lambda s, i: s / "priors" / "masks" / f"{i}.png", "mask", KEYFRAMES),
    "features .npy (dense)": FileType("scannet", lambda s, i: s / "priors" / "features" / f"{i}.npy", "npy",
                                      KEYFRAMES),
    "features .npz (per mask)": FileType("per_mask", lambda s, i: s / "priors" / "features" / f"{i}.npz", "npz",
                                         KEYFRAMES),
    "confidence .npy": FileType("scannet", lambda s, i: s / "priors" / "confidence" / f"{i}.npy", "npy", KEYFRAMES),
    "text_embeddings.npz": FileType("scannet", lambda s, i: s / "priors" / "text_embeddings.npz", "npz"),
    "GT points.ply": FileType("scannet", lambda s, i: s / "gt" / "points.ply", "ply", stage="eval"),
    "GT labels.json": FileType("scannet", lambda s, i: s / "gt" / "labels.json", "json", stage="eval"),
}


def _text_numbers(text: str, fn) -> str:
    """``text`` with its numeric tokens passed through ``fn(token, index) -> token``."""
    out, k = [], 0
    for line in text.splitlines():
        toks = line.split()
        if line.startswith("#") or not toks:
            out.append(line)
            continue
        new = []
        for t in toks:
            try:
                float(t)
            except ValueError:
                new.append(t)
                continue
            new.append(fn(t, k))
            k += 1
        out.append(" ".join(new))
    return "\n".join(out) + "\n"


def write_fault(path: Path, ft: FileType, fault: str, rnd: np.random.Generator) -> None:
    """Write ``fault`` into ``path`` (a file of type ``ft``), in place."""
    data = path.read_bytes()
    if fault == "truncate":
        path.write_bytes(data[: int(rnd.integers(0, max(len(data), 1)))])
    elif fault == "random_bytes":
        n = int(rnd.integers(1, max(len(data) // 8, 2)))
        at = rnd.integers(0, len(data), n)
        b = np.frombuffer(data, np.uint8).copy()
        b[at] = rnd.integers(0, 256, n)
        path.write_bytes(b.tobytes())
    elif fault == "empty":
        path.write_bytes(b"")
    elif fault == "directory":
        path.unlink()
        path.mkdir()
        (path / "inside.txt").write_text("a directory where a file belongs\n")
    else:
        _write_typed(path, ft.kind, fault, rnd)


def _write_typed(path: Path, kind: str, fault: str, rnd: np.random.Generator) -> None:
    if kind in ("image8", "depth", "mask"):
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if fault == "wrong_dtype":  # the other bit depth / channel count than the file type needs
            if kind == "image8":
                img = (rnd.random(img.shape[:2]) * 65535).astype(np.uint16)
            else:
                img = np.dstack([img.astype(np.uint8)] * 3)
        elif fault == "wrong_shape":  # another size and aspect ratio
            h, w = img.shape[:2]
            img = cv2.resize(img, (max(1, int(w * rnd.uniform(0.3, 1.7))), max(1, int(h * rnd.uniform(0.3, 1.7)))),
                             interpolation=cv2.INTER_NEAREST)
        else:
            raise ValueError(f"{fault} does not apply to {kind}")
        ok, buf = cv2.imencode(path.suffix, img)
        path.write_bytes(buf.tobytes() if ok else b"")
    elif kind == "text":
        text = path.read_text()
        if fault == "wrong_dtype":
            k = int(rnd.integers(0, 12))
            text = _text_numbers(text, lambda t, i: "abc" if i % 12 == k else t)
        elif fault == "wrong_shape":  # drop one number
            k = int(rnd.integers(0, 16))
            text = _text_numbers(text, lambda t, i: "" if i == k else t)
        else:
            k, bad = int(rnd.integers(0, 16)), ["nan", "inf", "-inf"][int(rnd.integers(0, 3))]
            text = _text_numbers(text, lambda t, i: bad if i == k else t)
        path.write_text(text)
    elif kind == "json":
        obj = json.loads(path.read_text())
        leaves = []

        def walk(o, parent, key):
            if isinstance(o, dict):
                for k_, v in o.items():
                    walk(v, o, k_)
            elif isinstance(o, list):
                for k_, v in enumerate(o):
                    walk(v, o, k_)
            elif parent is not None:
                leaves.append((parent, key))

        walk(obj, None, None)
        if fault == "wrong_shape" or not leaves:  # the container of another shape
            obj = [obj] if isinstance(obj, dict) else {"items": obj}
        else:
            parent, key = leaves[int(rnd.integers(0, len(leaves)))]
            parent[key] = ["a", "list"] if fault == "wrong_dtype" else float(["nan", "inf"][int(rnd.integers(0, 2))])
        path.write_text(json.dumps(obj))
    elif kind == "npy":
        a = np.load(path)
        if fault == "wrong_dtype":
            a = [a.astype(np.int64), a.astype(bool), a.astype(np.complex64), a.astype("U4")][int(rnd.integers(0, 4))]
        elif fault == "wrong_shape":
            a = [a[..., 0] if a.ndim > 2 else a[None], a.reshape(-1), a[: max(1, a.shape[0] // 3)],
                 np.swapaxes(a, 0, 1)][int(rnd.integers(0, 4))]
        else:
            a = a.astype(np.float32)
            a.reshape(-1)[rnd.integers(0, a.size)] = [np.nan, np.inf, -np.inf][int(rnd.integers(0, 3))]
        np.save(path, a)
    elif kind == "npz":
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        keys = sorted(arrays)
        k = keys[int(rnd.integers(0, len(keys)))]
        a = arrays[k]
        if fault == "wrong_dtype":
            arrays[k] = a.astype("U4") if a.dtype.kind != "U" else np.arange(len(a), dtype=np.float32)
        elif fault == "wrong_shape":
            arrays[k] = [a[:-1], a.reshape(-1), a[None]][int(rnd.integers(0, 3))] if a.size else np.zeros((2, 3))
        else:
            floats = [key for key in keys if arrays[key].dtype.kind == "f" and arrays[key].size]
            if floats:
                k = floats[int(rnd.integers(0, len(floats)))]
                arrays[k] = arrays[k].copy()
                arrays[k].reshape(-1)[rnd.integers(0, arrays[k].size)] = np.nan
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)
    elif kind == "ply":
        from plyfile import PlyData, PlyElement

        v = PlyData.read(str(path))["vertex"].data
        names = list(v.dtype.names)
        if fault == "wrong_dtype":  # a property as text-like bytes of another type
            k = names[int(rnd.integers(0, len(names)))]
            dt = [(n, "u1" if n == k else v.dtype[n]) for n in names]
            v = v.astype(dt)
        elif fault == "wrong_shape":  # a property missing
            keep = [n for n in names if n != names[int(rnd.integers(0, len(names)))]]
            v = np.array(v[keep].tolist(), dtype=[(n, v.dtype[n]) for n in keep])
        else:
            v = v.copy()
            v["xyz"[int(rnd.integers(0, 3))]][rnd.integers(0, len(v))] = np.nan
        PlyData([PlyElement.describe(v, "vertex")], text=False).write(str(path))


def signature(path: Path, kind: str):
    """The form of a file as its reader sees it, with the values left out (None: it does not parse, or holds
    NaN/Inf). A fault that keeps the signature left a valid file that only holds other values."""
    try:
        if path.is_dir() or not path.stat().st_size:
            return None
        if kind in ("image8", "depth", "mask"):
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            return None if img is None else (img.shape, str(img.dtype))
        if kind == "text":
            toks = []
            for line in path.read_text().splitlines():
                for t in line.split():
                    try:
                        toks.append("#" if np.isfinite(float(t)) else None)
                    except ValueError:
                        toks.append(t)
            return None if None in toks else tuple(toks)
        if kind == "json":
            def form(o):
                if isinstance(o, dict):
                    return tuple((k, form(v)) for k, v in o.items())
                if isinstance(o, list):
                    return tuple(form(v) for v in o)
                if isinstance(o, float) and not np.isfinite(o):
                    raise ValueError("non-finite")
                return type(o).__name__
            return form(json.loads(path.read_text()))
        if kind == "npy":
            arrays = {"": np.load(path, allow_pickle=False)}
        elif kind == "npz":
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        if kind in ("npy", "npz"):
            if any(a.dtype.kind == "f" and not np.all(np.isfinite(a)) for a in arrays.values()):
                return None
            return tuple((k, a.shape, str(a.dtype)) for k, a in sorted(arrays.items()))
        if kind == "ply":
            from plyfile import PlyData

            v = PlyData.read(str(path))["vertex"].data
            if not all(np.all(np.isfinite(v[n])) for n in v.dtype.names):
                return None
            return (str(v.dtype), len(v))
    except Exception:
        return None
    raise ValueError(kind)


# -- the property ---------------------------------------------------------------------------------------------

def _same_view(path: Path, original: bytes) -> bool:
    """Whether a prior map (mask PNG or .npy) of another size still covers the image's field of view: the same
    axes and depth, its aspect ratio within the reader's tolerance (so it is resized, as low-res LSeg maps are)."""
    from onlinepg_ti.io.priors import ASPECT_TOLERANCE

    def shape(data: bytes):
        import io

        if path.suffix == ".png":
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            return None if img is None else img.shape
        return np.load(io.BytesIO(data)).shape

    try:
        a, b = shape(path.read_bytes()), shape(original)
    except Exception:
        return False
    if a is None or b is None or len(a) != len(b) or a[2:] != b[2:] or min(a[:2]) < 1:
        return False
    return abs((a[1] / a[0]) / (b[1] / b[0]) - 1.0) <= ASPECT_TOLERANCE


def _same(a: dict, b: dict) -> bool:
    return all(a[k].shape == b[k].shape and np.array_equal(a[k], b[k]) for k in a)


def check_fault(layouts, type_name: str, fault: str, frame: int, seed: int, capsys) -> str:
    """Corrupt one file of a copy of the layout's scene, run, check the property; returns the outcome."""
    ft = TYPES[type_name]
    scene0, extra = layouts["scenes"][ft.layout]
    work = Path(tempfile.mkdtemp(dir=layouts["root"]))
    try:
        scene = work / "scene"
        shutil.copytree(scene0, scene)
        path = ft.locate(scene, frame)
        original = path.read_bytes()
        before = signature(path, ft.kind)
        write_fault(path, ft, fault, np.random.default_rng(seed))
        same_form = before is not None and signature(path, ft.kind) == before
        if ft.kind in ("mask", "npy") and fault == "wrong_shape":
            same_form = same_form or _same_view(path, original)  # priors at another resolution are resized
        if ft.kind == "text" and fault == "truncate" and path.is_file():
            cut = path.read_bytes()
            # whole lines, the last one's newline cut or not: a shorter list, which no reader can tell from one
            whole = cut.endswith(b"\n") or original[len(cut):len(cut) + 1] in (b"\n", b"\r")
            same_form = same_form or (whole and before is not None)
        out = work / "run"
        args = ["run", scene, "--out", out, *BASE_ARGS, *extra]
        code, _, err = run_cli(args, capsys)
        where = f"{type_name} / {fault} / frame {frame} / seed {seed} ({path}): exit {code}\n{err[-2000:]}"
        assert code in (0, 2), where
        assert "Traceback" not in err, where
        named = path.name in err
        if out.is_dir():
            whole_outputs(out)
        clean = layouts["clean"][ft.layout]
        if code == 2:
            assert named, where
            stopped_in_run = (out / "PARTIAL.json").exists()
            if ft.per_frame and ft.stage == "map" and stopped_in_run:
                # the keyframes before the bad file are kept; restored, --resume ends with the clean map
                partial = json.loads((out / "PARTIAL.json").read_text())
                assert partial["keyframes_fused"] <= sum(k < frame for k in KEYFRAMES) + 1, where
                if path.is_dir():
                    shutil.rmtree(path)
                path.write_bytes(original)
                code2, _, err2 = run_cli([*args, "--resume"], capsys)
                assert code2 == 0 and "Traceback" not in err2, where + "\nresume:\n" + err2[-2000:]
                assert _same(_grid(out), clean), where
            return "stopped"
        ran = _grid(out)
        if named:
            return "warned"
        if same_form:
            return "valid file"
        assert _same(ran, clean), "the map changed, but no message named the file: " + where
        return "harmless"
    finally:
        shutil.rmtree(work, ignore_errors=True)


# No shrinking: the fault's bytes come from the seed, so the example found (printed on failure) is the report.
FUZZ_SETTINGS = settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=not LONG,
                         phases=(Phase.explicit, Phase.reuse, Phase.generate),
                         suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@pytest.mark.parametrize("type_name, fault", [(t, f) for t in sorted(TYPES) for f in TYPES[t].faults])
def test_a_corrupted_file_is_named_and_loses_nothing(layouts, type_name, fault, capsys):
    frames = TYPES[type_name].per_frame or (0,)

    @FUZZ_SETTINGS
    @given(frame=st.sampled_from(frames), seed=st.integers(0, 2 ** 31 - 1))
    def prop(frame, seed):
        outcome = check_fault(layouts, type_name, fault, frame, seed, capsys)
        REPORT[type_name][f"{fault}: {outcome}"] += 1

    prop()
