"""Where a model's delta < 1.05 misses lie on the held-out procedural set; prints one JSON line.

    python benchmarks/heldout_breakdown.py                      # bundled weights, 50 scenes
    python benchmarks/heldout_breakdown.py runs/a/final.safetensors --scenes 10

Each reference pixel is put in one of three groups, from the ground truth alone:

- *edge*: within 2 px of a depth jump of more than 5% (``depth_edges``);
- *not visible*: its ground-truth point lands in no source, or lands behind
  that source's own surface (``seen_by_sources``, 1% depth tolerance);
- *interior*: the rest, the pixels a matcher should get right.

The figures: the fraction of pixels in each group, delta < 1.05 within each,
and the ceiling a 1/4-resolution output sets (the ground truth average-pooled
4x and bilinearly upsampled back, scored the same way). Interior pixels are
also binned by their *tolerance* (``pixel_tolerance``): how far a 5% depth
error moves the match in the source that sees it best, i.e. how precise the
match must be, in image pixels, for the pixel to count. And they are binned
by how far off the network's own intermediate depths were there: the 1/16
global-search initialisation and the coarse stage's last iteration (1/4),
each read at the nearest stage pixel (``gdmvs.sampling.stride_nearest``),
so the final score can be set against the start it had. See
docs/weights.md ("What limits delta < 1.05").

The same groups and tolerance bins are reported for the PatchMatch
refinement of the network's output (``"refined"``; ``--no-refine`` skips
it), whose misses docs/design.md discusses. Its misses are also split by
cause (``"misses"``, fractions of all pixels): ``hidden`` (no source sees
the refined point: filled), ``speckle`` (removed as a speckle and filled),
``untextured`` (no texture in the window: the prior kept the seed),
``search`` (matched, and the true plane, from the ground truth's depth and
normals, costs less than the one found under the same view weights: more
search would find it) and ``data`` (matched, and the found plane costs
less: the cost itself prefers the wrong plane).
"""

from __future__ import annotations

import argparse
import json

import torch
import torch.nn.functional as F
from torch import Tensor

from gdmvs import geometry as G
from gdmvs.data.synthetic import heldout_scenes
from gdmvs.patchmatch import PatchMatchConfig, PatchMatchResult, patchmatch_refine, plane_costs
from gdmvs.sampling import stride_nearest
from gdmvs.weights import bundled_weights_path, load_model


def project_into_sources(depth: Tensor, K: Tensor, poses: Tensor) -> tuple[Tensor, Tensor]:
    """Where each reference pixel's point at ``depth`` lands in every source (float64).

    Args:
        depth: ``(H, W)`` reference depth.
        K: ``(V, 3, 3)`` intrinsics, view 0 the reference.
        poses: ``(V, 4, 4)`` world-to-camera.

    Returns:
        ``(uv, z)``: ``(V - 1, H W, 2)`` source pixels and ``(V - 1, H W)``
        source depths (meaningful where ``z > 0``).
    """
    Kd, T = K.double(), poses.double()
    H, W = depth.shape
    pts = G.unproject(G.pixel_grid(H, W, torch.float64), depth.double().reshape(-1), Kd[0])
    src = G.transform_points(G.relative_pose(T[0], T[1:]), pts.expand(T.shape[0] - 1, -1, -1))
    z = src[..., 2]
    return G.project(src, Kd[1:]), z


def seen_by_sources(depths: Tensor, K: Tensor, poses: Tensor, tol: float = 0.01) -> Tensor:
    """Which reference pixels each source sees.

    Args:
        depths: ``(V, H, W)`` ground-truth depth of every view; view 0 is the reference.
        K: ``(V, 3, 3)`` intrinsics.
        poses: ``(V, 4, 4)`` world-to-camera.
        tol: relative depth agreement that counts as the same surface.

    Returns:
        ``(V - 1, H, W)`` bool: the pixel's point projects inside the source
        (nearest pixel), in front of it, where the source's own depth agrees
        within ``tol``.
    """
    H, W = depths.shape[-2:]
    uv, z = project_into_sources(depths[0], K, poses)
    ui, vi = uv[..., 0].round().long(), uv[..., 1].round().long()
    inside = (z > 0) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    views = torch.arange(1, depths.shape[0])[:, None]
    there = depths.double()[views, vi.clamp(0, H - 1), ui.clamp(0, W - 1)]
    return (inside & ((there - z).abs() < tol * z)).reshape(-1, H, W)


