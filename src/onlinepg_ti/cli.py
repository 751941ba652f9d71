"""``onlinepg-ti``: argument parsing only; every subcommand calls into the library.

Every subcommand takes ``--config FILE`` (repeatable; packaged names like ``scannet.yaml`` work too) and
``--set section.key=value`` (repeatable), and writes the resolved config it used: ``run`` and ``eval`` into
their output folder, ``synth`` into the scene folder, any of them to ``--dump-config PATH``.
"""
from __future__ import annotations

import argparse
import errno
import json
import logging
import sys
from pathlib import Path
from typing import List, Optional

from . import __version__
from .config import Config, choices, dump_config, flatten, load_config
from .errors import BackendError, DataError, OnlinePGError

log = logging.getLogger("onlinepg_ti")


def _common(p: argparse.ArgumentParser, arch: bool = True) -> None:
    g = p.add_argument_group("configuration")
    g.add_argument("--config", action="append", default=[], metavar="YAML",
                   help="YAML config over the packaged default.yaml (repeatable; later files win)")
    g.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override one setting, e.g. --set grid.voxel_size=0.05 (repeatable)")
    g.add_argument("--dump-config", metavar="PATH", help="also write the resolved config here")
    if arch:
        g.add_argument("--arch", choices=choices("runtime.arch"), default=None,
                       help="Taichi backend (default: runtime.arch, cpu). An unavailable arch is an error; "
                            "auto picks cuda, then vulkan, then cpu")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def _saved_run(p: argparse.ArgumentParser, holds: str) -> None:
    """The run folder that render, export and query read, and the dataset it mapped."""
    p.add_argument("run", help=f"run folder ({holds})")
    p.add_argument("--dataset", help="the dataset folder (default: the one recorded in RUN/config.yaml)")


