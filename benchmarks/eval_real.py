"""Depth on a real calibrated photograph pair, against OpenCV SGBM; prints one JSON line.

    python benchmarks/eval_real.py                                 # bundled weights
    python benchmarks/eval_real.py runs/a/checkpoint.safetensors --figure docs/figures/real.png
    python benchmarks/eval_real.py --dtype bfloat16               # the networks in bf16
    python benchmarks/eval_real.py --refine none                  # the network's output only

The pair is Middlebury 2014 "Motorcycle" as scikit-image ships it
(``skimage.data.stereo_motorcycle()``: left, right and the left view's
ground-truth disparity at 741x500, ``inf`` where unknown). Calibration from
Middlebury's calib.txt divided by 4: f = 994.978 px, cx0 = 311.193,
cx1 = 342.279, cy = 254.877, baseline 193.001 mm, so the ground-truth depth
is ``Z = f B / (d + cx1 - cx0)`` in millimetres. As an MVS problem: reference
= left, source = right, world-to-camera poses ``I`` and ``[I | (-B, 0, 0)]``.

Both methods run on the pair resized to ``--width`` (default 640) pixels
wide; their depth is resized back (bilinear in inverse depth) and scored at
the ground truth's 741x500 on every pixel with a known disparity: mean
AbsRel, delta < 1.01 and < 1.05 (fraction of pixels with
max(d/gt, gt/d) below it), EPE (end-point error of the implied disparity, in
741-wide pixels) and bad-2 (percent of pixels with disparity error > 2 px).

Each model is scored as the network's own output (the spec as the key) and
refined by PatchMatch (``SPEC+patchmatch``: ``estimate_depth(refine=
"patchmatch")``, its default settings); ``--refine`` keeps one. ``seconds``
is the whole call (network and refinement), after loading the weights.

SGBM gets what gdmvs never needs, a disparity range (0 to 64 px at 640 wide);
its holes are filled with the nearest valid disparity. Needs the ``bench``
extra (scikit-image, opencv-python-headless).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

F_PX, CX0, CX1, CY, BASELINE_MM = 994.978, 311.193, 342.279, 254.877, 193.001


@dataclass(frozen=True)
class RealPair:
    """The pair at ground-truth resolution, and the depth it implies."""

    left: np.ndarray  # (H, W, 3) uint8
    right: np.ndarray
    K_left: np.ndarray  # (3, 3)
    K_right: np.ndarray
    depth: np.ndarray  # (H, W) mm, 0 where unknown
    disparity: np.ndarray  # (H, W) px, nan where unknown


def load_pair() -> RealPair:
    from skimage.data import stereo_motorcycle

    left, right, disp = stereo_motorcycle()
    K_l = np.array([[F_PX, 0, CX0], [0, F_PX, CY], [0, 0, 1]])
    K_r = K_l.copy()
    K_r[0, 2] = CX1
    known = np.isfinite(disp)
    depth = np.where(known, F_PX * BASELINE_MM / (np.where(known, disp, 0) + CX1 - CX0), 0.0)
    return RealPair(left, right, K_l, K_r, depth, np.where(known, disp, np.nan))


def poses() -> np.ndarray:
    P = np.repeat(np.eye(4)[None], 2, axis=0)
    P[1, 0, 3] = -BASELINE_MM
    return P


@dataclass(frozen=True)
class PairInputs:
    """The pair at a working size, as gdmvs takes it."""

    left: np.ndarray  # (h, w, 3) uint8
    right: np.ndarray
    K: torch.Tensor  # (2, 3, 3) float32, scaled to the working size
    poses: torch.Tensor  # (2, 4, 4) float32, world-to-camera
    images: torch.Tensor  # (2, 3, h, w) float32 in [0, 1]


def resized_inputs(pair: RealPair, width: int) -> PairInputs:
    """The pair resized to ``width`` pixels wide (aspect kept), with its intrinsics."""
    from gdmvs.io.images import resize_with_intrinsics

    H, W = pair.depth.shape
    size = (round(H * width / W), width)
    left, K_l = resize_with_intrinsics(pair.left, pair.K_left, size)
    right, K_r = resize_with_intrinsics(pair.right, pair.K_right, size)
    images = torch.from_numpy(np.stack([left, right])).permute(0, 3, 1, 2).float() / 255
    return PairInputs(
        left,
        right,
        torch.from_numpy(np.stack([K_l, K_r])).float(),
        torch.from_numpy(poses()).float(),
        images,
    )


def _resize_inverse(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    inv = torch.from_numpy(1.0 / depth)[None, None].double()
    up = F.interpolate(inv, size=size, mode="bilinear", align_corners=False)[0, 0]
    return (1.0 / up).numpy()


def scores(depth: np.ndarray, pair: RealPair) -> dict[str, float]:
    """Metrics of a ``(H, W)`` depth at the ground truth's resolution."""
    valid = pair.depth > 0
    pred, gt = depth[valid], pair.depth[valid]
    ratio = pred / gt
    worst = np.maximum(ratio, 1 / ratio)
    disp = F_PX * BASELINE_MM / pred - (CX1 - CX0)
    err = np.abs(disp - pair.disparity[valid])
    return {
        "abs_rel": round(float(np.abs(ratio - 1).mean()), 4),
        "median_rel": round(float(np.median(np.abs(ratio - 1))), 4),
        "delta_1.01": round(float((worst < 1.01).mean()), 4),
        "delta_1.05": round(float((worst < 1.05).mean()), 4),
        "epe_px": round(float(err.mean()), 3),
        "bad2_pct": round(float(100 * (err > 2).mean()), 2),
    }


