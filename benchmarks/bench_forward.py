"""Forward-pass speed, memory and FLOPs of GDPoseMVS; prints one JSON line.

    python benchmarks/bench_forward.py                       # base preset, 3 sizes, 5 views
    python benchmarks/bench_forward.py --preset small --repeats 5
    python benchmarks/bench_forward.py --preset small --init search   # the bundled weights' model
    python benchmarks/bench_forward.py --preset small --init search --dtype bfloat16
    python benchmarks/bench_forward.py --bundled --refine --sizes 256x320 480x640:2 1152x1600

A size may carry its own view count (``480x640:2``). ``--bundled`` times the
bundled weights instead of a random ``--preset``; ``--refine`` also times the
PatchMatch refinement (:mod:`gdmvs.patchmatch`, default settings) of the
network's output, after each of the network's repeats (so that a drift of
the machine's speed hits both alike), and reports its median beside the
network's (``refine_seconds``, ``refine_over_network``,
``refine_seconds_all``); the peak RSS is then that of the whole call. The
images are uniform noise, so every pixel is textured: the refinement's worst
case.

Each configuration runs in a fresh subprocess so that its peak RSS is its own.
Random weights, eval mode under ``torch.inference_mode()`` (as the API runs
it), iterations (8, 2), float32 or ``--dtype bfloat16`` (autocast, as
``estimate_depth(dtype=...)``). Also measured in the
same run: the machine's fp32 matmul GFLOP/s (2048^3 torch.mm), the ratio of
time at 512x640 to 256x320, and the ratio of time with 9 views to 5.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import subprocess
import sys
import time

import torch


def matmul_gflops(n: int = 2048, reps: int = 10) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    t = time.perf_counter()
    for _ in range(reps):
        torch.mm(a, b)
    return 2 * n**3 * reps / (time.perf_counter() - t) / 1e9


def scene(views: int, H: int, W: int):
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, views, 3, H, W, generator=g)
    f = 0.9 * W
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]]).expand(1, views, 3, 3)
    poses = torch.eye(4).repeat(1, views, 1, 1)
    for v in range(1, views):
        poses[0, v, 0, 3] = -0.1 * v
        poses[0, v, 1, 3] = 0.02 * (v % 3)
    return images, K, poses


def run_one(
    preset_name: str,
    views: int,
    H: int,
    W: int,
    repeats: int,
    init: str = "midpoint",
    dtype: str = "float32",
    bundled: bool = False,
    refine: bool = False,
) -> dict[str, object]:
    from torch.utils.flop_counter import FlopCounterMode

    from gdmvs.config import preset
    from gdmvs.model import GDPoseMVS
    from gdmvs.patchmatch import patchmatch_refine
    from gdmvs.weights import load_model

    torch.manual_seed(0)
    net = load_model(None) if bundled else GDPoseMVS(preset(preset_name).replace(init=init)).eval()
    images, K, poses = scene(views, H, W)
    times = []
    half = getattr(torch, dtype)
    refine_times: list[float] = []
    with torch.inference_mode(), torch.autocast("cpu", half, enabled=dtype != "float32"):
        out = net(images, K, poses)  # warm-up
        for _ in range(repeats):
            t = time.perf_counter()
            out = net(images, K, poses)
            times.append(time.perf_counter() - t)
            if refine:  # right after the network's run: a drift of the machine's speed hits both
                t = time.perf_counter()
                patchmatch_refine(images[0], K[0], poses[0], out.depth[0], out.confidence[0])
                refine_times.append(time.perf_counter() - t)
        peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        counter = FlopCounterMode(display=False, depth=3)
        with counter:
            net(images, K, poses)
    flops = counter.get_total_flops()
    by_module = {
        k: round(v_sum / 1e9, 2)
        for k, v in counter.get_flop_counts().items()
        if k != "Global" and k.count(".") <= 2 and (v_sum := sum(v.values())) > 0.01 * flops
    }
    seconds = statistics.median(times)
    extra: dict[str, object] = {}
    if refine_times:
        refine_seconds = statistics.median(refine_times)
        extra = {
            "refine_seconds": round(refine_seconds, 3),
            "refine_over_network": round(refine_seconds / seconds, 2),
            "refine_seconds_all": [round(t, 3) for t in refine_times],
        }
    return {
        "size": f"{H}x{W}",
        "views": views,
        "seconds": round(seconds, 3),
        **extra,
        "seconds_all": [round(t, 3) for t in times],
        "peak_rss_gb": round(peak_gb, 3),
        "gflop": round(flops / 1e9, 1),
        "gflops_per_s": round(flops / 1e9 / seconds, 1),
        "gflop_by_module": by_module,
        "params": sum(p.numel() for p in net.parameters()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="base")
    p.add_argument("--sizes", nargs="+", default=["256x320", "512x640", "1152x1600"])
    p.add_argument("--views", type=int, default=5)
    p.add_argument(
        "--scaling-views", type=int, default=9, help="second view count, timed at the first size"
    )
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--init", default="midpoint", choices=["midpoint", "search"])
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--bundled", action="store_true", help="the bundled weights, not --preset")
    p.add_argument("--refine", action="store_true", help="also time the PatchMatch refinement")
    p.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one config, print its JSON
    args = p.parse_args()
    if args.one:
        views, H, W = (int(x) for x in args.one.split(","))
        row = run_one(
            args.preset, views, H, W, args.repeats, args.init, args.dtype, args.bundled, args.refine
        )
        print(json.dumps(row))
        return

    def child(views: int, size: str) -> dict[str, object]:
        size, _, own_views = size.partition(":")
        views = int(own_views) if own_views else views
        H, W = (int(x) for x in size.split("x"))
        cmd = [
            sys.executable,
            __file__,
            "--preset",
            args.preset,
            "--repeats",
            str(args.repeats),
            "--init",
            args.init,
            "--dtype",
            args.dtype,
            *(["--bundled"] if args.bundled else []),
            *(["--refine"] if args.refine else []),
            "--one",
            f"{views},{H},{W}",
        ]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        return json.loads(out.strip().splitlines()[-1])

    peak = matmul_gflops()
    results = [child(args.views, s) for s in args.sizes]
    more = child(args.scaling_views, args.sizes[0].partition(":")[0])
    for r in [*results, more]:
        r["fraction_of_matmul_peak"] = round(float(r["gflops_per_s"]) / peak, 3)  # type: ignore[arg-type]
    by = {r["size"]: r for r in results}
    line = {
        "benchmark": "forward",
        "preset": "bundled" if args.bundled else args.preset,
        "init": args.init,
        "dtype": args.dtype,
        "iters": [8, 2],
        "threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "matmul_gflops_per_s": round(peak, 1),
        "results": results,
        "scaling_views": more,
        "time_ratio_512x640_over_256x320": (
            round(float(by["512x640"]["seconds"]) / float(by["256x320"]["seconds"]), 2)  # type: ignore[arg-type]
            if {"512x640", "256x320"} <= by.keys()
            else None
        ),
        f"time_ratio_{args.scaling_views}_over_{args.views}_views": round(
            float(more["seconds"]) / float(results[0]["seconds"]),
            2,  # type: ignore[arg-type]
        ),
    }
    print(json.dumps(line))


if __name__ == "__main__":
    main()