def pixel_tolerance(
    depth: Tensor, K: Tensor, poses: Tensor, seen_by: Tensor | None = None, delta: float = 1.05
) -> Tensor:
    """How far a depth error of ``delta`` moves each pixel's match, in the source it moves most.

    Args:
        depth: ``(H, W)`` reference ground truth.
        K: ``(V, 3, 3)`` intrinsics, view 0 the reference.
        poses: ``(V, 4, 4)`` world-to-camera.
        seen_by: ``(V - 1, H, W)`` bool, the sources to consider per pixel (all if ``None``).
        delta: the depth ratio.

    Returns:
        ``(H, W)`` float64 pixels: max over sources of the distance between the
        projections of depth ``Z`` and ``delta Z`` (0 where no source counts).
    """
    near, _ = project_into_sources(depth, K, poses)
    far, _ = project_into_sources(delta * depth, K, poses)
    shift = (near - far).norm(dim=-1)
    if seen_by is not None:
        shift = torch.where(seen_by.reshape(shift.shape), shift, torch.zeros_like(shift))
    best: Tensor = shift.amax(dim=0)
    return best.reshape(depth.shape)


def depth_edges(depth: Tensor, jump: float = 0.05, radius: int = 2) -> Tensor:
    """``(H, W) -> (H, W)`` bool: a log-depth spread over ``jump`` within ``radius`` px."""
    log = depth.log()[None, None]
    k = 2 * radius + 1
    spread = F.max_pool2d(log, k, 1, radius) + F.max_pool2d(-log, k, 1, radius)
    return spread[0, 0] > jump


def depth_ratio(depth: Tensor, gt: Tensor) -> Tensor:
    """``max(d/gt, gt/d)`` per pixel, the quantity delta thresholds."""
    r = depth / gt
    return torch.maximum(r, 1 / r)


def within(depth: Tensor, gt: Tensor, delta: float = 1.05) -> Tensor:
    """``max(d/gt, gt/d) < delta`` per pixel."""
    return depth_ratio(depth, gt) < delta


def quarter_res_ceiling(gt: Tensor) -> Tensor:
    """``(H, W)``: the ground truth average-pooled 4x and bilinearly upsampled back."""
    low = F.avg_pool2d(gt[None, None], 4)
    up = F.interpolate(low, size=gt.shape, mode="bilinear", align_corners=False)
    return up[0, 0]


