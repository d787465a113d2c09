"""Estimate the depth of a procedural scene and plot it beside the ground truth.

Renders a scene with exact depth (:func:`gdmvs.data.synthetic.render_scene`),
runs :func:`gdmvs.estimate_depth` on it (no depth range anywhere), prints the
mean absolute relative error (AbsRel) and saves ``OUT/example.png``: the
reference image, the predicted depth, the confidence and the ground truth.

Run from a checkout without installing::

    PYTHONPATH=src python examples/estimate_depth.py --out demo_out

The notebook ``examples/estimate_depth.ipynb`` is generated from this file by
``examples/make_notebook.py``: the regions between ``# %% <title>`` and
``# %% end`` become its cells, so edit them here and regenerate.
"""

import argparse
from pathlib import Path

# %% Imports
import matplotlib.pyplot as plt

import gdmvs
from gdmvs.data.synthetic import render_scene
from gdmvs.metrics import depth_metrics

# %% end


# %% Plot the result
def plot_result(scene, result):
    """Reference image, predicted depth, confidence and ground truth, with colour bars."""
    gt = scene.depths[0]
    lo, hi = float(gt.min()), float(gt.max())  # one depth colour scale for both maps
    panels = [
        ("reference image", scene.images[0].permute(1, 2, 0), {}),
        ("predicted depth", result.depth, {"cmap": "turbo", "vmin": lo, "vmax": hi}),
        ("confidence", result.confidence, {"cmap": "viridis", "vmin": 0.0, "vmax": 1.0}),
        ("ground-truth depth", gt, {"cmap": "turbo", "vmin": lo, "vmax": hi}),
    ]
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.6), layout="constrained")
    for ax, (title, image, style) in zip(axes, panels, strict=True):
        shown = ax.imshow(image.detach().cpu().numpy(), **style)
        ax.set_title(title)
        ax.set_axis_off()
        if style:
            fig.colorbar(shown, ax=ax, shrink=0.85)
    return fig


# %% end


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="folder for example.png")
    p.add_argument(
        "--weights", type=Path, default=None, help="a .safetensors file (default: bundled)"
    )
    p.add_argument("--seed", type=int, default=0, help="the procedural scene's seed")
    p.add_argument("--size", type=int, nargs=2, default=[128, 160], metavar=("H", "W"))
    p.add_argument("--views", type=int, default=5, help="views: 1 reference + sources")
    return p


def main(argv: list[str] | None = None) -> float:
    args = build_parser().parse_args(argv)
    seed, (height, width), views, weights = args.seed, args.size, args.views, args.weights

    # %% Render a procedural scene
    # View 0 is the reference; poses are world-to-camera, K in pixels (docs/conventions.md).
    scene = render_scene(seed, height, width, num_views=views)
    print(f"scene {seed}: {views} views of {height}x{width}, rig {scene.rig!r}")
    # %% end

    # %% Estimate depth
    # Images, intrinsics and poses only: there is no depth range to pass.
    result = gdmvs.estimate_depth(
        scene.images[0], scene.images[1:], scene.K, scene.poses, weights=weights
    )
    abs_rel = depth_metrics(result.depth, scene.depths[0])["abs_rel"]
    print(f"AbsRel = {abs_rel:.4f} (scene scale {float(result.scale):.3g})")
    # %% end

    fig = plot_result(scene, result)
    args.out.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out / "example.png", dpi=80)
    plt.close(fig)
    print(f"wrote {args.out / 'example.png'}")
    return abs_rel


if __name__ == "__main__":
    main()
