"""Depth quality on the fixed held-out set of procedural scenes; prints one JSON line.

    python benchmarks/eval_heldout.py                                   # bundled weights
    python benchmarks/eval_heldout.py runs/a/final.safetensors untrained:small
    python benchmarks/eval_heldout.py --size 256 320 --size 512 640 --size 768 1024
    python benchmarks/eval_heldout.py --dtype bfloat16    # the networks in bf16 (autocast)
    python benchmarks/eval_heldout.py --refine none       # the network's output only

Each argument is a weights file or ``untrained:PRESET`` (random init, seed 0).
The set: ``heldout_scenes(50, 256, 320, 5)`` (seeds from 1,000,000, never used
for training). Metrics over all reference pixels of all scenes: AbsRel and
the fraction with max(d/gt, gt/d) < 1.05 (and < 1.25 and < 1.01). Each model is
scored twice by default: its own output (the spec as the key) and that
output refined by PatchMatch (``SPEC+patchmatch``, :mod:`gdmvs.patchmatch`
with its default settings, seeded by the network's depth and confidence);
``--refine none`` or ``--refine patchmatch`` keeps one. With several
``--size`` the same scenes (seeds and cameras) are rendered at each size, so
the figures show how the weights hold up as images grow; each size also
reports its AbsRel over the first size's.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from gdmvs.config import preset
from gdmvs.data.synthetic import heldout_scenes
from gdmvs.model import GDPoseMVS
from gdmvs.patchmatch import patchmatch_refine
from gdmvs.weights import bundled_weights_path, load_model


def model_for(spec: str) -> GDPoseMVS:
    if spec.startswith("untrained:"):
        torch.manual_seed(0)
        return GDPoseMVS(preset(spec.split(":", 1)[1])).eval()
    return load_model(spec)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", nargs="*", help="weights files or untrained:PRESET")
    p.add_argument("--scenes", type=int, default=50)
    p.add_argument("--size", type=int, nargs=2, action="append", help="H W (repeatable)")
    p.add_argument("--views", type=int, default=5)
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--iters", type=int, nargs=2, help="coarse and fine iterations")
    p.add_argument("--refine", default="both", choices=["both", "none", "patchmatch"])
    args = p.parse_args()
    iters = tuple(args.iters) if args.iters else None
    specs = args.models or [str(bundled_weights_path())]
    sizes = args.size or [[256, 320]]
    out: dict[str, object] = {
        "benchmark": "heldout",
        "scenes": args.scenes,
        "size": sizes[0] if len(sizes) == 1 else sizes,
        "views": args.views,
        "dtype": args.dtype,
        "iters": list(iters) if iters else None,
    }
    if len(sizes) == 1:
        scenes = heldout_scenes(args.scenes, *sizes[0], args.views)
        out["models"] = score(specs, scenes, args.dtype, iters, args.refine)
    else:
        per_size = {}
        for h, w in sizes:
            per_size[f"{h}x{w}"] = score(
                specs, heldout_scenes(args.scenes, h, w, args.views), args.dtype, None, args.refine
            )
        first = next(iter(per_size.values()))
        for rows in per_size.values():
            for spec, row in rows.items():
                row["abs_rel_vs_first_size"] = round(row["abs_rel"] / first[spec]["abs_rel"], 3)
        out["sizes"] = per_size
    print(json.dumps(out))


def score(
    specs: list[str],
    scenes: list,
    dtype: str = "float32",
    iters: tuple[int, ...] | None = None,
    refine: str = "both",
) -> dict[str, dict[str, float]]:
    rows = {}
    outputs = {"both": ("net", "patchmatch"), "none": ("net",), "patchmatch": ("patchmatch",)}
    for spec in specs:
        net = model_for(spec)
        # abs_rel, delta < 1.05, < 1.25, < 1.01, seconds
        acc = {k: [0.0, 0.0, 0.0, 0.0, 0.0] for k in outputs[refine]}
        n = 0
        half = dtype != "float32"
        for s in scenes:
            t0 = time.perf_counter()
            with torch.inference_mode(), torch.autocast("cpu", getattr(torch, dtype), enabled=half):
                out = net(s.images[None], s.K[None], s.poses[None], iters=iters)
            depth, conf = out.depth[0].float(), out.confidence[0].float()
            t_net = time.perf_counter() - t0
            for k in acc:
                d, t = depth, t_net
                if k == "patchmatch":
                    t1 = time.perf_counter()
                    d = patchmatch_refine(s.images, s.K, s.poses, depth, conf).depth
                    t = t_net + time.perf_counter() - t1
                ratio = d / s.depths[0]
                worst = torch.maximum(ratio, 1 / ratio)
                a = acc[k]
                a[0] += float((ratio - 1).abs().sum())
                a[1] += float((worst < 1.05).sum())
                a[2] += float((worst < 1.25).sum())
                a[3] += float((worst < 1.01).sum())
                a[4] += t
            n += depth.numel()
        for k, a in acc.items():
            rows[spec if k == "net" else f"{spec}+patchmatch"] = {
                "abs_rel": round(a[0] / n, 4),
                "delta_1.05": round(a[1] / n, 4),
                "delta_1.25": round(a[2] / n, 4),
                "delta_1.01": round(a[3] / n, 4),
                "seconds_per_scene": round(a[4] / len(scenes), 3),
                "params": sum(q.numel() for q in net.parameters()),
            }
    return rows


if __name__ == "__main__":
    main()
