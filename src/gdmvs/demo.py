"""``gdmvs demo``: render a procedural scene, estimate its depth, write pictures and a cloud."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gdmvs.api import DepthPredictor
from gdmvs.data.synthetic import HELDOUT_FIRST_SEED, render_scene
from gdmvs.geometry import pixel_grid, unproject
from gdmvs.io import atomic_write, write_ply
from gdmvs.io._common import require

__all__ = ["DemoResult", "run_demo"]


@dataclass(frozen=True)
class DemoResult:
    """What the demo measured and wrote.

    Attributes:
        abs_rel: mean |d - d_gt| / d_gt over the reference view.
        delta_105: fraction of pixels with max(d/d_gt, d_gt/d) < 1.05.
        seconds: wall time of ``estimate_depth`` (after loading the weights).
        files: the files written.
    """

    abs_rel: float
    delta_105: float
    seconds: float
    files: tuple[Path, ...]


def _pyplot() -> Any:
    """The pyplot module on the file-only Agg backend, or the extra to install."""
    matplotlib = require("matplotlib", "gdmvs demo's figure")
    matplotlib.use("Agg")
    return require("matplotlib.pyplot", "gdmvs demo's figure")


def _figure(
    path: Path, image: np.ndarray, depth: np.ndarray, gt: np.ndarray, abs_rel: float
) -> None:
    plt = _pyplot()
    err = np.abs(depth - gt) / gt
    lo, hi = np.percentile(gt, 1), np.percentile(gt, 99)
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6), constrained_layout=True)
    panels = [
        (image, "reference image", None, {}),
        (depth, "predicted depth", "depth", {"cmap": "turbo_r", "vmin": lo, "vmax": hi}),
        (gt, "ground truth", "depth", {"cmap": "turbo_r", "vmin": lo, "vmax": hi}),
        (
            err,
            f"relative error (AbsRel {abs_rel:.3f})",
            "|d - gt| / gt",
            {"cmap": "magma", "vmin": 0, "vmax": 0.2},
        ),
    ]
    for ax, (data, title, label, kw) in zip(axes, panels, strict=True):
        im = ax.imshow(data, **kw)
        ax.set_title(title)
        ax.axis("off")
        if label is not None:
            fig.colorbar(im, ax=ax, shrink=0.85, label=label)
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def run_demo(
    out: str | os.PathLike[str],
    *,
    seed: int = HELDOUT_FIRST_SEED,
    size: tuple[int, int] = (256, 320),
    views: int = 5,
    weights: str | os.PathLike[str] | None = None,
    device: str | None = None,
) -> DemoResult:
    """Render a held-out procedural scene, estimate the reference depth, write the results.

    Writes ``depth.npy`` (float32 ``(H, W)``), ``depth.png`` (image | predicted
    depth | ground truth | error, with colour bars) and ``points.ply`` (the
    reference pixels back-projected with the predicted depth, coloured, in
    world coordinates) into ``out``.

    Args:
        out: output folder (created).
        seed: scene seed; the default is the first held-out scene.
        size: ``(H, W)``.
        views: views, reference included.
        weights: a weights file; ``None`` uses the bundled weights.
        device: where to run.

    Returns:
        :class:`DemoResult`.
    """
    _pyplot()  # the optional dependencies first, before any work
    require("PIL.Image", "gdmvs demo's images")
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    scene = render_scene(seed, size[0], size[1], views)
    predictor = DepthPredictor(weights=weights, device=device)
    t0 = time.perf_counter()
    res = predictor(scene.images[0], scene.images[1:], scene.K, scene.poses)
    seconds = time.perf_counter() - t0
    depth = res.depth.float().cpu()
    gt = scene.depths[0]
    ratio = depth / gt
    abs_rel = float((ratio - 1).abs().mean())
    delta = float((torch.maximum(ratio, 1 / ratio) < 1.05).float().mean())

    files = (folder / "depth.npy", folder / "depth.png", folder / "points.ply")
    with atomic_write(files[0]) as tmp, tmp.open("wb") as f:
        np.save(f, depth.numpy().astype(np.float32))
    image = scene.images[0].permute(1, 2, 0).numpy()
    _figure(files[1], image, depth.numpy(), gt.numpy(), abs_rel)
    H, W = size
    pts_cam = unproject(pixel_grid(H, W), depth.reshape(-1), scene.K[0])
    R, t = scene.poses[0, :3, :3], scene.poses[0, :3, 3]
    pts_world = (pts_cam - t) @ R  # R^T (x - t), row vectors
    rgb = (image.reshape(-1, 3) * 255).round().astype(np.uint8)
    write_ply(files[2], pts_world.numpy().astype(np.float32), rgb)
    return DemoResult(abs_rel, delta, seconds, files)
