"""Compare settings of the output instance layer (``fusion.instances`` and its options) on scenes, fusing each
scene once: the run (mapping off) is captured just before ``GlobalMap.grid`` and every variant reads its
outputs from the same fused map, so a variant costs seconds instead of a run.

    python tools/instance_variants.py SCENE... --work DIR [--set KEY=VALUE ...] [--out docs/results/instances_dev.json]

Use it on development seeds only; the figures reported for held-out seeds come from full runs
(``tools/make_results.py --sections panoptic``). A variant is ``name:key=value,key=value`` over the
``fusion.*`` settings read at output time (instances, fragment_ratio, consensus, cross_consensus, single_class
= true / false, split_consensus, min_instance_voxels, min_new_instance_voxels, split_instances). ``--set`` changes the captured run's settings (a capture is cached
per scene under ``--work``: give each ``--set`` its own folder).
"""
from __future__ import annotations

import argparse
import json
import pickle
import shutil
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

VARIANTS = [  # the dev table of docs/panoptic.md (docs/results/instances_dev.json)
    "paper:instances=paper",
    "completed:instances=completed,fragment_ratio=0,consensus=0,min_new_instance_voxels=0",
    "fragments:instances=completed,fragment_ratio=0.5,consensus=0,min_new_instance_voxels=0",
    "consensus_0.2:instances=completed,fragment_ratio=0.5,consensus=0.2,min_new_instance_voxels=0",
    "consensus_0.3:instances=completed,fragment_ratio=0.5,consensus=0.3,min_new_instance_voxels=0",
    "consensus_0.4:instances=completed,fragment_ratio=0.5,consensus=0.4,min_new_instance_voxels=0",
    "consensus_0.5:instances=completed,fragment_ratio=0.5,consensus=0.5,min_new_instance_voxels=0",
    "consensus_only_0.4:instances=completed,fragment_ratio=0,consensus=0.4,min_new_instance_voxels=0",
    "consensus_only_0.3:instances=completed,fragment_ratio=0,consensus=0.3,min_new_instance_voxels=0",
    "fragments_0.25_consensus_0.4:instances=completed,fragment_ratio=0.25,consensus=0.4,min_new_instance_voxels=0",
    # step 4's floor on the instances made from components no fused instance reaches (consensus 0.3)
    "new_60:instances=completed,fragment_ratio=0,consensus=0.3,min_new_instance_voxels=60",
    "new_150:instances=completed,fragment_ratio=0,consensus=0.3,min_new_instance_voxels=150",
    "new_300:instances=completed,fragment_ratio=0,consensus=0.3,min_new_instance_voxels=300",
    "new_600:instances=completed,fragment_ratio=0,consensus=0.3,min_new_instance_voxels=600",
    "new_none:instances=completed,fragment_ratio=0,consensus=0.3,min_new_instance_voxels=1000000000",
    "new_150_floor_60:instances=completed,fragment_ratio=0,consensus=0.3,min_new_instance_voxels=150,"
    "min_instance_voxels=60",
    # step 7's split of instances the masks keep apart (consensus 0.3, floor 150)
    "split_0.2:instances=completed,fragment_ratio=0,consensus=0.3,min_new_instance_voxels=150,split_consensus=0.2",
    "split_0.25:instances=completed,fragment_ratio=0,consensus=0.3,min_new_instance_voxels=150,split_consensus=0.25",
    "split_0.3:instances=completed,fragment_ratio=0,consensus=0.3,min_new_instance_voxels=150,split_consensus=0.3",
    "split_0.35:instances=completed,fragment_ratio=0,consensus=0.3,min_new_instance_voxels=150,split_consensus=0.35",
]
KEYS = ("mIoU", "PRQ_T", "PRQ_S")


def parse_variant(text: str):
    name, _, opts = text.partition(":")
    kv = {}
    for item in filter(None, opts.split(",")):
        k, _, v = item.partition("=")
        kv[k] = v if k in ("instances", "split_instances") else (v == "true" if k == "single_class" else float(v))
    return name, kv


def capture(scene: Path, work: Path, sets=()) -> dict:
    """The fused map, vocabulary and keyframe views of a run of ``scene`` with mapping off (cached)."""
    from onlinepg_ti import pipeline
    from onlinepg_ti.config import load_config
    from onlinepg_ti.panoptic import global_map

    state = work / "state.pkl"
    if state.exists():
        return pickle.loads(state.read_bytes())
    got = {}
    real = global_map.GlobalMap.grid

    def grab(self, text, *args, **kw):
        got.update(gmap=pickle.dumps(self), text=text, views=list(kw.get("views", args[5] if len(args) > 5 else ())))
        return real(self, text, *args, **kw)

    global_map.GlobalMap.grid = grab
    try:  # a consensus above 0 keeps the keyframe views; the variants choose their own
        cfg = load_config([], ["mapping.enabled=false", "fusion.consensus=0.99", *sets])
        pipeline.run(str(scene), str(work / "run"), cfg, evaluate=False, overwrite=True)
    finally:
        global_map.GlobalMap.grid = real
    state.write_bytes(pickle.dumps(got))
    return got


def evaluate(scene: Path, work: Path, variants, sets=()) -> dict:
    from onlinepg_ti.config import FusionConfig
    from onlinepg_ti.eval.evaluate import evaluate_run
    from onlinepg_ti.io.outputs import write_grid

    got = capture(scene, work, sets)
    out = {}
    for name, kv in variants:
        fc = FusionConfig(**{k: (int(v) if k.startswith("min_") else v) for k, v in kv.items()})
        gmap = pickle.loads(got["gmap"])
        grid = gmap.grid(got["text"], fc, got["views"] if fc.reads_views else [])
        d = work / name
        d.mkdir(parents=True, exist_ok=True)
        write_grid(d / "grid.npz", grid)
        shutil.copyfile(work / "run" / "text_embeddings.npz", d / "text_embeddings.npz")
        m = evaluate_run(d, scene)
        out[name] = {k: m[k] for k in KEYS}
        out[name]["instances"] = m["instances"]["totals"]
        (d / "grid.npz").unlink()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("--work", required=True, help="one cached capture per scene goes here")
    ap.add_argument("--variant", action="append", help="name:key=value,...; default: the dev table's")
    ap.add_argument("--set", action="append", default=[], dest="sets", metavar="KEY=VALUE",
                    help="a setting of the captured run (e.g. fusion.feature_keyframes=window)")
    ap.add_argument("--out", help="write the per-scene figures and the means here (JSON)")
    args = ap.parse_args()
    from onlinepg_ti import backend

    backend.init("cpu")
    variants = [parse_variant(v) for v in (args.variant or VARIANTS)]
    rows = {}
    for sc in map(Path, args.scenes):
        rows[sc.name] = evaluate(sc, Path(args.work) / sc.name, variants, args.sets)
        print(sc.name, {v: r["PRQ_T"] for v, r in rows[sc.name].items()}, flush=True)
    means = {v: {k: round(statistics.mean(r[v][k] for r in rows.values()), 2) for k in KEYS} for v, _ in variants}
    print("| variant | " + " | ".join(KEYS) + " |\n|---|" + "---|" * len(KEYS))
    for v, m in means.items():
        print(f"| {v} | " + " | ".join(f"{m[k]:.2f}" for k in KEYS) + " |")
    if args.out:
        Path(args.out).write_text(json.dumps({"sets": args.sets, "variants": dict(variants), "scenes": rows, "mean": means},
                                             indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
