"""The PatchMatch refinement's ablation on both benchmarks; prints one JSON line.

    python benchmarks/ablate_patchmatch.py                 # 10 held-out scenes + the real pair
    python benchmarks/ablate_patchmatch.py --scenes 50 --rows default no_prior

Each row changes one setting of ``PatchMatchConfig()`` (the shipped
defaults) and nothing else, but the rows named after a release.
``previous_default`` is the last release's defaults (``LAST`` below: the
prior at weight 0.25 and scale 0.1, two iterations at the quarter level,
``view_sigma=0.2``, no median between the finest level's iterations);
``last_prior``, ``last_iters``, ``last_view_sigma`` and
``no_median_between`` put back one part each, ``prior_0.02``,
``prior_scale_0.1`` and ``iters_322`` are neighbours of today's values.
``two_stops_ago`` is also the plane median of the release before
(one pass of 25 samples over 13 x 13 pixels, votes weighted by colour
alone: ``median_cost_scale=0, median_passes=1, median_radius=3,
median_step=2``; ``median_no_cost`` and ``median_1_pass`` change one each
from today's, ``median_3_passes`` and ``median_step_3`` go the other way,
``median_final_only`` and ``median_levels_only`` keep one of its places),
``three_stops_ago`` has no plane median at all, ``four_stops_ago`` also
grey levels at every level (``colour_coarse=False``) and the network's
depth as the prior at every level (``coarse_prior_cost=0``;
``no_colour_coarse`` and ``no_coarse_prior`` change one each,
``coarse_prior_all`` takes the coarse plane wherever its window had
texture), and ``five_stops_ago`` also one iteration at full resolution
(``iters=(2, 2, 1)``) with the normals perturbed there
(``perturb_normal_finest=True``; ``one_fine_iter``, ``iters=(4, 2, 1)``,
and ``perturb_normal_finest`` change one each from today's). Rows that
changed one setting from older defaults keep their names:
``outside_cost_2`` (a source that does not see a plane costs more than
any match), ``prior_0.5``, ``no_speckles`` (``speckle_size=0``),
``sigma_color_0.2`` and ``weak_match_0.3``. ``two_levels`` drops the
quarter-resolution level, ``one_level`` runs four iterations at full
resolution only. ``sparse_9x9`` is the window of an older release
(``window_radius=4, window_step=2``: 5 x 5 samples over 9 x 9 pixels;
today's is the checkerboard of a 7 x 7 window, 25 samples, and
``dense_7x7`` all 49). ``min_texture_*`` leave more (or fewer) of the
weakest windows to the prior, ``speckle_50`` and ``speckle_200`` change
the speckle filter's largest segment. ``seed_1`` and ``seed_2`` draw other random
planes and perturbations: the spread of the default row's figures.
``network`` is the bundled network's own output,
the seed every other row refines. ``geometric`` adds the scene's second,
geometric-consistency pass (``geometric_consistency_pass``) to the default
row: every view of the scene is refined first (each as the reference, the
others its sources), then the reference again against the others' depth;
``pass2_only`` is its control, the same second pass with
``geometric_weight=0`` (one more full-resolution iteration, no geometry).
Their seconds are the reference's two passes (the other views' first passes
are shared work of a scene run, not counted). The network runs once per image, so every
row refines the same depth and confidence. Held-out: the first ``--scenes``
scenes of ``heldout_scenes(50, 256, 320, 5)``; AbsRel, delta < 1.05 and
< 1.01 over all pixels, and the seconds per scene of the refinement alone.
Real: the Middlebury pair of ``eval_real.py`` at 640 px wide, its metrics
and the refinement's seconds. The table in docs/design.md comes from this
script.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import eval_real

from gdmvs import DepthPredictor
from gdmvs.data.synthetic import heldout_scenes
from gdmvs.patchmatch import PatchMatchConfig, geometric_consistency_pass, patchmatch_refine

# The last release's defaults where this one's differ (docs/design.md, step 9).
LAST: dict[str, object] = {
    "prior_weight": 0.25,
    "prior_scale": 0.1,
    "iters": (2, 2, 2),
    "view_sigma": 0.2,
    "median_between": False,
}
ROWS: dict[str, dict[str, object]] = {
    "network": {},
    "default": {},
    "no_network_seed": {"use_network_seed": False},
    "no_propagation": {"use_propagation": False},
    "no_prior": {"prior_weight": 0.0},
    "view_selection_top2": {"view_selection": "topk", "top_k": 2},
    "view_selection_mean": {"view_selection": "topk", "top_k": 64},
    "no_occlusion_fill": {"fill_occluded": False},
    "one_level": {"iters": (4,)},
    "no_bilateral": {"sigma_color": 0.0},
    "dense_5x5": {"window_radius": 2, "window_pattern": "grid"},
    "dense_7x7": {"window_pattern": "grid"},
    "colour": {"colour": True},
    "subpixel_0.5": {"subpixel_px": 0.5},
    "subpixel_0.25": {"subpixel_px": 0.25},
    "propagate_all8": {"propagate_best": 8},
    "propagate_best4": {"propagate_best": 4},
    "two_levels": {"iters": (2, 2)},
    "no_edge_fill": {"edge_fill": False},
    "no_speckles": {"speckle_size": 0},
    "previous_default": dict(LAST),
    "last_prior": {k: LAST[k] for k in ("prior_weight", "prior_scale")},
    "last_iters": {"iters": LAST["iters"]},
    "last_view_sigma": {"view_sigma": LAST["view_sigma"]},
    "no_median_between": {"median_between": False},
    "prior_0.02": {"prior_weight": 0.02},
    "prior_scale_0.1": {"prior_scale": 0.1},
    "iters_322": {"iters": (3, 2, 2)},
    "two_stops_ago": {
        **LAST,
        "median_cost_scale": 0.0,
        "median_passes": 1,
        "median_radius": 3,
        "median_step": 2,
    },
    "median_no_cost": {"median_cost_scale": 0.0},
    "median_1_pass": {"median_passes": 1},
    "median_3_passes": {"median_passes": 3},
    "median_step_3": {"median_step": 3},
    "median_final_only": {"median_levels": False, "median_between": False},
    "median_levels_only": {"median_passes": 0, "median_between": False},
    "no_colour_coarse": {"colour_coarse": False},
    "no_coarse_prior": {"coarse_prior_cost": 0.0},
    "coarse_prior_all": {"coarse_prior_cost": 2.0},
    "one_fine_iter": {"iters": (4, 2, 1)},
    "perturb_normal_finest": {"perturb_normal_finest": True},
    "three_stops_ago": {**LAST, "median_passes": 0, "median_levels": False},
    "four_stops_ago": {
        **LAST,
        "colour_coarse": False,
        "coarse_prior_cost": 0.0,
        "median_passes": 0,
        "median_levels": False,
    },
    "five_stops_ago": {
        **LAST,
        "colour_coarse": False,
        "coarse_prior_cost": 0.0,
        "median_passes": 0,
        "median_levels": False,
        "iters": (2, 2, 1),
        "perturb_normal_finest": True,
    },
    "sigma_color_0.2": {"sigma_color": 0.2},
    "weak_match_0.3": {"weak_match_cost": 0.3},
    "outside_cost_2": {"outside_cost": 2.0},
    "prior_0.5": {"prior_weight": 0.5},
    "sparse_9x9": {"window_radius": 4, "window_step": 2},
    "min_texture_0.001": {"min_texture": 1e-3},
    "min_texture_0.003": {"min_texture": 3e-3},
    "min_texture_0.004": {"min_texture": 4e-3},
    "speckle_50": {"speckle_size": 50},
    "speckle_200": {"speckle_size": 200},
    "seed_1": {"seed": 1},
    "seed_2": {"seed": 2},
    "geometric": {},
    "pass2_only": {"geometric_weight": 0.0},
}
SECOND_PASS = ("geometric", "pass2_only")


def first_passes(predict, images, K, poses, ref_depth):
    """Every view refined with the defaults as the reference (the others its sources).

    View 0's first pass is ``ref_depth`` (already computed); returns the
    ``(V, H, W)`` depths, the ``(V, H, W)`` network confidences and the
    source lists.
    """
    V = len(images)
    sources = [[u for u in range(V) if u != v] for v in range(V)]
    depths, confs = [], []
    for v in range(V):
        idx = [v, *sources[v]]
        seed = predict(images[v], images[idx[1:]], K[idx], poses[idx], refine=None)
        confs.append(seed.confidence)
        depths.append(
            ref_depth
            if v == 0
            else patchmatch_refine(
                images[idx], K[idx], poses[idx], seed.depth, seed.confidence
            ).depth
        )
    return torch.stack(depths), torch.stack(confs), sources


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=10)
    p.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    p.add_argument("--width", type=int, default=640)
    args = p.parse_args()
    predict = DepthPredictor()
    scenes = heldout_scenes(args.scenes, 256, 320, 5)
    seeds = [predict(s.images[0], s.images[1:], s.K, s.poses, refine=None) for s in scenes]
    pair = eval_real.load_pair()
    H, W = pair.depth.shape
    x = eval_real.resized_inputs(pair, args.width)
    real_seed = predict(x.left, [x.right], x.K, x.poses, refine=None)

    def refine(images, K, poses, seed, cfg, name, scene_cache, key):
        """The row's depth of view 0 and the seconds it took."""
        t0 = time.perf_counter()
        if name not in SECOND_PASS:
            depth = patchmatch_refine(images, K, poses, seed.depth, seed.confidence, cfg).depth
            return depth, time.perf_counter() - t0
        if key not in scene_cache:
            t0 = time.perf_counter()
            first = patchmatch_refine(images, K, poses, seed.depth, seed.confidence).depth
            first_seconds = time.perf_counter() - t0
            scene_cache[key] = (*first_passes(predict, images, K, poses, first), first_seconds)
        depths, confs, sources, first_seconds = scene_cache[key]
        t0 = time.perf_counter()
        out = geometric_consistency_pass(images, K, poses, depths, sources, confs, cfg, views=[0])
        return out[0].depth, first_seconds + time.perf_counter() - t0

    cache: dict[object, tuple] = {}
    rows = {}
    for name in args.rows:
        cfg = PatchMatchConfig(**ROWS[name]) if name != "network" else None  # type: ignore[arg-type]
        abs_rel = d105 = d101 = 0.0
        n, seconds = 0, 0.0
        for s, seed in zip(scenes, seeds, strict=True):
            depth = seed.depth
            if cfg is not None:
                depth, took = refine(s.images, s.K, s.poses, seed, cfg, name, cache, id(s))
                seconds += took
            ratio = depth / s.depths[0]
            worst = torch.maximum(ratio, 1 / ratio)
            abs_rel += float((ratio - 1).abs().sum())
            d105 += float((worst < 1.05).sum())
            d101 += float((worst < 1.01).sum())
            n += ratio.numel()
        held = {
            "abs_rel": round(abs_rel / n, 4),
            "delta_1.05": round(d105 / n, 4),
            "delta_1.01": round(d101 / n, 4),
            "seconds_per_scene": round(seconds / len(scenes), 2),
        }
        depth, took = real_seed.depth, 0.0
        if cfg is not None:
            depth, took = refine(x.images, x.K, x.poses, real_seed, cfg, name, cache, "real")
        real = {
            **eval_real.scores(eval_real._resize_inverse(depth.double().numpy(), (H, W)), pair),
            "seconds": round(took, 2),
        }
        rows[name] = {
            "changes": {k: str(v) for k, v in ROWS[name].items()},
            "heldout": held,
            "real": real,
        }
    print(json.dumps({"benchmark": "ablate_patchmatch", "scenes": args.scenes, "rows": rows}))


if __name__ == "__main__":
    main()
