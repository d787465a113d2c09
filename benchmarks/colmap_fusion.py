"""Fused clouds of gdmvs depth: `gdmvs fuse` against `colmap stereo_fusion`; prints one JSON line.

    python benchmarks/colmap_fusion.py                 # colmap: apt install colmap
    python benchmarks/colmap_fusion.py --refine none   # the network's output only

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
mean depth by default).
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

from gdmvs.api import world_points
from gdmvs.data.synthetic import render_scene
from gdmvs.io import read_ply, write_mvsnet_scene
from gdmvs.metrics import pointcloud_metrics
from gdmvs.scene_depth import estimate_scene_depths, fuse_scene, write_colmap_workspace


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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--refine", default="both", choices=["both", "none", "patchmatch"])
    p.add_argument(
        "--threshold", type=float, help="precision/recall distance (default 1%% of depth)"
    )
    args = p.parse_args()
    colmap = shutil.which("colmap")
    s = render_scene(11, 240, 320, num_views=8, rig="ring", photo_textures=True)
    truth = truth_points(s)
    threshold = args.threshold or 0.01 * float(s.depths.mean())
    refines = {"both": [None, "patchmatch"], "none": [None], "patchmatch": ["patchmatch"]}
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
        for refine in refines[args.refine]:
            name = refine or "none"
            depth_dir = root / f"depth_{name}"
            t0 = time.perf_counter()
            estimate_scene_depths(root / "scene", depth_dir, refine=refine, progress=False)
            row: dict[str, object] = {"depth_seconds": round(time.perf_counter() - t0, 1)}
            fused = fuse_scene(
                root / "scene", depth_dir, root / f"gdmvs_{name}.ply", progress=False
            )
            row["gdmvs_fuse"] = score(read_ply(fused.path)["xyz"], truth, threshold)
            if colmap:
                ws = root / f"ws_{name}"
                write_colmap_workspace(root / "scene", depth_dir, ws)
                ply = root / f"colmap_{name}.ply"  # COLMAP's own defaults
                subprocess.run(
                    [colmap, "stereo_fusion", "--workspace_path", str(ws), "--workspace_format",
                     "COLMAP", "--input_type", "geometric", "--output_path", str(ply)],
                    check=True, capture_output=True, timeout=600,
                )  # fmt: skip
                row["colmap_stereo_fusion"] = score(read_ply(ply)["xyz"], truth, threshold)
            out[name] = row
    print(json.dumps(out))


if __name__ == "__main__":
    main()
