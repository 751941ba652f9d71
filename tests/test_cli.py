"""The CLI end to end: synth -> run -> eval, the real frames, bad input, arch errors, --help everywhere."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import ARCHS, shared_scene
from fixtures import run_cli, whole_outputs
from onlinepg_ti.cli import main

# These tests map no Gaussians (the grids do not depend on them); tests/test_run_mapping.py runs the mapper.
FUSION_ONLY = ["--set", "mapping.enabled=false"]


@pytest.mark.parametrize("cmd", ["synth", "info", "run", "render", "query", "eval", "bench"])
def test_every_subcommand_has_help(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "--config" in text and "--set" in text


def test_console_script_installed():
    from pathlib import Path

    beside = Path(sys.executable).parent / "onlinepg-ti"  # the venv's bin, even when it is not on PATH
    exe = str(beside) if beside.exists() else shutil.which("onlinepg-ti")
    assert exe, "the onlinepg-ti console script is not on PATH"
    r = subprocess.run([exe, "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and "onlinepg-ti" in r.stdout


def test_clean_oracle_agrees(clean_small, tmp_path, capsys):
    """Exact priors + the reference fusion + the evaluator: near-perfect semantics and stuff (benchmark,
    readers and evaluator agree)."""
    out = tmp_path / "run"
    code, text, err = run_cli(["run", clean_small, "--out", out, "--set", "mapping.keyframe_every=5", *FUSION_ONLY,
                               "--set", "fusion.method=reference"], capsys)
    assert code == 0, err
    m = json.loads((out / "metrics.json").read_text())["mean"]
    assert m["mIoU"] >= 93 and m["PRQ_S"] >= 90, m
    for f in ("config.yaml", "grid.npz", "panoptic.ply", "instances.json", "timings.json", "text_embeddings.npz"):
        assert (out / f).exists(), f
    t = json.loads((out / "timings.json").read_text())
    assert t["frames"] == 40 and t["keyframes"] == 8 and set(t["stages_s"]) == {"preprocess", "optimize", "cluster", "fuse"}
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["mapping"]["keyframe_every"] == 5 and cfg["grid"]["voxel_size"] == 0.03
    g = np.load(out / "grid.npz")
    assert g["F"].dtype == np.float16 and g["coords"].dtype == np.int32 and g["T"].dtype == np.int32
    inst = json.loads((out / "instances.json").read_text())["instances"]
    assert inst and {"id", "class_name", "score", "voxels", "box"} <= set(inst[0])
    assert "mIoU" in text  # the table is printed


def test_realistic_scores_lower_than_clean(clean_small, realistic_small, tmp_path, capsys):
    res = {}
    for name, scene in (("clean", clean_small), ("realistic", realistic_small)):
        out = tmp_path / name
        code, _, err = run_cli(["run", scene, "--out", out, "--set", "mapping.keyframe_every=5", *FUSION_ONLY], capsys)
        assert code == 0, err
        res[name] = json.loads((out / "metrics.json").read_text())["mean"]
    assert res["realistic"]["mIoU"] < res["clean"]["mIoU"]
    assert res["realistic"]["PRQ_T"] < res["clean"]["PRQ_T"]
    # eval of two runs prints both scenes and their mean
    code, text, err = run_cli(["eval", tmp_path / "clean", tmp_path / "realistic", "--gt", clean_small,
                               realistic_small, "--out", tmp_path / "m.json"], capsys)
    assert code == 0, err
    assert "mean" in text and json.loads((tmp_path / "m.json").read_text())["mean"]["mIoU"] is not None


def test_info(clean_small, capsys):
    code, text, _ = run_cli(["info", clean_small], capsys)
    assert code == 0
    assert "scannet" in text and "40 (40 with a valid pose)" in text and "D = 24" in text
    code, text, _ = run_cli(["info", clean_small, "--json"], capsys)
    info = json.loads(text)
    assert info["priors"]["frames_with_priors"] == 8 and info["ground_truth"]["classes"] == 21


@pytest.mark.parametrize("name, n", [("redwood-livingroom1-micro", 211), ("redwood-rgbd-5", 5)])
def test_real_data_info_and_run(name, n, tmp_path, capsys):
    root = shared_scene(name)
    code, text, _ = run_cli(["info", root], capsys)
    assert code == 0 and "redwood" in text and f"{n} ({n} with a valid pose)" in text and "geometry only" in text
    code, text, err = run_cli(["run", root, "--out", tmp_path / "r", "--max-frames", 60, *FUSION_ONLY], capsys)
    assert code == 0, err
    g = np.load(tmp_path / "r" / "grid.npz")
    assert len(g["coords"]) > 1000 and g["F"].shape[1] == 0 and not (tmp_path / "r" / "metrics.json").exists()


def test_bad_features_error_names_file_and_keeps_work(clean_small, tmp_path, capsys):
    scene = tmp_path / "scene"
    shutil.copytree(clean_small, scene)
    bad = scene / "priors" / "features" / "20.npy"
    f = np.load(bad)
    f[3, 3, 0] = np.nan
    np.save(bad, f)
    out = tmp_path / "run"
    code, _, err = run_cli(["run", scene, "--out", out, "--set", "mapping.keyframe_every=5", *FUSION_ONLY], capsys)
    assert code == 2 and "20.npy" in err and "NaN" in err and "Traceback" not in err
    partial = json.loads((out / "PARTIAL.json").read_text())
    assert partial["keyframes_fused"] == 4 and (out / "grid.npz").exists()  # keyframes 0, 5, 10, 15 kept
    code, _, err = run_cli(["run", scene, "--out", out, "--set", "mapping.keyframe_every=5", *FUSION_ONLY,
                            "--set", "input.bad_priors=skip"], capsys)
    assert code == 0 and "20.npy" in err and not (out / "PARTIAL.json").exists()


def test_a_run_stopped_by_a_bad_prior_resumes_where_it_stopped(clean_small, tmp_path, capsys):
    """Exit 2 on a broken prior checkpoints the run there (no --checkpoint-every needed): --resume after the
    fix ends with the map of an unbroken run; --resume with bad_priors=skip maps that keyframe without it."""
    args = ["--set", "mapping.keyframe_every=5", *FUSION_ONLY, "--no-eval"]
    ref = tmp_path / "ref"
    assert run_cli(["run", clean_small, "--out", ref, *args], capsys)[0] == 0
    scene = tmp_path / "scene"
    shutil.copytree(clean_small, scene)
    bad = scene / "priors" / "features" / "20.npy"
    good = np.load(bad)
    broken = good.copy()
    broken[3, 3, 0] = np.nan
    np.save(bad, broken)
    for fix, extra in ((True, []), (False, ["--set", "input.bad_priors=skip"])):
        out = tmp_path / f"run_{fix}"
        code, _, err = run_cli(["run", scene, "--out", out, *args], capsys)
        assert code == 2 and "20.npy" in err and "keyframe 5 of 8" in err and "--resume" in err, err
        assert (out / "checkpoint.npz").exists() and (out / "PARTIAL.json").exists()
        if fix:
            np.save(bad, good)
        code, _, err = run_cli(["run", scene, "--out", out, *args, *extra, "--resume"], capsys)
        assert code == 0 and "resuming after keyframe 4 of 8" in err, err
        assert not (out / "PARTIAL.json").exists() and not (out / "checkpoint.npz").exists()
        ga, gb = np.load(ref / "grid.npz"), np.load(out / "grid.npz")
        same = all(np.array_equal(ga[k], gb[k]) for k in ("coords", "F", "C", "T"))
        assert same == fix  # fixed: the unbroken run's map; skipped: keyframe 20 without its priors
        rows = json.loads((out / "timings.json").read_text())["degraded"]
        assert [Path(r["file"]).name for r in rows] == ([] if fix else ["20.npy"])
        np.save(bad, broken)


def test_degraded_keyframes_are_named(clean_small, tmp_path, capsys):
    """A keyframe without priors, one with a mask but no features, one whose bad prior is skipped: each a
    warning naming its file, a row of timings.json's ``degraded`` and a count in the summary line."""
    scene = tmp_path / "scene"
    shutil.copytree(clean_small, scene)
    pri = scene / "priors"
    (pri / "masks" / "10.png").unlink()
    next((pri / "features").glob("10.np*")).unlink()
    next((pri / "features").glob("25.np*")).unlink()
    f = np.load(pri / "features" / "20.npy")
    f[0, 0, 0] = np.inf
    np.save(pri / "features" / "20.npy", f)
    out = tmp_path / "run"
    code, text, err = run_cli(["run", scene, "--out", out, "--set", "mapping.keyframe_every=5", *FUSION_ONLY,
                               "--set", "input.bad_priors=skip"], capsys)
    assert code == 0, err
    rows = json.loads((out / "timings.json").read_text())["degraded"]
    assert [(r["frame"], Path(r["file"]).name) for r in rows] == [(10, "10.png"), (20, "20.npy"), (25, "25.npy")]
    assert "no priors" in rows[0]["reason"] and "bad prior" in rows[1]["reason"] and "without features" in rows[2]["reason"]
    assert all(f"frame {r['frame']} degraded: {r['file']}" in err for r in rows), err
    assert "(5 with priors, 3 degraded frames)" in text and "degraded: 10 (10.png: no priors" in text, text


