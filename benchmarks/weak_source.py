"""Depth error against the baseline of one weak source; prints one JSON line.

    python benchmarks/weak_source.py                       # 3 held-out scenes
    python benchmarks/weak_source.py --scenes 1 --ratios 0.001 0.1

Each held-out scene (``render_scene(HELDOUT_FIRST_SEED + i, 256, 320, 5)``)
is rendered again with its source 4 moved beside the reference, with the
reference's orientation, at ``ratio`` times the longest reference-source
baseline along the reference's x axis (the renderer's camera draw is
wrapped for this; everything else in the scene stays the same). For each
ratio: the mean AbsRel of the network's depth with all 4 sources
(``network``), refined (``refined``), and of the network with sources 1-3
only (``without``, the same for every ratio). ``gdmvs.api.WEAK_BASELINE``
is set from this curve; the estimate itself runs with the threshold at 0,
so that no source is dropped.
"""

from __future__ import annotations

import argparse
import json
import warnings
from unittest import mock

import gdmvs.api
import gdmvs.data.synthetic as syn
import gdmvs.data.synthetic.render as syn_render
from gdmvs import DepthPredictor


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=3)
    p.add_argument(
        "--ratios", type=float, nargs="+",
        default=[1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 0.1, 0.2],
    )  # fmt: skip
    args = p.parse_args()
    draw = syn_render._cameras  # render_scene draws its cameras with it

    def beside_the_reference(ratio: float | None):  # type: ignore[no-untyped-def]
        def cameras(seed, rig, h, w, n):  # type: ignore[no-untyped-def]
            cams = draw(seed, rig, h, w, n)
            if ratio is None:
                return cams
            K, R, C = cams.K.clone(), cams.R.clone(), cams.centres.clone()
            longest = float((C[1:5] - C[:1]).norm(dim=-1).max())
            R[4] = R[0]
            C[4] = C[0] + R[0][0] * ratio * longest
            return type(cams)(K, R, C)

        return cameras

    predict = DepthPredictor()
    seeds = [syn.HELDOUT_FIRST_SEED + i for i in range(args.scenes)]
    rows = {}
    for ratio in [None, *args.ratios]:
        sums = {"network": 0.0, "refined": 0.0, "without": 0.0}
        for seed in seeds:
            with mock.patch.object(syn_render, "_cameras", beside_the_reference(ratio)):
                s = syn.render_scene(seed, 256, 320, 5)
            runs = (("network", None, 5), ("refined", "patchmatch", 5), ("without", None, 4))
            for key, refine, views in runs:
                with mock.patch.object(gdmvs.api, "WEAK_BASELINE", 0.0), warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    r = predict(
                        s.images[0], s.images[1:views], s.K[:views], s.poses[:views], refine=refine
                    )
                sums[key] += float((r.depth / s.depths[0] - 1).abs().mean()) / len(seeds)
        rows["as rendered" if ratio is None else f"{ratio:g}"] = {
            k: round(v, 4) for k, v in sums.items()
        }
    print(json.dumps({"benchmark": "weak_source", "scenes": args.scenes, "abs_rel": rows}))


if __name__ == "__main__":
    main()
