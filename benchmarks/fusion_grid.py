"""Precision and recall of fused clouds for a grid of fusion settings; prints one JSON line.

    python benchmarks/fusion_grid.py                  # 5 held-out scenes, refined depth
    python benchmarks/fusion_grid.py --scenes 10 --refine none

The scenes are the first ``--scenes`` of ``heldout_scenes(n, 256, 320, 5)``.
Every view's depth is estimated with the bundled weights and its 4 sources
(``estimate_depth``, refined by default) and set to 0 where ``seen`` is
False, as ``gdmvs depth`` writes it; then ``gdmvs.fusion.fuse_depth_maps``
fuses the 5 depth maps for each setting of the grid (``min_consistent`` x
``max_rel_depth`` x ``max_reproj_px``), and the cloud is scored by
``gdmvs.metrics.pointcloud_metrics`` against the true surface (every view's
true depth back-projected) with a threshold of 1% of the scene's mean depth.
Each row is the mean over the scenes: points, accuracy (mean distance to the
truth), precision, recall and F-score. The table in docs/performance.md
comes from this script.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from colmap_fusion import score, truth_points

from gdmvs import DepthPredictor
from gdmvs.data.synthetic import heldout_scenes
from gdmvs.fusion import fuse_depth_maps

GRID = {
    "min_consistent": (1, 2, 3),
    "max_rel_depth": (0.01, 0.02, 0.05),
    "max_reproj_px": (1.0, 2.0),
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=5)
    p.add_argument("--refine", default="patchmatch", choices=["patchmatch", "none"])
    args = p.parse_args()
    refine = None if args.refine == "none" else args.refine
    predict = DepthPredictor()
    keys = list(GRID)
    sums: dict[tuple[float, ...], dict[str, float]] = {}
    for s in heldout_scenes(args.scenes, 256, 320, 5):
        V = len(s.images)
        depths = []
        for v in range(V):
            order = [v, *(j for j in range(V) if j != v)]
            r = predict(s.images[v], s.images[order[1:]], s.K[order], s.poses[order], refine=refine)
            depths.append(torch.where(r.seen, r.depth, torch.zeros_like(r.depth)))
        truth = truth_points(s)
        threshold = 0.01 * float(s.depths.mean())
        for values in itertools.product(*GRID.values()):
            cloud = fuse_depth_maps(
                depths, list(s.images), s.K, s.poses, progress=False,
                **dict(zip(keys, values, strict=True)),  # type: ignore[arg-type]
            )  # fmt: skip
            row = score(np.asarray(cloud.xyz), truth, threshold)
            acc = sums.setdefault(values, {"scenes_with_points": 0.0})
            # An empty cloud has recall 0 and no accuracy: that is averaged over the others.
            acc["scenes_with_points"] += float(row["points"] > 0)
            for k in ("points", "accuracy", "precision", "recall", "fscore"):
                acc[k] = acc.get(k, 0.0) + float(row.get(k, 0.0))
    rows = []
    for values, acc in sums.items():
        n_acc = acc.pop("scenes_with_points")
        row = {k: round(v / args.scenes, 4) for k, v in acc.items()}
        row["points"] = round(acc["points"] / args.scenes)
        row["accuracy"] = round(acc["accuracy"] / n_acc, 4) if n_acc else None
        rows.append({**dict(zip(keys, values, strict=True)), **row})
    print(json.dumps({"benchmark": "fusion_grid", "scenes": args.scenes, "refine": args.refine,
                      "rows": rows}))  # fmt: skip


if __name__ == "__main__":
    main()
