"""Class-query scores of saved runs under two instance scores, with the ceiling (eval/queries.py):

  - ``voxel_mean``: an instance scored by the mean of its voxels' relevances (the earlier default);
  - ``instance_feature``: by the relevance of its fused feature (the default, ``query/relevance.py``);
  - ``ceiling``: the GT objects as the instances (``eval.queries.gt_regions``).

    python tools/query_scores.py RUN SCENE [RUN SCENE ...] [--out docs/results/query_score_dev.json] [--about TEXT]

Use it on development seeds: it is how the default score was chosen (docs/panoptic.md, Queries).
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))


def scores(run: Path, scene: Path) -> dict:
    from onlinepg_ti.eval.evaluate import project_to_points
    from onlinepg_ti.eval.queries import class_query_scores, score_ranking
    from onlinepg_ti.io.groundtruth import read_ground_truth
    from onlinepg_ti.io.outputs import read_grid
    from onlinepg_ti.io.priors import read_text_embeddings
    from onlinepg_ti.labels import canonical_name
    from onlinepg_ti.query.relevance import vocabulary_relevance

    grid, gt = read_grid(run / "grid.npz"), read_ground_truth(scene)
    text = read_text_embeddings(run / "text_embeddings.npz")
    F, C, T = grid["F"], grid["C"], grid["T"].astype(np.int64)
    centers = (grid["coords"].astype(np.float64) + 0.5) * grid["voxel_size"]
    pred_inst, point_voxel = project_to_points(centers, [T, np.arange(len(F))], gt.points.astype(np.float64), 0.05)
    new = class_query_scores(F, C, T, text.names, text.embeddings, gt, pred_inst, point_voxel=point_voxel)
    cos, rel = vocabulary_relevance(F, C, text.embeddings)
    has = T >= 0
    ids, inv = np.unique(T[has], return_inverse=True)
    n = np.bincount(inv)
    index = {canonical_name(x): i for i, x in enumerate(text.names)}
    classes = [gt.names.index(name) for name in new["classes"]]
    cols = [index[canonical_name(gt.names[c])] for c in classes]

    def rank(col):
        mrel = np.bincount(inv, weights=rel[has, col]) / n
        mcos = np.bincount(inv, weights=cos[has, col]) / n
        return [{"id": int(ids[k]), "relevance": float(mrel[k])} for k in np.lexsort((-mcos, -mrel))]

    old = score_ranking(gt, classes, cols, rank, pred_inst, new["top"])
    mean = lambda per, k: round(float(np.mean([v[k] for v in per.values()])), 2)
    return {"voxel_mean": {k: mean(old, k) for k in ("precision", "recall")},
            "instance_feature": {k: new[k] for k in ("precision", "recall")}, "ceiling": new["ceiling"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("pairs", nargs="+", help="RUN SCENE pairs")
    ap.add_argument("--out")
    ap.add_argument("--about", default="", help="how the runs were made, kept in --out")
    a = ap.parse_args(argv)
    if len(a.pairs) % 2:
        ap.error("give RUN SCENE pairs")
    rows = {}
    for run, scene in zip(a.pairs[::2], a.pairs[1::2]):
        rows[Path(scene).name] = scores(Path(run), Path(scene))
        print(Path(scene).name, json.dumps(rows[Path(scene).name]), flush=True)
    groups = {}  # scenes by name less their seed (room_realistic_s3 -> room_realistic)
    for name, r in rows.items():
        groups.setdefault(re.sub(r"_s\d+$", "", name), []).append(r)
    mean = {g: {s: {k: round(float(np.mean([r[s][k] for r in rs])), 2) for k in ("precision", "recall")}
                for s in ("voxel_mean", "instance_feature", "ceiling")} for g, rs in groups.items()}
    for g, m in mean.items():
        print("mean", g, json.dumps(m))
    if a.out:
        Path(a.out).write_text(json.dumps({"scenes": rows, "mean": mean, "about": a.about,
                                           "command": "python tools/query_scores.py " + " ".join(a.pairs)},
                                          indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
