"""Where the real pair's bad-2 pixels are, for the refinement and SGBM; prints one JSON line.

    python benchmarks/real_breakdown.py

The pair, sizes and methods are ``eval_real.py``'s (640 px wide, default
settings). Its pixels with ground truth are split by visibility in the right
image, from a z-buffer of the ground-truth disparity per row: ``outside``
(the match lands left of the right image), ``occluded`` (a pixel of more
than 1 px larger disparity lands on the same right pixel), and the visible
rest as ``edge`` (a disparity jump of more than 2 px within 2 px),
``weak_texture`` (the lowest quarter of the 7x7 mean Sobel magnitude) and
``rest``. Each group reports its share of the pixels, the fraction of it
off by more than 2 px of disparity, and its part of the total bad-2 (in
points of percent). The table in docs/design.md comes from this script.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import eval_real


def groups(pair: eval_real.RealPair) -> dict[str, np.ndarray]:
    """``(H, W)`` bool masks of the pixels with ground truth, by visibility and texture."""
    from scipy import ndimage

    valid = pair.depth > 0
    gd = np.nan_to_num(pair.disparity)
    H, W = gd.shape
    target = np.arange(W)[None].astype(float) - gd
    inside = (target >= 0) & valid
    cols = np.round(target).astype(int).clip(0, W - 1)
    occluded = np.zeros_like(valid)
    for y in range(H):
        nearest = np.full(W, -1.0)
        np.maximum.at(nearest, cols[y][inside[y]], gd[y][inside[y]])
        occluded[y] = inside[y] & (gd[y] < nearest[cols[y]] - 1.0)
    grey = pair.left.mean(-1)
    texture = ndimage.uniform_filter(np.hypot(ndimage.sobel(grey, 1), ndimage.sobel(grey, 0)), 7)
    edge = ndimage.maximum_filter(gd, 5) - ndimage.minimum_filter(gd, 5) > 2
    visible = inside & ~occluded
    weak = texture < np.percentile(texture[visible], 25)
    return {
        "outside": valid & ~inside,
        "occluded": occluded,
        "edge": visible & edge,
        "weak_texture": visible & ~edge & weak,
        "rest": visible & ~edge & ~weak,
    }


def breakdown(depth: np.ndarray, pair: eval_real.RealPair, masks: dict[str, np.ndarray]) -> dict:
    valid = pair.depth > 0
    disp = eval_real.F_PX * eval_real.BASELINE_MM / depth - (eval_real.CX1 - eval_real.CX0)
    bad = np.abs(disp - np.nan_to_num(pair.disparity)) > 2
    n = valid.sum()
    return {
        name: {
            "share": round(float(m.sum() / n), 4),
            "bad2": round(float((bad & m).sum() / max(m.sum(), 1)), 4),
            "bad2_points": round(float(100 * (bad & m).sum() / n), 2),
        }
        for name, m in masks.items()
    }


def main() -> None:
    from gdmvs.weights import bundled_weights_path

    pair = eval_real.load_pair()
    masks = groups(pair)
    refined, _ = eval_real.run_gdmvs(
        str(bundled_weights_path()), pair, 640, None, refine="patchmatch"
    )
    out = {
        "benchmark": "real_breakdown",
        "refined": breakdown(refined, pair, masks),
        "opencv_sgbm": breakdown(eval_real.run_sgbm(pair, 640), pair, masks),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