def run_gdmvs(
    spec: str,
    pair: RealPair,
    width: int,
    iters: tuple[int, int] | None,
    dtype: torch.dtype = torch.float32,
    refine: str | None = None,
) -> tuple[np.ndarray, float]:
    """The depth at the ground truth's resolution, and the seconds the call took."""
    from gdmvs import DepthPredictor
    from gdmvs.config import preset
    from gdmvs.model import GDPoseMVS

    H, W = pair.depth.shape
    x = resized_inputs(pair, width)
    if spec.startswith("untrained:"):
        torch.manual_seed(0)
        pred = DepthPredictor(model=GDPoseMVS(preset(spec.split(":", 1)[1])))
    else:
        pred = DepthPredictor(weights=spec)
    t0 = time.perf_counter()
    res = pred(x.left, [x.right], x.K, x.poses, iters=iters, dtype=dtype, refine=refine)
    seconds = time.perf_counter() - t0
    return _resize_inverse(res.depth.double().numpy(), (H, W)), seconds


def run_sgbm(pair: RealPair, width: int) -> np.ndarray:
    import cv2
    from scipy import ndimage

    H, W = pair.depth.shape
    s = width / W
    size = (width, round(H * s))
    gl = cv2.cvtColor(cv2.resize(pair.left, size, interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(
        cv2.resize(pair.right, size, interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY
    )
    block = 5
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=64,
        blockSize=block,
        P1=8 * block**2,
        P2=32 * block**2,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    disp = sgbm.compute(gl, gr).astype(np.float64) / 16.0
    bad = disp <= 0
    if bad.any():
        idx = ndimage.distance_transform_edt(bad, return_distances=False, return_indices=True)
        disp = disp[idx[0], idx[1]]
    # Disparity at `width` -> depth, with the resized principal points.
    doffs = (CX1 - CX0) * s
    depth = F_PX * s * BASELINE_MM / (disp + doffs)
    return _resize_inverse(depth, (H, W))


def figure(path: str, pair: RealPair, preds: dict[str, np.ndarray]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    valid = pair.depth > 0
    lo, hi = np.percentile(pair.depth[valid], [1, 99])
    n = len(preds)
    fig, ax = plt.subplots(2, n + 1, figsize=(4 * (n + 1), 6.2), constrained_layout=True)
    ax[0, 0].imshow(pair.left)
    ax[0, 0].set_title("reference (left)")
    gt = np.where(valid, pair.depth, np.nan)
    ax[1, 0].imshow(gt, cmap="turbo_r", vmin=lo, vmax=hi)
    ax[1, 0].set_title("ground-truth depth")
    for j, (name, d) in enumerate(preds.items(), start=1):
        ax[0, j].imshow(d, cmap="turbo_r", vmin=lo, vmax=hi)
        s = scores(d, pair)
        ax[0, j].set_title(f"{name}: AbsRel {s['abs_rel']:.3f}")
        rel = np.where(valid, np.abs(d / np.where(valid, pair.depth, 1) - 1), np.nan)
        im = ax[1, j].imshow(rel, cmap="magma", vmin=0, vmax=0.1)
        ax[1, j].set_title(f"{name}: |d/gt - 1| (0 to 10%)")
    fig.colorbar(im, ax=ax[1, -1], shrink=0.8)
    for a in ax.flat:
        a.set_axis_off()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main() -> None:
    from gdmvs.weights import bundled_weights_path

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", nargs="*", help="weights files or untrained:PRESET")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--iters", type=int, nargs=2, default=None, help="coarse and fine iterations")
    p.add_argument("--no-sgbm", action="store_true", help="skip the OpenCV baseline")
    p.add_argument("--figure", help="write image, ground truth, predictions and errors here")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--refine", default="both", choices=["both", "none", "patchmatch"])
    args = p.parse_args()
    specs = args.models or [str(bundled_weights_path())]
    pair = load_pair()
    iters = tuple(args.iters) if args.iters else None
    out: dict[str, object] = {
        "benchmark": "real_motorcycle",
        "width": args.width,
        "dtype": args.dtype,
    }
    rows: dict[str, object] = {}
    preds: dict[str, np.ndarray] = {}
    refines = {"both": [None, "patchmatch"], "none": [None], "patchmatch": ["patchmatch"]}
    dtype = getattr(torch, args.dtype)
    for spec in specs:
        name = "gdmvs" if len(specs) == 1 else "/".join(spec.split("/")[-2:])
        for refine in refines[args.refine]:
            d, seconds = run_gdmvs(spec, pair, args.width, iters, dtype, refine)
            key = spec if refine is None else f"{spec}+{refine}"
            rows[key] = {**scores(d, pair), "seconds": round(seconds, 2)}
            preds[name if refine is None else f"{name} + PatchMatch"] = d
    if not args.no_sgbm:
        t0 = time.perf_counter()
        d = run_sgbm(pair, args.width)
        rows["opencv_sgbm"] = {**scores(d, pair), "seconds": round(time.perf_counter() - t0, 2)}
        preds["SGBM"] = d
    out["models"] = rows
    if args.figure:
        figure(args.figure, pair, preds)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