def _input_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("input")
    g.add_argument("--format", choices=choices("input.format"), help="force a layout")
    g.add_argument("--stride", type=int, help="use every N-th frame")
    g.add_argument("--max-frames", type=int, help="stop after N frames (after the stride)")
    g.add_argument("--priors", metavar="DIR", help="priors folder (default: <dataset>/priors)")
    g.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                   help="camera intrinsics (TUM; other layouts carry their own)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="onlinepg-ti", description=(
        "OnlinePG with Taichi: online open-vocabulary panoptic mapping from posed RGB-D + 2D priors."))
    ap.add_argument("--version", action="version", version=f"onlinepg-ti {__version__}")
    sub = ap.add_subparsers(dest="cmd", metavar="COMMAND")

    p = sub.add_parser("synth", help="render a labelled synthetic scene (ScanNet layout + priors + GT)",
                       description="Render a procedural indoor scene as a posed RGB-D stream in the ScanNet "
                                   "layout, with noisy 2D priors and ground truth (docs/data.md).")
    p.add_argument("out", help="output scene folder")
    p.add_argument("--scene", choices=["small", "room", "cluttered", "apartment"], default="room",
                   help="small (~60 frames, tests), room (300, benchmark), cluttered (300: rows of touching "
                        "objects, objects on objects), apartment (1200, scale)")
    p.add_argument("--noise", choices=["clean", "realistic", "hard", "harsh"], default="realistic",
                   help="prior noise preset (docs/benchmark.md); clean is the oracle")
    p.add_argument("--camera", choices=["scannet", "replica"], default="scannet",
                   help="intrinsics: ScanNet's 640x480 or Replica's 640x360 (90 degrees across)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=0, help="number of frames (default: the scene's)")
    p.add_argument("--dim", type=int, default=512, help="language feature dimension D (CLIP ViT-B: 512)")
    p.add_argument("--prior-every", type=int, default=20, help="write priors for every N-th frame")
    p.add_argument("--gt-from", choices=["keyframes", "all"], default="keyframes",
                   help="GT points from the frames with priors (default) or from every frame")
    _common(p)

    p = sub.add_parser("info", help="describe a dataset: format, frames, intrinsics, priors, ground truth")
    p.add_argument("dataset")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    _input_flags(p)
    _common(p, arch=False)

    p = sub.add_parser("run", help="map a dataset and write the panoptic map (the README's outputs)",
                       description="Map a posed RGB-D dataset with its priors: 3DGS mapping, window "
                                   "clustering, bidirectional matching and fusion into the global grids "
                                   "(fusion.method=onlinepg; reference = the numpy baseline).")
    p.add_argument("dataset")
    p.add_argument("--out", required=True, help="run folder to write")
    p.add_argument("--gt", metavar="SCENE", help="evaluate against this scene's GT (default: <dataset>/gt if any)")
    p.add_argument("--no-eval", action="store_true", help="do not evaluate even if GT is found")
    p.add_argument("--checkpoint-every", type=int, default=0, metavar="N",
                   help="write the whole state to OUT/checkpoint.npz every N keyframes (atomically)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a finished run of another dataset or config in --out (otherwise an error)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/checkpoint.npz (same options); ends with the same map as an "
                        "uninterrupted run")
    p.add_argument("--viewer", metavar="SPEC",
                   help="stream the run into Rerun (extra [viewer]): rerun (spawn a viewer), rerun:FILE.rrd "
                        "(record, for headless machines; open with `rerun FILE.rrd`), rerun+connect:HOST:PORT "
                        "(a viewer already running)")
    _input_flags(p)
    _common(p)

    p = sub.add_parser("batch", help="run many scenes on Ray, one task each; a summary table at the end",
                       description="Run every scene (one Ray task each, in a fresh worker process) into "
                                   "OUT/<scene name>, skip the scenes whose folder holds a finished run with the "
                                   "same settings, report the ones that fail and finish the others; write "
                                   "OUT/summary.json and summary.csv (extra [batch]).")
    p.add_argument("scenes", nargs="*", help="scene folders")
    p.add_argument("--list", metavar="FILE", help="a text file of scene folders, one per line")
    p.add_argument("--out", required=True, help="folder for the run folders and the summary")
    p.add_argument("--address", help="join this Ray cluster (default: start a local Ray and stop it at the end)")
    p.add_argument("--cpus-per-scene", type=float, default=1, help="CPUs per scene (default 1)")
    p.add_argument("--gpus-per-scene", type=float, default=0, help="GPUs per scene (default 0; 1 with --arch cuda)")
    _common(p)

    p = sub.add_parser("render", help="render a run's Gaussian map at a frame of its sequence",
                       description="Render map.ply of a run folder from the pose of frame i of the sequence "
                                   "the run mapped (same stride/max-frames), writing RGB, depth and silhouette "
                                   "PNGs, and print PSNR and depth L1 against that frame.")
    _saved_run(p, "with config.yaml and map.ply")
    p.add_argument("--frame", type=int, nargs="+", default=[], help="frame index (or indices) in the sequence")
    p.add_argument("--pose", nargs="+", default=[], metavar="FILE",
                   help="also render from these poses (4x4 camera-to-world text, ScanNet's pose layout): novel views")
    p.add_argument("--panoptic", action="store_true",
                   help="also write the semantic (class colours, legend) and instance images")
    p.add_argument("--out", help="folder for the PNGs (default: RUN/renders)")
    _common(p)

    p = sub.add_parser("export", help="a run's map as a mesh (PLY/OBJ/GLB), its panoptic voxels and boxes",
                       description="--mesh: TSDF-fuse (Open3D) the Gaussian map's colour and depth renders at the "
                                   "run's keyframes (or every n-th frame) into a triangle mesh, coloured by RGB, "
                                   "class or instance and cropped to the voxel grid. --boxes: the panoptic voxels "
                                   "(voxels.ply), the instances' boxes (boxes.ply line set, boxes.json).")
    _saved_run(p, "config.yaml, map.ply, grid.npz, instances.json")
    p.add_argument("--mesh", action="store_true", help="write the mesh")
    p.add_argument("--boxes", action="store_true", help="write the panoptic voxels and the instance boxes")
    p.add_argument("--color", choices=["rgb", "class", "instance"], default="rgb",
                   help="vertex colours: the rendered RGB, the voxel's class or its instance (default rgb; "
                        "--boxes' voxels use class or instance, default instance)")
    p.add_argument("--every", type=int, help="integrate every n-th frame (default: the run's keyframes)")
    p.add_argument("--voxel", type=float, help="TSDF voxel in metres (default: half the grid's voxel)")
    p.add_argument("--out", help="mesh file, by suffix .ply, .obj or .glb (default RUN/export/mesh.ply); "
                                 "the --boxes files go beside it")
    _common(p)

    p = sub.add_parser("query", help="open-vocabulary query on a saved run: relevant voxels and instances",
                       description="Score every voxel of a run's grid against a text (cosine, and softmax "
                                   "against the run's vocabulary as negatives), rank the instances, write "
                                   "RUN/query/<text>.json, a PLY with the top instances in yellow, and a render "
                                   "of them from a frame of the sequence. Words outside the vocabulary "
                                   "need --text-encoder.")
    _saved_run(p, "grid.npz, text_embeddings.npz, instances.json")
    p.add_argument("text", help='what to look for, e.g. "chair"')
    p.add_argument("--top", type=int, default=3, help="instances to report and highlight (default 3)")
    p.add_argument("--frame", type=int, help="frame of the sequence to render from (default: the keyframe "
                                             "that sees the most of the top instances)")
    p.add_argument("--text-encoder", metavar="SPEC",
                   help="open_clip:MODEL:WEIGHTS_PATH or MODULE:FACTORY, for text outside the vocabulary")
    p.add_argument("--tau", type=float, default=0.01, help="softmax temperature (default 0.01 = CLIP's 100)")
    p.add_argument("--out", help="folder for the outputs (default: RUN/query)")
    p.add_argument("--no-render", action="store_true", help="skip the picture")
    _common(p)

    p = sub.add_parser("eval", help="mIoU, mAcc, PRQ(T), PRQ(S) of run folders against GT (docs/data.md)")
    p.add_argument("runs", nargs="+", help="run folder(s)")
    p.add_argument("--gt", nargs="+", required=True, metavar="SCENE", help="scene folder(s), one per run")
    p.add_argument("--radius", type=float, help="eval radius in metres (default: eval.radius, 0.05)")
    p.add_argument("--text", metavar="NPZ", help="text embeddings (default: <run>/text_embeddings.npz)")
    p.add_argument("--out", metavar="JSON", help="write the metrics here (default: <run>/metrics.json for one run)")
    p.add_argument("--per-class", action="store_true", help="print the per-class table too")
    p.add_argument("--instances", nargs="?", type=int, const=0, default=None, metavar="N",
                   help="print the per-GT-instance table (fragments, best IoU, merges; the N worst, default all) "
                        "and keep its rows in metrics.json")
    _common(p, arch=False)
    p = sub.add_parser("bench", help="kernel microbenchmarks against their numpy references",
                       description="Time Taichi kernels and their numpy references side by side in one run.")
    p.add_argument("what", choices=["raster", "cluster", "fuse", "keyframe", "run"],
                   help="raster: Gaussian splat forward and forward+backward; cluster: one window's clustering "
                        "and local grids, and the overlap kernel against numpy (needs --scene); fuse: the "
                        "local-to-global fusion per window, and its update against numpy (needs --scene); "
                        "keyframe: one keyframe's insertion and optimisation at probe keyframes through the "
                        "stream, replayed alternately, on the full map and on the map cut to what its views "
                        "touch (needs --scene; any dataset layout, priors not needed); run: whole `onlinepg-ti "
                        "run`s of --scene in fresh processes, the defaults (with --config/--set) and each "
                        "--against in turn, --repeat rounds: FPS median and range, stages, peak RSS, memory, "
                        "quality, metrics")
    p.add_argument("--scene", help="cluster, fuse: a scene with priors (e.g. one made by `onlinepg-ti synth`); "
                                   "keyframe: any dataset")
    p.add_argument("--archs", nargs="+", default=None,
                   help="archs to time (default: every one available here; keyframe: cpu)")
    p.add_argument("--sizes", nargs="+", default=["640x480", "320x240"], help="image sizes WxH")
    p.add_argument("--gaussians", nargs="+", type=int, default=[10000, 100000, 300000])
    p.add_argument("--repeat", type=int, default=None,
                   help="timed runs per case, median reported (default 5; keyframe: rounds of replays, 3)")
    p.add_argument("--probes", type=int, default=5,
                   help="keyframe: probe keyframes, evenly spaced from the first with a full history to the last "
                        "(default 5)")
    p.add_argument("--at", type=int, nargs="+", metavar="K", help="keyframe: probe these keyframe numbers instead")
    p.add_argument("--no-numpy", action="store_true", help="skip the numpy reference (it is slow)")
    p.add_argument("--forward", nargs="+", default=["auto"], choices=choices("raster.forward"),
                   help="raster: forward schedules to time on each arch (default: each arch's own)")
    p.add_argument("--backward", nargs="+", default=["auto"], choices=choices("raster.backward"),
                   help="raster: backward schedules to time on each arch (default: each arch's own)")
    p.add_argument("--bin-cull", nargs="+", default=["ellipse"], choices=choices("raster.bin_cull"),
                   help="raster: which bins list a Gaussian (raster.bin_cull) to time, e.g. ellipse box side by "
                        "side (default: ellipse)")
    p.add_argument("--against", nargs="+", action="append", default=[], metavar="KEY=VALUE",
                   help="run: settings of a side timed against the defaults (repeatable: one side each), e.g. "
                        "--against mapping.render_scale=1.0")
    p.add_argument("--work", default="bench_runs", help="run: folder for the runs (default bench_runs/)")
    p.add_argument("--json", metavar="PATH", help="also write the rows as JSON")
    _common(p, arch=False)
    return ap


def _overrides(args) -> List[str]:
    ov = list(args.overrides)
    for flag, key in (("format", "input.format"), ("stride", "input.stride"), ("max_frames", "input.max_frames"),
                      ("priors", "input.priors"), ("arch", "runtime.arch"), ("radius", "eval.radius")):
        val = getattr(args, flag, None)
        if val is not None:
            ov.append(f"{key}={json.dumps(val)}")
    if getattr(args, "intrinsics", None):
        ov.append(f"input.intrinsics={json.dumps(args.intrinsics)}")
    return ov


def _with_layout_defaults(args, cfg: Config) -> Config:
    """``run`` and ``eval``: layer the detected layout's packaged config under the user's (printed)."""
    from .config import layout_config, packaged_config

    if args.cmd == "run":
        dataset, gt = args.dataset, args.gt
    elif args.cmd == "eval":
        dataset = gt = args.gt[0] if args.gt else None
    else:
        return cfg
    name = layout_config(dataset, cfg.input.format, gt) if cfg.input.layout_defaults else None
    if not name or any(Path(c).name == name for c in args.config):
        return cfg
    layered = load_config([name, *args.config], _overrides(args))
    before, after = flatten(cfg.to_dict()), flatten(layered.to_dict())
    changed = [f"{k}={v}" for k, v in after.items() if before.get(k) != v]
    print(f"layout defaults: {packaged_config(name)} ({', '.join(changed) or 'nothing new'}); "
          f"override with --set, or --set input.layout_defaults=false", file=sys.stderr)
    return layered


def _progress(desc: str):
    """A rich progress bar on stderr; returns (context manager, update(done, total, info))."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    prog = Progress(TextColumn(f"[bold]{desc}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TextColumn("{task.fields[info]}"), transient=False,
                    console=__import__("rich.console", fromlist=["Console"]).Console(stderr=True))
    task = prog.add_task(desc, total=None, info="")

    def update(done: int, total: int, info: Optional[dict] = None):
        text = "  ".join(f"{k} {v}" for k, v in (info or {}).items())
        prog.update(task, completed=done, total=total, info=text)

    return prog, update


def cmd_synth(args, cfg: Config) -> int:
    from . import backend
    from .synth import SynthOptions, synthesize

    arch = backend.init(cfg.runtime.arch)
    opts = SynthOptions(scene=args.scene, noise=args.noise, seed=args.seed, frames=args.frames, dim=args.dim,
                        prior_every=args.prior_every, gt_from=args.gt_from, camera=args.camera)
    prog, update = _progress("synth")
    with prog:
        summary = synthesize(args.out, opts, progress=lambda d, t: update(d, t))
    dump_config(cfg, Path(args.out) / "synth_config.yaml", extra={"synth": summary["options"], "arch": arch})
    print(f"wrote {args.out}: {summary['frames']} frames ({summary['prior_frames']} with priors), "
          f"{summary['things']} objects, {summary['gt_points']} GT points, {summary['seconds']} s on {arch}")
    return 0


def cmd_info(args, cfg: Config) -> int:
    from .io.detect import open_sequence
    from .io.groundtruth import find_ground_truth, read_ground_truth
    from .io.priors import PriorsReader, read_text_embeddings

    seq = open_sequence(args.dataset, cfg.input.format, cfg.input.stride, cfg.input.max_frames,
                        cfg.input.intrinsics)
    K = seq.intrinsics
    info = {"dataset": str(args.dataset), "format": seq.format, "frames": len(seq),
            "frames_with_valid_pose": seq.valid_pose_count(),
            "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "width": K.width, "height": K.height},
            "depth_scale": seq.depth_scale}
    pdir = Path(cfg.input.priors) if cfg.input.priors else Path(args.dataset) / "priors"
    pr = PriorsReader(pdir)
    pinfo = {"folder": str(pdir), "found": pr.exists}
    if pr.exists:
        stems = set(seq.stems)
        have = pr.available_stems() & stems
        kf = set(seq.stems[::cfg.mapping.keyframe_every])
        pinfo.update(frames_with_priors=len(have), keyframes_with_priors=len(have & kf), keyframes=len(kf))
        if have:
            first = sorted(have, key=lambda s: seq.stems.index(s))[0]
            p = pr.read(first, K.height, K.width)
            pinfo["feature_dim"] = p.dim if p else None
            pinfo["feature_style"] = "dense" if p and p.features is not None else "per-mask"
            pinfo["feature_resolution"] = list(p.features.shape[:2]) if p and p.features is not None else None
            pinfo["confidence"] = p.confidence is not None if p else False
        tpath = pdir / "text_embeddings.npz"
        if tpath.exists():
            t = read_text_embeddings(tpath)
            pinfo["vocabulary"] = len(t.names)
    info["priors"] = pinfo
    g = find_ground_truth(args.dataset)
    info["ground_truth"] = None
    if g:
        gt = read_ground_truth(args.dataset)
        info["ground_truth"] = {"kind": g, "points": int(len(gt.points)), "classes": len(gt.labels),
                                "instances": int(len(set(gt.instance[gt.instance >= 0].tolist())))}
    if args.dump_config:
        dump_config(cfg, args.dump_config)
    if args.json:
        print(json.dumps(info, indent=1))
        return 0
    print(f"dataset      {info['dataset']}")
    print(f"format       {info['format']}")
    print(f"frames       {info['frames']} ({info['frames_with_valid_pose']} with a valid pose)")
    print(f"intrinsics   fx {K.fx:.2f} fy {K.fy:.2f} cx {K.cx:.2f} cy {K.cy:.2f} at {K.width}x{K.height}, "
          f"depth / {seq.depth_scale:g}")
    if pinfo["found"]:
        print(f"priors       {pinfo['folder']}: {pinfo.get('frames_with_priors', 0)} frames, "
              f"{pinfo.get('keyframes_with_priors', 0)}/{pinfo.get('keyframes', 0)} keyframes, "
              f"D = {pinfo.get('feature_dim')}, {pinfo.get('feature_style')}, vocabulary {pinfo.get('vocabulary')}")
    else:
        print(f"priors       none (geometry only): {pinfo['folder']} not found")
    gi = info["ground_truth"]
    print(f"ground truth {gi['kind']}: {gi['points']} points, {gi['classes']} classes, {gi['instances']} instances"
          if gi else "ground truth none")
    return 0


def cmd_run(args, cfg: Config) -> int:
    from . import backend
    from .eval.evaluate import format_table
    from .pipeline import run

    arch = backend.init(cfg.runtime.arch)
    if args.checkpoint_every < 0:
        raise OnlinePGError("--checkpoint-every must be >= 0")
    if cfg.mapping.enabled and cfg.mapping.render_scale == "auto":
        from .config import resolve_render_scale

        print(f"mapping.render_scale auto: {resolve_render_scale('auto', arch)} on {arch} (the optimisation's "
              "resolution, a fraction of the input's); --set mapping.render_scale=1.0 for the full resolution",
              file=sys.stderr)
    from .viewer import open_viewer

    from .config import experimental_in_use

    for line in experimental_in_use(cfg):
        print(f"experimental setting (neither a default nor a paper ablation): {line}", file=sys.stderr)
    viewer = open_viewer(args.viewer)  # before the run: a viewer that cannot start stops nothing half-way
    prog, update = _progress("keyframes")
    with prog:
        res = run(args.dataset, args.out, cfg, gt=args.gt, evaluate=not args.no_eval,
                  progress=lambda d, t, info: update(d, t, info), command=sys.argv,
                  checkpoint_every=args.checkpoint_every, resume=args.resume, overwrite=args.overwrite,
                  viewer=viewer)
    if viewer is not None:
        print(f"viewer: {viewer.target} (logging took {res.timings.get('viewer_s', 0):.1f} s of the run's "
              f"{res.timings['wall_s']:.1f} s)")
    t = res.timings
    gauss = f", {t['gaussians']} Gaussians" if "gaussians" in t else ""
    deg = f", {len(res.degraded)} degraded frames" if res.degraded else ""
    print(f"{res.frames} frames, {res.keyframes} keyframes ({res.keyframes_with_priors} with priors{deg}), "
          f"{res.voxels} voxels, {res.instances} instances{gauss} in {t['wall_s']:.1f} s "
          f"({t['fps']:.2f} FPS, arch {arch})")
    if res.degraded:  # each was a warning as it happened; the list is timings.json's "degraded"
        shown = "; ".join(f"{d['frame']} ({Path(d['file']).name}: {d['reason']})" for d in res.degraded[:3])
        more = f"; {len(res.degraded) - 3} more" if len(res.degraded) > 3 else ""
        print(f"degraded: {shown}{more} (all in timings.json)")
    if res.quality:
        q = res.quality
        for name in ("keyframes", "non_keyframes"):
            if q[name].get("views"):
                print(f"quality on {q[name]['views']} {name.replace('_', '-')}: PSNR {q[name]['psnr']:.2f} dB, "
                      f"depth L1 {q[name]['depth_l1_cm']:.2f} cm")
    files = "config.yaml grid.npz panoptic.ply instances.json instance_features.npz timings.json"
    files += " windows.json" if (Path(res.out) / "windows.json").exists() else ""
    files += " map.ply map_tags.npz" if "gaussians" in t else ""
    files += " quality.json" if res.quality else ""
    print(f"wrote {res.out}/: {files}" + (" metrics.json" if res.metrics else ""))
    if res.metrics:
        print(format_table(res.metrics))
    if args.dump_config:
        dump_config(cfg, args.dump_config)
    return 0


def cmd_render(args, cfg: Config) -> int:
    from . import backend
    from .render import render_frames

    if not (args.frame or args.pose):
        raise OnlinePGError("render: give --frame and/or --pose")
    arch = backend.init(cfg.runtime.arch)
    rows = render_frames(args.run, args.frame, dataset=args.dataset, out=args.out, panoptic=args.panoptic,
                         poses=args.pose)
    for r in rows:
        what = (f"frame {r['frame']} ({r['stem']}): PSNR {r['psnr']:.2f} dB, depth L1 {r['depth_l1_cm']:.2f} cm"
                if r["frame"] is not None else f"pose {r['pose']} (novel view)")
        pano = f", labelled {100 * r['labelled_share']:.0f} %" if "labelled_share" in r else ""
        print(f"{what}{pano} -> {', '.join(Path(f).name for f in r['files'])} in {Path(r['files'][0]).parent} "
              f"(arch {arch})")
    return 0


def cmd_batch(args, cfg: Config) -> int:
    from .batch import batch, format_summary, read_scene_list

    scenes = list(args.scenes) + (read_scene_list(args.list) if args.list else [])
    if not scenes:
        raise OnlinePGError("batch: give scene folders or --list FILE")
    prog, update = _progress("scenes")
    with prog:
        rows = batch(scenes, args.out, args.config, _overrides(args), args.address, args.cpus_per_scene,
                     args.gpus_per_scene, args.arch, progress=lambda d, t, info: update(d, t, info), main=main)
    print(format_summary(rows))
    print(f"wrote {Path(args.out) / 'summary.json'} and summary.csv")
    return 0 if all(r["status"] != "failed" for r in rows) else 1


def cmd_export(args, cfg: Config) -> int:
    from .export import export_boxes, export_mesh

    if not (args.mesh or args.boxes):
        raise OnlinePGError("export: choose --mesh and/or --boxes")
    if args.every is not None and args.every < 1:
        raise OnlinePGError("--every must be >= 1")
    if args.mesh:
        from . import backend

        arch = backend.init(cfg.runtime.arch)
        prog, update = _progress("frames")
        with prog:
            r = export_mesh(args.run, args.out, args.color, args.every, args.voxel, args.dataset,
                            progress=lambda d, t: update(d, t))
        print(f"mesh: {r['vertices']} vertices, {r['triangles']} triangles from {r['frames']} frames "
              f"(TSDF voxel {100 * r['voxel']:.1f} cm, colour {r['color']}, arch {arch}) -> {r['file']}")
    if args.boxes:
        out_dir = str(Path(args.out).parent) if args.out else None
        b = export_boxes(args.run, out_dir, "class" if args.color == "class" else "instance")
        print(f"boxes: {b['instances']} instances -> {b['boxes']}; voxels -> {b['voxels']}")
    return 0


def cmd_query(args, cfg: Config) -> int:
    from .query.command import run_query
    from .query.text import load_text_encoder

    if args.top < 1:
        raise OnlinePGError("--top must be >= 1")
    encoder = load_text_encoder(args.text_encoder) if args.text_encoder else None
    if not args.no_render:
        from . import backend

        backend.init(cfg.runtime.arch)
    res = run_query(args.run, args.text, args.top, args.frame, encoder, args.out, args.tau, args.dataset,
                    render=not args.no_render)
    src = "vocabulary" if res["in_vocabulary"] else "text encoder"
    print(f"query {res['query']!r} ({src}): {res['voxels_relevant']} voxels with relevance > 0.5, "
          f"{res['instances_ranked']} instances ranked")
    print(f"{'rank':>4} {'id':>5} {'class':<16}{'relevance':>10}{'cosine':>8}{'voxels':>8}  box (m)")
    for k, r in enumerate(res["top"], 1):
        box = "" if not r["box"] else " ".join(f"{x:.2f}" for x in r["box"][0] + r["box"][1])
        print(f"{k:>4} {r['id']:>5} {str(r['class_name'])[:15]:<16}{r['relevance']:>10.3f}{r['cosine']:>8.3f}"
              f"{r['voxels']:>8}  {box}")
    print("wrote " + " ".join(res["files"].values()))
    if res.get("render_skipped"):
        print(f"no render: {res['render_skipped']}")
    return 0


def cmd_eval(args, cfg: Config) -> int:
    from .eval.evaluate import evaluate_run, format_per_class, format_table, mean_over_scenes
    from .eval.instances import format_instances
    from .io.outputs import write_json

    if len(args.runs) != len(args.gt):
        raise OnlinePGError(f"{len(args.runs)} run folder(s) but {len(args.gt)} --gt scene(s): give one scene per run")
    scenes = {}
    for run_dir, gt_dir in zip(args.runs, args.gt):
        name = Path(gt_dir).resolve().name
        if name in scenes:
            name = f"{name}@{Path(run_dir).name}"
        scenes[name] = evaluate_run(run_dir, gt_dir, cfg.eval.radius, cfg.eval.exclude_classes, args.text,
                                    instance_rows=args.instances is not None)
    metrics = {"scenes": scenes, "mean": mean_over_scenes(scenes)}
    out = args.out or (str(Path(args.runs[0]) / "metrics.json") if len(args.runs) == 1 else None)
    if out:
        write_json(out, metrics)
        dump_config(cfg, Path(out).with_name("eval_config.yaml"))
    if args.dump_config:
        dump_config(cfg, args.dump_config)
    print(format_table(metrics))
    if args.per_class:
        for name, m in scenes.items():
            print(f"\n{name}\n{format_per_class(m)}")
    if args.instances is not None:
        for name, m in scenes.items():
            print(f"\n{name}: GT instances\n{format_instances(m['instances'], args.instances)}")
    return 0


def cmd_bench(args, cfg: Config) -> int:
    from . import backend
    from .bench.raster import RASTER_HEADER, bench_raster
    from .io.outputs import write_json

    if args.dump_config:
        dump_config(cfg, args.dump_config)
    needs = {"run": "any dataset `onlinepg-ti run` reads", "keyframe": "any dataset `onlinepg-ti run` reads",
             "cluster": "a scene with priors; `onlinepg-ti synth DIR` makes one",
             "fuse": "a scene with priors; `onlinepg-ti synth DIR` makes one"}
    if args.what in needs and not args.scene:
        raise OnlinePGError(f"bench {args.what} needs --scene DIR ({needs[args.what]})")
    log = lambda s: print(s, flush=True)  # noqa: E731
    if args.what == "run":
        from .bench.run import bench_run, format_bench_run

        sets = list(args.overrides) + ([f"runtime.arch={args.archs[0]}"] if args.archs else [])
        rounds = args.repeat if args.repeat is not None else 3
        rows = bench_run(args.scene, args.work, sets, args.against, rounds=rounds, configs=args.config, log=log)
        print(format_bench_run(rows))
    else:
        archs = args.archs or (["cpu"] if args.what == "keyframe" else backend.available())
        for a in archs:
            backend.init(a)  # an unavailable arch is an error here too
        repeat = args.repeat if args.repeat is not None else (3 if args.what == "keyframe" else 5)
        if repeat < 1:
            raise OnlinePGError("--repeat must be >= 1")
    if args.what == "keyframe":
        from .bench.keyframe import bench_keyframe

        rows = bench_keyframe(args.scene, cfg, archs, probes=args.probes, rounds=repeat, at=args.at, log=log)
    elif args.what == "cluster":
        from .bench.panoptic import bench_cluster

        rows = bench_cluster(args.scene, archs, repeat=repeat)
    elif args.what == "fuse":
        from .bench.panoptic import bench_fuse

        rows = bench_fuse(args.scene, archs, repeat=max(1, min(repeat, 3)))
    if args.what in needs:
        if args.json:
            write_json(args.json, rows)
        return 0
    try:
        sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes]
    except ValueError:
        raise OnlinePGError(f"--sizes takes WxH, e.g. 640x480; got {args.sizes}") from None
    print(RASTER_HEADER)
    rows = bench_raster(archs, sizes, args.gaussians, repeat=repeat, with_numpy=not args.no_numpy,
                        forwards=args.forward, backwards=args.backward, bin_culls=args.bin_cull)
    if args.json:
        write_json(args.json, rows)
    return 0


COMMANDS = {"synth": cmd_synth, "info": cmd_info, "run": cmd_run, "render": cmd_render, "export": cmd_export,
            "batch": cmd_batch,
            "query": cmd_query,
            "eval": cmd_eval,
            "bench": cmd_bench}


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.cmd:
        parser.print_help()
        return 2
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s: %(message)s", stream=sys.stderr, force=True)
    try:
        cfg = load_config(args.config, _overrides(args))
        cfg = _with_layout_defaults(args, cfg)
        return COMMANDS[args.cmd](args, cfg)
    except DataError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (BackendError, OnlinePGError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        # every write is atomic: the files written before, and the last checkpoint, are whole
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"error: {where}no space left on the device ({exc.strerror}); the outputs and the checkpoint "
              "written before are intact: free space and rerun (with --resume if the run was checkpointed)",
              file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
