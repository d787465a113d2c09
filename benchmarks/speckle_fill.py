"""How the refinement's speckles are filled, and what another fill would give; prints one JSON line.

    python benchmarks/speckle_fill.py                  # 20 held-out scenes + the real pair
    python benchmarks/speckle_fill.py --scenes 50

A *speckle* is a small segment of the refined depth that the refinement
removes and fills (``PatchMatchResult.speckle``, docs/design.md step 8).
Today's fill is the hidden pixels' fill: the farther of the nearest kept
pixels along the epipolar line, its plane continued. This script scores,
on the speckle pixels only (delta < 1.05, ``"speckle_delta_1.05"``), that
fill (``background``) against the search's own plane there (``search``,
what the filter removed; the same run with ``speckle_size=0``), the
network's depth (``network``), and planes taken from the nearest kept
pixel in each of the four image directions (rows and columns, each plane
continued to the pixel): the one closest to the geometric mean of the
search's and the network's depth (``nearest_plane``), and the best of the
four when the ground truth chooses (``nearest_plane_oracle``). For
``nearest_plane`` it also gives the whole image's metrics with that fill in
place of today's, on the held-out scenes (AbsRel, delta < 1.05) and on the
real pair of ``eval_real.py`` (its metrics at 640 px wide), beside today's
(``"whole"``), and the same held-out figure with the alternative kept 2
and 5 px away from hidden pixels (``"away_from_hidden"``). Bundled
weights, default ``PatchMatchConfig()``; docs/design.md ("What limits the
held-out set") quotes it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

sys.path.insert(0, str(Path(__file__).resolve().parent))
import eval_real

from gdmvs import DepthPredictor
from gdmvs import geometry as G
from gdmvs.data.synthetic import heldout_scenes
from gdmvs.patchmatch import PatchMatchConfig, PatchMatchResult, patchmatch_refine, plane_depth_at


def nearest_kept(keep: Tensor, dim: int, backwards: bool) -> Tensor:
    """Index along ``dim`` of the nearest ``keep`` pixel before (or after) each pixel.

    Args:
        keep: ``(H, W)`` bool.
        dim: 1 along the rows, 0 along the columns.
        backwards: look towards higher indices instead of lower.

    Returns:
        ``(H, W)`` long, the index (the pixel's own where it is kept), -1 where none.
    """
    k = keep if dim == 1 else keep.T
    k = k.flip(1) if backwards else k
    idx = torch.arange(k.shape[1]).expand_as(k)
    last = torch.cummax(torch.where(k, idx, torch.full_like(idx, -1)), dim=1).values
    if backwards:
        last = torch.where(last >= 0, k.shape[1] - 1 - last, last).flip(1)
    return last if dim == 1 else last.T


def direction_planes(res: PatchMatchResult, K_ref: Tensor) -> Tensor:
    """The kept planes nearest each pixel in the four image directions, continued to it.

    Args:
        res: a refinement's result (kept: neither hidden nor a speckle).
        K_ref: ``(3, 3)`` the reference's intrinsics.

    Returns:
        ``(4, H, W)`` depth, NaN where a direction has no kept pixel or its
        plane misses the pixel's ray.
    """
    H, W = res.depth.shape
    keep = ~res.hidden & ~res.speckle
    rays = G.unproject(G.pixel_grid(H, W, torch.float32), torch.ones(H * W), K_ref.float())
    rays = rays.reshape(H, W, 3)
    inv = 1 / res.depth
    v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    out = []
    for dim in (0, 1):
        for backwards in (False, True):
            j = nearest_kept(keep, dim, backwards)
            jv, ju = (j.clamp(min=0), u) if dim == 0 else (v, j.clamp(min=0))
            i = plane_depth_at(inv[jv, ju], res.normals[jv, ju], rays[jv, ju], rays)
            out.append(torch.where((j >= 0) & (i > 0), 1 / i, torch.full_like(i, float("nan"))))
    return torch.stack(out)


def closest(ref: Tensor, candidates: Tensor) -> Tensor:
    """``(H, W)``: of ``(C, H, W)`` candidate depths, the one nearest ``ref`` in log depth."""
    dist = (candidates / ref).log().abs().nan_to_num(nan=float("inf"))
    return candidates.gather(0, dist.argmin(0, keepdim=True))[0]


def within(depth: Tensor, gt: Tensor, tol: float = 1.05) -> Tensor:
    return torch.maximum(depth / gt, gt / depth) < tol


def fills(images, K, poses, seed_depth, seed_conf) -> dict[str, Tensor]:
    """Today's refined depth and the alternatives' depths on its speckles."""
    res = patchmatch_refine(images, K, poses, seed_depth, seed_conf)
    search = patchmatch_refine(
        images, K, poses, seed_depth, seed_conf, PatchMatchConfig(speckle_size=0)
    ).depth
    planes = direction_planes(res, K[0])
    pick = closest((search * seed_depth).sqrt(), planes)
    return {
        "speckle": res.speckle,
        "hidden": res.hidden,
        "background": res.depth,
        "search": search,
        "network": seed_depth,
        "nearest_plane": torch.where(res.speckle & pick.isfinite(), pick, res.depth),
        "planes": planes,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=20)
    args = p.parse_args()
    predict = DepthPredictor()
    names = ("background", "search", "network", "nearest_plane", "nearest_plane_oracle")
    hits = dict.fromkeys(names, 0)
    whole = {"background": [0.0, 0.0], "nearest_plane": [0.0, 0.0]}
    away = {2: 0.0, 5: 0.0}
    n_speckle = n_pixels = 0
    for s in heldout_scenes(args.scenes, 256, 320, 5):
        seed = predict(s.images[0], s.images[1:], s.K, s.poses, refine=None)
        f = fills(s.images, s.K, s.poses, seed.depth, seed.confidence)
        gt, m = s.depths[0], f["speckle"]
        n_speckle += int(m.sum())
        n_pixels += gt.numel()
        for name in names[:4]:
            hits[name] += int(within(f[name], gt)[m].sum())
        oracle = (within(f["planes"], gt) & f["planes"].isfinite()).any(0)
        hits["nearest_plane_oracle"] += int(oracle[m].sum())
        for name in whole:
            whole[name][0] += float((f[name] / gt - 1).abs().sum())
            whole[name][1] += float(within(f[name], gt).sum())
        for r in away:
            near = F.max_pool2d(f["hidden"].float()[None, None], 2 * r + 1, 1, r)[0, 0] > 0
            depth = torch.where(near, f["background"], f["nearest_plane"])
            away[r] += float(within(depth, gt).sum())

    pair = eval_real.load_pair()
    H, W = pair.depth.shape
    x = eval_real.resized_inputs(pair, 640)
    seed = predict(x.left, [x.right], x.K, x.poses, refine=None)
    f = fills(x.images, x.K, x.poses, seed.depth, seed.confidence)

    def real(depth: Tensor) -> dict[str, float]:
        return eval_real.scores(eval_real._resize_inverse(depth.double().numpy(), (H, W)), pair)

    print(
        json.dumps(
            {
                "benchmark": "speckle_fill",
                "scenes": args.scenes,
                "speckle_share": round(n_speckle / n_pixels, 4),
                "speckle_delta_1.05": {k: round(v / n_speckle, 4) for k, v in hits.items()},
                "whole": {
                    k: {
                        "heldout_abs_rel": round(v[0] / n_pixels, 4),
                        "heldout_delta_1.05": round(v[1] / n_pixels, 4),
                        "real": real(f[k]),
                    }
                    for k, v in whole.items()
                },
                "away_from_hidden": {f"{r}px": round(v / n_pixels, 4) for r, v in away.items()},
                "real_speckle_share": round(float(f["speckle"].float().mean()), 4),
            }
        )
    )


if __name__ == "__main__":
    main()