def test_feature_dimension_change_is_an_error(clean_small, tmp_path, capsys):
    scene = tmp_path / "scene"
    shutil.copytree(clean_small, scene)
    np.save(scene / "priors" / "features" / "10.npy", np.zeros((120, 160, 7), np.float16))
    code, _, err = run_cli(["run", scene, "--out", tmp_path / "run", "--set", "mapping.keyframe_every=5", *FUSION_ONLY], capsys)
    assert code == 2 and "10.npy" in err and "dimension 7 differs" in err


def test_missing_dataset_and_bad_set(tmp_path, capsys):
    code, _, err = run_cli(["run", tmp_path / "nope", "--out", tmp_path / "o"], capsys)
    assert code == 2 and "not a folder" in err
    code, _, err = run_cli(["info", tmp_path, "--set", "grid.size=3"], capsys)
    assert code == 2 and "unknown key grid.size" in err


@pytest.mark.skipif("cuda" in ARCHS, reason="a CUDA device is present")
def test_unavailable_arch_is_an_error(clean_small, tmp_path, capsys):
    code, _, err = run_cli(["run", clean_small, "--out", tmp_path / "o", "--arch", "cuda", *FUSION_ONLY], capsys)
    assert code == 2 and "cuda is not available" in err
    assert not (tmp_path / "o" / "grid.npz").exists()