def miss_causes(
    images: Tensor, K: Tensor, poses: Tensor, gt: Tensor, refined: PatchMatchResult, miss: Tensor
) -> dict[str, Tensor]:
    """``(H, W)`` bool masks of the refinement's misses (``miss``) by cause (module docstring)."""
    untextured = ~refined.matched & ~refined.hidden & ~refined.speckle
    true = plane_costs(images, K, poses, gt, G.depth_normals(gt, K[0]))
    found = plane_costs(images, K, poses, refined.depth, refined.normals)
    sigma = PatchMatchConfig().view_sigma  # the refinement's view weights, for both planes
    w = torch.softmax(-torch.minimum(true, found).square() / (2 * sigma**2), dim=0)
    search = refined.matched & ((w * true).sum(0) < (w * found).sum(0))
    return {
        "hidden": miss & refined.hidden,
        "speckle": miss & refined.speckle,
        "untextured": miss & untextured,
        "search": miss & search,
        "data": miss & refined.matched & ~search,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model", nargs="?", help="weights file (default: the bundled weights)")
    p.add_argument("--scenes", type=int, default=50)
    p.add_argument("--size", type=int, nargs=2, default=[256, 320], metavar=("H", "W"))
    p.add_argument("--views", type=int, default=5)
    p.add_argument("--no-refine", action="store_true", help="skip the PatchMatch refinement")
    args = p.parse_args()
    net = load_model(args.model or bundled_weights_path())
    groups = ("interior", "edge", "not_visible")
    bins = ((0.0, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, 8.0), (8.0, float("inf")))
    bin_n, bin_hits = [0] * len(bins), [0] * len(bins)
    errs = ((0.0, 0.05), (0.05, 0.15), (0.15, 0.5), (0.5, float("inf")))
    stages = ("init_1/16", "coarse_1/4")
    err_n = {k: [0] * len(errs) for k in stages}
    err_hits = {k: [0] * len(errs) for k in stages}
    tolerances = []
    n = dict.fromkeys(groups, 0)
    hits = dict.fromkeys(groups, 0)
    ceiling = dict.fromkeys(groups, 0)
    ref_hits = dict.fromkeys(groups, 0)
    ref_bin_hits = [0] * len(bins)
    causes = dict.fromkeys(("hidden", "speckle", "untextured", "search", "data"), 0)
    with torch.inference_mode():
        h, w = args.size
        for s in heldout_scenes(args.scenes, h, w, args.views):
            gt = s.depths[0]
            out = net(s.images[None], s.K[None], s.poses[None])
            depth = out.depth[0].float()
            edge = depth_edges(gt)
            seen = seen_by_sources(s.depths, s.K, s.poses)
            hidden = ~seen.any(dim=0) & ~edge
            masks = {"interior": ~edge & ~hidden, "edge": edge, "not_visible": hidden}
            hit, best = within(depth, gt), within(quarter_res_ceiling(gt), gt)
            if not args.no_refine:
                refined = patchmatch_refine(s.images, s.K, s.poses, depth, out.confidence[0])
                ref_hit = within(refined.depth, gt)
                for k, m in miss_causes(s.images, s.K, s.poses, gt, refined, ~ref_hit).items():
                    causes[k] += int(m.sum())
            for g, m in masks.items():
                n[g] += int(m.sum())
                hits[g] += int((hit & m).sum())
                ceiling[g] += int((best & m).sum())
                if not args.no_refine:
                    ref_hits[g] += int((ref_hit & m).sum())
            tol = pixel_tolerance(gt, s.K, s.poses, seen)
            inner = masks["interior"]
            tolerances.append(tol[inner])
            for i, (lo, hi) in enumerate(bins):
                m = inner & (tol >= lo) & (tol < hi)
                bin_n[i] += int(m.sum())
                bin_hits[i] += int((hit & m).sum())
                if not args.no_refine:
                    ref_bin_hits[i] += int((ref_hit & m).sum())
            for k, d, stride in (
                ("init_1/16", out.init_depth, 16),
                ("coarse_1/4", out.coarse_depths[-1], 4),
            ):
                # below 0.05 is within the delta < 1.05 tolerance
                off = depth_ratio(stride_nearest(d[0].float(), stride, (h, w)), gt) - 1
                for i, (lo, hi) in enumerate(errs):
                    m = inner & (off >= lo) & (off < hi)
                    err_n[k][i] += int(m.sum())
                    err_hits[k][i] += int((hit & m).sum())
    total = sum(n.values())
    refined_row = {
        "delta_1.05": round(sum(ref_hits.values()) / total, 4),
        "groups": {g: {"delta_1.05": round(ref_hits[g] / max(n[g], 1), 4)} for g in groups},
        "interior_by_tolerance_px": {
            f"{lo:g}-{hi:g}": {"delta_1.05": round(ref_bin_hits[i] / max(bin_n[i], 1), 4)}
            for i, (lo, hi) in enumerate(bins)
        },
        "misses": {k: round(v / total, 4) for k, v in causes.items()},
    }
    print(
        json.dumps(
            {
                "benchmark": "heldout_breakdown",
                "model": args.model or "bundled",
                "scenes": args.scenes,
                "size": args.size,
                "delta_1.05": round(sum(hits.values()) / total, 4),
                "ceiling_quarter_res": round(sum(ceiling.values()) / total, 4),
                "groups": {
                    g: {
                        "fraction": round(n[g] / total, 4),
                        "delta_1.05": round(hits[g] / max(n[g], 1), 4),
                        "ceiling_quarter_res": round(ceiling[g] / max(n[g], 1), 4),
                    }
                    for g in groups
                },
                "interior_tolerance_px_median": round(float(torch.cat(tolerances).median()), 3),
                "interior_by_tolerance_px": {
                    f"{lo:g}-{hi:g}": {
                        "fraction": round(bin_n[i] / max(n["interior"], 1), 4),
                        "delta_1.05": round(bin_hits[i] / max(bin_n[i], 1), 4),
                    }
                    for i, (lo, hi) in enumerate(bins)
                },
                "interior_by_stage_error": {
                    k: {
                        f"{lo:g}-{hi:g}": {
                            "fraction": round(err_n[k][i] / max(n["interior"], 1), 4),
                            "delta_1.05": round(err_hits[k][i] / max(err_n[k][i], 1), 4),
                        }
                        for i, (lo, hi) in enumerate(errs)
                    }
                    for k in stages
                },
                "refined": None if args.no_refine else refined_row,
            }
        )
    )


if __name__ == "__main__":
    main()
