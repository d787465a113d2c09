"""Fused clouds of gdmvs depth: `gdmvs fuse` against `colmap stereo_fusion`; prints one JSON line.

    python benchmarks/colmap_fusion.py                 # colmap: apt install colmap
    python benchmarks/colmap_fusion.py --refine none   # the network's output only
    python benchmarks/colmap_fusion.py --truth --windows 15:2 21:3 31:3 7:1
    python benchmarks/colmap_fusion.py --refine geometric  # the scene's second pass

The scene is the photos-to-cloud test's (``render_scene(11, 240, 320,
num_views=8, rig="ring", photo_textures=True)``), written as an MVSNet
folder with its true cameras, so only the depth and the fusion differ. For
the network's output (``none``) and its PatchMatch refinement
(``patchmatch``): ``estimate_scene_depths`` with the defaults, then
``fuse_scene`` with its defaults, and ``write_colmap_workspace`` then
``colmap stereo_fusion`` with COLMAP's defaults (``--input_type
geometric``). The refined run writes the refinement's normal maps into the
workspace; the network's run writes normals derived from its depth
(``gdmvs.geometry.depth_normals``). Each cloud: its point count and
``gdmvs.metrics.pointcloud_metrics`` against the ground-truth surface (every
view's true depth back-projected): accuracy and completeness (mean
distances), and precision/recall within ``--threshold`` (1% of the scene's
mean depth by default). ``--truth`` adds the same for the true depth (its
normals from the true depth), the bound of both fusions; ``--windows W:S
...`` re-fuses each run's workspace with its normal maps replaced by
``plane_fit_normals(window=W, step=S)`` (docs/design.md#normals-for-colmap).
``geometric`` is the refined run with the second, geometric-consistency pass
(``estimate_scene_depths(geometric=True)``). Each depth run also reports its
depth maps against the truth (``depth``: AbsRel and delta < 1.05 / 1.01
over every view's pixels that the run kept).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from gdmvs.api import world_points
from gdmvs.data.synthetic import render_scene
from gdmvs.geometry import depth_normals, plane_fit_normals
from gdmvs.io import load_scene, read_pfm, read_ply, write_mvsnet_scene, write_pfm
from gdmvs.metrics import pointcloud_metrics
from gdmvs.scene_depth import (
    WORKSPACE_NORMALS,
    estimate_scene_depths,
    fuse_scene,
    read_colmap_array,
    view_key,
    write_colmap_array,
    write_colmap_workspace,
)


def truth_points(s) -> np.ndarray:
    return np.concatenate(
        [
            world_points(s.depths[v].numpy(), s.K[v].numpy(), s.poses[v].numpy())[0][::4]
            for v in range(len(s.depths))
        ]
    )


def score(cloud: np.ndarray, truth: np.ndarray, threshold: float) -> dict[str, float]:
    if len(cloud) == 0:
        return {"points": 0}
    m = pointcloud_metrics(cloud, truth, threshold=threshold)
    return {"points": len(cloud), **{k: round(float(v), 4) for k, v in m.items()}}


def colmap_fusion(colmap: str, ws: Path, ply: Path) -> np.ndarray:
    """``colmap stereo_fusion`` with COLMAP's own defaults; the fused points."""
    subprocess.run(
        [colmap, "stereo_fusion", "--workspace_path", str(ws), "--workspace_format",
         "COLMAP", "--input_type", "geometric", "--output_path", str(ply)],
        check=True, capture_output=True, timeout=600,
    )  # fmt: skip
    return read_ply(ply)["xyz"]


def refit_normals(ws: Path, scene_dir: Path, window: int, step: int) -> None:
    """Replace a workspace's normal maps by plane fits of its depth maps."""
    scene = load_scene(scene_dir)
    for v, name in enumerate(scene.names):
        path = ws / "stereo" / "depth_maps" / f"{name}.geometric.bin"
        if not path.is_file():
            continue
        depth = read_colmap_array(path).astype(np.float64)
        K = torch.from_numpy(np.asarray(scene.K[v], np.float64))
        settings = {**WORKSPACE_NORMALS, "window": window, "step": step}
        normals = plane_fit_normals(torch.from_numpy(depth), K, **settings).numpy()
        normals = np.where(depth[..., None] > 0, normals, 0.0)
        write_colmap_array(ws / "stereo" / "normal_maps" / f"{name}.geometric.bin", normals)