def test_synth_cli_vulkan_matches_cpu(tmp_path, capsys):
    """The same scene rendered on vulkan and on cpu: the same depth (mm) and masks."""
    if "vulkan" not in ARCHS:
        pytest.skip("Taichi arch vulkan is not available on this machine")
    outs = {}
    for arch in ("cpu", "vulkan"):
        out = tmp_path / arch
        code, _, err = run_cli(["synth", out, "--scene", "small", "--frames", 2, "--dim", 4, "--arch", arch,
                                "--noise", "clean"], capsys)
        assert code == 0, err
        outs[arch] = out
        assert (out / "synth_config.yaml").exists()
    import cv2
    a = cv2.imread(str(outs["cpu"] / "depth" / "1.png"), -1).astype(int)
    b = cv2.imread(str(outs["vulkan"] / "depth" / "1.png"), -1).astype(int)
    assert np.mean(np.abs(a - b) <= 1) > 0.999


def test_bench_raster_prints_side_by_side(tmp_path, capsys):
    code, text, err = run_cli(["bench", "raster", "--archs", "cpu", "--sizes", "64x48", "--gaussians", 500,
                               "--repeat", 1, "--json", tmp_path / "b.json"], capsys)
    assert code == 0, err
    assert "numpy fwd" in text and "x f+b" in text
    rows = json.loads((tmp_path / "b.json").read_text())
    assert rows[0]["arch"] == "cpu" and rows[0]["speedup_fwdbwd"] > 0 and rows[0]["pairs"] > 0
    assert rows[0]["forward"] == "rows" and rows[0]["backward"] == "rows"  # the cpu arch's own schedules


def test_bench_raster_times_each_schedule(tmp_path, capsys):
    code, text, err = run_cli(["bench", "raster", "--archs", "cpu", "--sizes", "64x48", "--gaussians", 500,
                               "--repeat", 1, "--no-numpy", "--forward", "rows", "pixels", "--backward", "tiles",
                               "rows", "--json", tmp_path / "b.json"], capsys)
    assert code == 0, err
    rows = json.loads((tmp_path / "b.json").read_text())
    assert [(r["forward"], r["backward"]) for r in rows] == [("rows", "tiles"), ("rows", "rows"),
                                                            ("pixels", "tiles"), ("pixels", "rows")]
    assert len({r["pairs"] for r in rows}) == 1
    assert "pixels" in text and "tiles" in text


