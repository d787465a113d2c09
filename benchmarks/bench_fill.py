"""Time of the PatchMatch fill's worst case: few pixels kept, most rows none; prints one JSON line.

    python benchmarks/bench_fill.py
    python benchmarks/bench_fill.py --size 480x640 --rows 1 8 22 480

The fill (``gdmvs.patchmatch._fill_from_background``) gives every pixel the
refinement does not keep (hidden from every source, or a speckle) a depth
from its kept neighbours. Its worst case is an image where almost nothing is
kept, as on ``bench_forward.py``'s uniform-noise images, where no match is
true: the pixels of a row with no kept pixel find none on their epipolar
line and go to the last resort. Here ``--rows`` rows of the image (evenly
spaced) keep every 16th pixel and the rest keep none; the geometry is
``bench_forward.py``'s 2-view scene. Each figure is the fastest of
``--repeats`` runs (this machine's speed drifts; the fastest run is the
least disturbed one).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_forward import scene

from gdmvs.patchmatch import _fill_from_background, _scene_frame


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="480x640")
    p.add_argument("--rows", type=int, nargs="+", default=[0, 1, 8, 22, 120, 480])
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    H, W = (int(x) for x in args.size.split("x"))
    _, K, poses = scene(2, H, W)
    P, scale, _ = _scene_frame(poses[0])
    g = torch.Generator().manual_seed(0)
    inv = 0.2 + torch.rand(H, W, generator=g)
    normal = torch.nn.functional.normalize(torch.randn(H, W, 3, generator=g), dim=-1)
    seconds = {}
    for rows in args.rows:
        keep = torch.zeros(H, W, dtype=torch.bool)
        if rows:
            keep[torch.linspace(0, H - 1, rows).round().long(), ::16] = True
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            _fill_from_background(inv, normal, keep, K[0], P.float(), scale)
            times.append(time.perf_counter() - t0)
        seconds[str(rows)] = round(min(times), 3)
    line = {"benchmark": "fill", "size": f"{H}x{W}", "seconds_by_kept_rows": seconds}
    print(json.dumps(line))


if __name__ == "__main__":
    main()