def write_truth(s, scene_dir: Path, depth_dir: Path) -> None:
    """The scene's true depth (and its normals) laid out as a gdmvs output folder."""
    names = load_scene(scene_dir).names
    for v, name in enumerate(names):
        key = view_key(name)
        write_pfm(depth_dir / "depth" / f"{key}.pfm", s.depths[v].numpy())
        normals = depth_normals(s.depths[v].double(), s.K[v].double()).float().numpy()
        write_pfm(depth_dir / "normal" / f"{key}.pfm", normals)


def depth_scores(s, scene_dir: Path, depth_dir: Path) -> dict[str, float]:
    """AbsRel and delta < 1.05 / 1.01 of a run's depth maps over the pixels it kept."""
    ratios = []
    for v, name in enumerate(load_scene(scene_dir).names):
        pred = read_pfm(depth_dir / "depth" / f"{view_key(name)}.pfm")
        gt = s.depths[v].numpy()
        ok = pred > 0
        ratios.append(pred[ok] / gt[ok])
    r = np.concatenate(ratios)
    worst = np.maximum(r, 1 / r)
    return {
        "abs_rel": round(float(np.abs(r - 1).mean()), 4),
        "delta_1.05": round(float((worst < 1.05).mean()), 4),
        "delta_1.01": round(float((worst < 1.01).mean()), 4),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--refine", default="both", choices=["both", "none", "patchmatch", "geometric", "all"]
    )
    p.add_argument(
        "--threshold", type=float, help="precision/recall distance (default 1%% of depth)"
    )
    p.add_argument("--truth", action="store_true", help="add the true depth's row")
    p.add_argument(
        "--windows", nargs="*", default=[], metavar="W:S",
        help="also fuse with normals plane-fitted over a W-pixel window every S pixels",
    )  # fmt: skip
    args = p.parse_args()
    colmap = shutil.which("colmap")
    s = render_scene(11, 240, 320, num_views=8, rig="ring", photo_textures=True)
    truth = truth_points(s)
    threshold = args.threshold or 0.01 * float(s.depths.mean())
    refines: dict[str, list[str | None]] = {
        "both": [None, "patchmatch"],
        "none": [None],
        "patchmatch": ["patchmatch"],
        "geometric": ["geometric"],
        "all": [None, "patchmatch", "geometric"],
    }
    out: dict[str, object] = {
        "benchmark": "colmap_fusion",
        "scene": "render_scene(11, 240, 320, 8, ring, photo_textures)",
        "threshold": round(threshold, 4),
        "colmap": bool(colmap),
    }
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        images = (s.images.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
        write_mvsnet_scene(root / "scene", images, s.K.double().numpy(), s.poses.double().numpy())
        runs: list[str | None] = list(refines[args.refine]) + (["truth"] if args.truth else [])
        for refine in runs:
            name = refine or "none"
            depth_dir = root / f"depth_{name}"
            row: dict[str, object] = {}
            if refine == "truth":
                write_truth(s, root / "scene", depth_dir)
            else:
                t0 = time.perf_counter()
                estimate_scene_depths(
                    root / "scene",
                    depth_dir,
                    refine=None if refine is None else "patchmatch",
                    geometric=refine == "geometric",
                    progress=False,
                )
                row["depth_seconds"] = round(time.perf_counter() - t0, 1)
                row["depth"] = depth_scores(s, root / "scene", depth_dir)
            fused = fuse_scene(
                root / "scene", depth_dir, root / f"gdmvs_{name}.ply", progress=False
            )
            row["gdmvs_fuse"] = score(read_ply(fused.path)["xyz"], truth, threshold)
            if colmap:
                ws = root / f"ws_{name}"
                write_colmap_workspace(root / "scene", depth_dir, ws)
                cloud = colmap_fusion(colmap, ws, root / f"colmap_{name}.ply")
                row["colmap_stereo_fusion"] = score(cloud, truth, threshold)
                for spec in args.windows:
                    window, step = (int(x) for x in spec.split(":"))
                    refit_normals(ws, root / "scene", window, step)
                    cloud = colmap_fusion(colmap, ws, root / f"colmap_{name}_{window}.ply")
                    row[f"colmap_plane_fit_{window}_{step}"] = score(cloud, truth, threshold)
            out[name] = row
    print(json.dumps(out))


if __name__ == "__main__":
    main()