def test_bench_raster_times_each_bin_cull(tmp_path, capsys):
    """`bench raster --bin-cull ellipse box`: both in one run, the ellipse's lists shorter."""
    code, text, err = run_cli(["bench", "raster", "--archs", "cpu", "--sizes", "64x48", "--gaussians", 500,
                               "--repeat", 1, "--no-numpy", "--bin-cull", "ellipse", "box", "--json",
                               tmp_path / "b.json"], capsys)
    assert code == 0, err
    rows = json.loads((tmp_path / "b.json").read_text())
    assert [r["bin_cull"] for r in rows] == ["ellipse", "box"]
    assert 0 < rows[0]["pairs"] < rows[1]["pairs"]
    assert "ellipse" in text and " box " in text


def test_run_keeps_the_map_when_gt_does_not_fit(clean_small, tmp_path, capsys):
    """A GT label missing from the vocabulary: `run` still succeeds (the map is fine), `eval` is the strict one."""
    scene = tmp_path / "scene"
    shutil.copytree(clean_small, scene)
    labels = json.loads((scene / "gt" / "labels.json").read_text())
    labels[0]["name"] = "no such thing"
    (scene / "gt" / "labels.json").write_text(json.dumps(labels))
    out = tmp_path / "run"
    code, _, err = run_cli(["run", scene, "--out", out, "--set", "mapping.keyframe_every=5", *FUSION_ONLY], capsys)
    assert code == 0 and "evaluation skipped" in err and "no such thing" in err
    assert (out / "grid.npz").exists() and not (out / "metrics.json").exists()
    code, _, err = run_cli(["eval", out, "--gt", scene], capsys)
    assert code == 2 and "no such thing" in err


def test_priors_with_foreign_stems_are_reported(clean_small, tmp_path, capsys):
    scene = tmp_path / "scene"
    shutil.copytree(clean_small, scene)
    for sub in ("masks", "features", "confidence"):
        d = scene / "priors" / sub
        if d.is_dir():
            for f in d.iterdir():
                f.rename(d / f"{int(f.stem):06d}{f.suffix}")  # 0.png -> 000000.png: no longer the colour stems
    code, _, err = run_cli(["run", scene, "--out", tmp_path / "run", "--no-eval", *FUSION_ONLY], capsys)
    assert code == 0 and "none for the keyframes" in err and "000000" in err


def test_profile_kernels_splits_first_calls(tmp_path):
    """tools/profile_kernels.py (its own process: it wraps the kernels for good): every kernel's first call is
    reported apart, ms/call is the mean of the later calls, and the totals add up."""
    from pathlib import Path

    tool = Path(__file__).resolve().parents[1] / "tools" / "profile_kernels.py"
    out = tmp_path / "prof.json"
    proc = subprocess.run([sys.executable, str(tool), "--json", str(out), "--", "bench", "raster", "--archs", "cpu",
                           "--sizes", "64x48", "--gaussians", "300", "--repeat", "3", "--no-numpy"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    prof = json.loads(out.read_text())
    rows = {r["kernel"]: r for r in prof["kernels"]}
    fwd = rows["raster_forward_rows_kernel"]
    assert fwd["calls"] == 1 + 1 + 3 + 1 + 3  # bench: warm-up render, 3 timed, warm-up f+b, 3 timed f+b
    later = (fwd["seconds"] - fwd["first_ms"] / 1000) / (fwd["calls"] - 1)
    # the JSON rounds seconds to 1 ms
    assert fwd["ms_per_call"] == pytest.approx(1000 * later, abs=0.6 / (fwd["calls"] - 1))
    assert fwd["first_ms"] > fwd["ms_per_call"]  # the first call compiled (or loaded) the kernel
    assert "backward_rows_kernel" in rows and "first ms" in proc.stdout
    assert prof["kernels_s"] <= prof["wall_s"]


def test_one_run_per_output_folder(clean_small, tmp_path, capsys):
    """A live run's lock refuses a second run; a killed run's stale lock is taken over; a finished run of
    another config or dataset is replaced only with --overwrite; the same run again goes ahead."""
    import os
    import socket

    out = tmp_path / "run"
    args = ["run", clean_small, "--out", out, "--no-eval", "--set", "mapping.keyframe_every=10", *FUSION_ONLY]
    out.mkdir()
    lock = out / "run.lock"
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock.write_text(json.dumps({"pid": sleeper.pid, "host": socket.gethostname(), "started": "then"}))
        code, _, err = run_cli(args, capsys)
        assert code == 2 and "run.lock" in err and f"pid {sleeper.pid}" in err and "Traceback" not in err
        assert not (out / "config.yaml").exists()  # nothing of the live run's folder was touched
    finally:
        sleeper.kill()
        sleeper.wait()
    code, _, err = run_cli(args, capsys)  # its process is gone: a stale lock
    assert code == 0 and "taking over the lock" in err, err
    assert not lock.exists()  # released at the end
    code, _, err = run_cli(args, capsys)  # the same run again
    assert code == 0, err
    code, _, err = run_cli([*args, "--set", "grid.voxel_size=0.05"], capsys)
    assert code == 2 and "other settings (grid.voxel_size)" in err and "--overwrite" in err
    assert json.loads((out / "timings.json").read_text())["keyframes"] == 4  # the finished run is intact
    other = tmp_path / "other"
    shutil.copytree(clean_small, other)
    code, _, err = run_cli(["run", other, *args[2:]], capsys)
    assert code == 2 and "another dataset" in err
    code, _, err = run_cli([*args, "--set", "grid.voxel_size=0.05", "--overwrite"], capsys)
    assert code == 0, err
    lock.write_text(json.dumps({"pid": os.getpid(), "host": "elsewhere", "started": "then"}))
    code, _, err = run_cli(args, capsys)
    assert code == 2 and "host elsewhere" in err and "delete" in err


def test_full_disk_is_one_line_and_keeps_the_checkpoint(clean_small, tmp_path, capsys, monkeypatch):
    import errno

    args = ["--no-eval", "--set", "mapping.keyframe_every=5", *FUSION_ONLY]
    ref = tmp_path / "ref"
    assert run_cli(["run", clean_small, "--out", ref, *args], capsys)[0] == 0
    real = np.savez

    def full(fh, *a, **kw):  # the disk fills while grid.npz is written
        if ".grid." in str(getattr(fh, "name", fh)):
            fh.write(b"PK\x03\x04 half a zip")
            raise OSError(errno.ENOSPC, "No space left on device", str(fh.name))
        return real(fh, *a, **kw)

    monkeypatch.setattr(np, "savez", full)
    out = tmp_path / "run"
    code, _, err = run_cli(["run", clean_small, "--out", out, *args, "--checkpoint-every", "1"], capsys)
    assert code == 2 and "no space left" in err and "grid" in err and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].startswith("error:")  # one line, after any warnings
    assert not (out / "grid.npz").exists() and not list(out.glob(".grid.*"))  # nothing torn, no temp left
    with np.load(out / "checkpoint.npz") as z:  # the last checkpoint is whole
        assert int(z["loop/ints"][0]) == 7
    monkeypatch.setattr(np, "savez", real)
    code, _, err = run_cli(["run", clean_small, "--out", out, *args, "--checkpoint-every", "1", "--resume"], capsys)
    assert code == 0, err
    ga, gb = np.load(ref / "grid.npz"), np.load(out / "grid.npz")
    assert all(np.array_equal(ga[k], gb[k]) for k in ("coords", "F", "C", "T"))


def test_killed_anywhere_leaves_whole_files_and_resumes(clean_small, tmp_path):
    """kill -9 at random moments of a checkpointed run (seeds printed): every file left reads back whole, and
    --resume (a stale lock taken over) ends with the uninterrupted run's grids."""
    import random
    import signal
    import time

    def cmd(out, *extra):
        return [sys.executable, "-m", "onlinepg_ti", "run", str(clean_small), "--out", str(out), "--no-eval",
                "--checkpoint-every", "1", "--set", "mapping.keyframe_every=5", *FUSION_ONLY, *extra]

    ref = tmp_path / "ref"
    t0 = time.time()
    subprocess.run(cmd(ref), check=True, capture_output=True)
    span = time.time() - t0
    ga = np.load(ref / "grid.npz")
    seed = random.randrange(2**31)
    rng = random.Random(seed)
    for trial in range(3):
        out = tmp_path / f"killed{trial}"
        delay = rng.uniform(0.3, 1.0) * span
        proc = subprocess.Popen(cmd(out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        if out.exists():
            whole_outputs(out)
        r = subprocess.run(cmd(out, "--resume"), capture_output=True, text=True)
        assert r.returncode == 0, (seed, delay, r.stderr)
        gb = np.load(out / "grid.npz")
        assert all(np.array_equal(ga[k], gb[k]) for k in ("coords", "F", "C", "T")), (seed, delay)
