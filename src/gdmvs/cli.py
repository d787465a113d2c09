"""The ``gdmvs`` command: demo, train, info, convert, depth, fuse, eval."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from gdmvs.train import TrainConfig

__all__ = ["main"]


def _cmd_demo(args: argparse.Namespace) -> int:
    from gdmvs.demo import run_demo

    res = run_demo(
        args.out,
        seed=args.seed,
        size=(args.size[0], args.size[1]),
        views=args.views,
        weights=args.weights,
        device=args.device,
    )
    print(f"AbsRel {res.abs_rel:.4f}   delta<1.05 {res.delta_105:.3f}   time {res.seconds:.2f} s")
    for f in res.files:
        print(f"wrote {f}")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from gdmvs.weights import bundled_weights_path, load_model, read_metadata

    path = Path(args.file) if args.file else bundled_weights_path()
    meta = read_metadata(path)
    model = load_model(path)
    n = sum(p.numel() for p in model.parameters())
    print(f"file:            {path}")
    print(f"format version:  {meta['format_version']}")
    print(f"written by:      gdmvs {meta['gdmvs_version']}")
    print(f"parameters:      {n:,}")
    print(f"config:          {meta['config'].to_json()}")
    print(f"provenance:      {json.dumps(meta['provenance'], sort_keys=True)}")
    return 0


def _cmd_convert(args: argparse.Namespace) -> int:
    from gdmvs.config import preset
    from gdmvs.weights import convert_checkpoint

    cfg = preset(args.preset) if args.preset else None
    out = convert_checkpoint(args.src, args.dst, config=cfg)
    print(f"wrote {out}")
    return 0


def _train_config(args: argparse.Namespace) -> TrainConfig:
    """The ``TrainConfig`` of parsed ``gdmvs train`` arguments."""
    from gdmvs.config import preset
    from gdmvs.train import TrainConfig

    dataset = "synthetic" if args.data == "synthetic" else args.dataset
    return TrainConfig(
        out=args.out,
        data=args.data,
        dataset=dataset,
        preset=args.preset,
        epochs=args.epochs,
        steps_per_epoch=args.steps_per_epoch,
        batch_size=args.batch_size,
        lr=args.lr,
        lr_halve_every=args.lr_halve_every,
        num_views=args.views,
        height=args.height,
        width=args.width,
        seed=args.seed,
        bf16=args.bf16,
        device=args.device,
        eval_every=args.eval_every,
        eval_scenes=args.eval_scenes,
        checkpoint_every=args.checkpoint_every,
        num_workers=args.workers,
        iters=(args.iters[0], args.iters[1]),
        model=preset(args.preset).replace(init=args.init) if args.init else None,
        loss=args.loss,
        weighting=args.weighting,
        search_weight=args.search_weight,
        schedule=args.schedule,
        warmup_steps=args.warmup,
        init_weights=args.init_weights,
        rigs=tuple(args.rigs),
        photo_textures=args.photo_textures,
        augment=args.augment,
        gamma=args.gamma,
        synthetic_offset=args.synthetic_offset,
    )


def _cmd_train(args: argparse.Namespace) -> int:
    from gdmvs.train import train

    cfg = _train_config(args)
    train(cfg, resume=args.resume, max_steps=args.max_steps, progress=not args.no_progress)
    return 0


# --- depth, fuse, eval: scenes in, point clouds out ---------------------------------


def _scene_errors(exc: BaseException) -> Exception:
    """A file-system or missing-extra error as a GdmvsError, so main() prints it."""
    from gdmvs.errors import GdmvsError

    if isinstance(exc, OSError) and exc.filename is not None:
        return GdmvsError(f"{exc.filename}: {exc.strerror}")
    return GdmvsError(str(exc))


def _parse_shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected i/n such as 0/4, got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"expected i/n with 0 <= i < n, got {text!r}")
    return i, n


_DTYPES = ("float32", "bfloat16", "float16")


def _cmd_depth(args: argparse.Namespace) -> int:
    import torch

    from gdmvs.scene_depth import SceneDepthError, estimate_scene_depths, write_colmap_workspace

    failure: SceneDepthError | None = None
    try:
        try:
            written = estimate_scene_depths(
                args.scene,
                args.out,
                format=args.format,
                num_src=args.num_src,
                max_size=args.max_size,
                weights=args.weights,
                device=args.device,
                shard=args.shard,
                progress=not args.no_progress,
                iters=None if args.iters is None else (args.iters[0], args.iters[1]),
                overwrite=args.overwrite,
                dtype=getattr(torch, args.dtype),
                refine=None if args.refine == "none" else args.refine,
                geometric=args.geometric,
            )
        except SceneDepthError as e:
            # The views that succeeded still make a workspace: a failed view must
            # not silently cancel it.
            failure, written = e, e.written
        if args.colmap_workspace:
            in_ws = write_colmap_workspace(
                args.scene, args.out, args.colmap_workspace, min_confidence=args.min_confidence
            )
            print(
                f"wrote a COLMAP dense workspace of {len(in_ws)} views to {args.colmap_workspace}"
            )
            if failure is not None:
                missing = ", ".join(name for name, _ in failure.failed)
                print(
                    f"gdmvs depth: the workspace lacks the failed views: {missing}", file=sys.stderr
                )
    except (OSError, ImportError) as e:
        raise _scene_errors(e) from e
    print(f"wrote {len(written)} depth maps to {Path(args.out) / 'depth'}")
    if failure is not None:
        print(f"gdmvs depth: {failure}", file=sys.stderr)
        return 1
    return 0


def _cmd_fuse(args: argparse.Namespace) -> int:
    from gdmvs.scene_depth import fuse_scene

    try:
        cloud = fuse_scene(
            args.scene,
            args.depths,
            args.out,
            format=args.format,
            num_src=args.num_src,
            min_consistent=args.min_consistent,
            max_reproj_px=args.max_reproj_px,
            max_rel_depth=args.max_rel_depth,
            min_confidence=args.min_confidence,
            normals=args.normals,
            progress=not args.no_progress,
        )
    except (OSError, ImportError) as e:
        raise _scene_errors(e) from e
    print(f"wrote {len(cloud)} points to {args.out}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    try:
        if args.cloud is not None:
            from gdmvs.io import read_ply
            from gdmvs.metrics import dtu_ground_plane, dtu_observation_mask, pointcloud_metrics

            m = pointcloud_metrics(
                read_ply(args.cloud)["xyz"],
                read_ply(args.gt)["xyz"],
                downsample=args.downsample or None,
                max_dist=args.max_dist,
                obs_mask=dtu_observation_mask(args.obs_mask) if args.obs_mask else None,
                gt_mask=dtu_ground_plane(args.ground_plane) if args.ground_plane else None,
                outliers=args.outliers,
                threshold=args.threshold,
            )
            if args.json:
                print(json.dumps({"cloud": args.cloud, "gt": args.gt, **m}))
                return 0
            for k, v in m.items():
                print(f"{k:<13} {v:.6g}")
            return 0
        import numpy as np

        from gdmvs.metrics import DEPTH_METRIC_KEYS
        from gdmvs.scene_depth import evaluate_depth_maps

        rows = evaluate_depth_maps(args.depth, args.gt)
    except (OSError, ImportError) as e:
        raise _scene_errors(e) from e
    mean = {k: float(np.mean([r[k] for r in rows.values()])) for k in DEPTH_METRIC_KEYS}
    if args.json:
        print(json.dumps({"views": rows, "mean": mean, "count": len(rows)}))
        return 0
    width = max(len("mean"), *(len(k) for k in rows))
    print(f"{'view':<{width}}" + "".join(f" {k:>12}" for k in DEPTH_METRIC_KEYS))
    for key, r in [*rows.items(), ("mean", mean)]:
        print(f"{key:<{width}}" + "".join(f" {r[k]:>12.6g}" for k in DEPTH_METRIC_KEYS))
    print(f"{len(rows)} depth maps scored")
    return 0


def _positive_int(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return n


def _add_threads(s: argparse.ArgumentParser) -> None:
    s.add_argument(
        "--threads",
        type=_positive_int,
        help="CPU threads for torch (default: torch's, one per core); see docs/performance.md",
    )


def _add_scene_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The depth, fuse and eval subcommands."""
    s = sub.add_parser("depth", help="estimate depth for every view of an MVSNet or COLMAP scene")
    _add_threads(s)
    s.add_argument("scene", help="MVSNet folder (cams/, pair.txt) or COLMAP workspace")
    s.add_argument("--out", required=True, help="output folder (depth/, confidence/, preview/)")
    s.add_argument("--format", choices=["mvsnet", "colmap"], help="default: detected")
    s.add_argument("--num-src", type=int, default=4, help="source views per reference")
    s.add_argument("--max-size", type=int, help="downscale so the longer side is at most N px")
    s.add_argument("--weights", help="a .safetensors file (default: the bundled weights)")
    s.add_argument("--device", help="cpu, cuda, cuda:1 ... (default: cuda when available)")
    s.add_argument(
        "--shard", type=_parse_shard, metavar="I/N", help="process views v %% N == I only"
    )
    s.add_argument("--iters", type=int, nargs=2, metavar=("COARSE", "FINE"))
    s.add_argument("--overwrite", action="store_true", help="redo every view, whatever exists")
    s.add_argument(
        "--dtype",
        choices=_DTYPES,
        default="float32",
        help="the networks' precision (float16: CUDA only; docs/performance.md)",
    )
    s.add_argument(
        "--refine",
        choices=["patchmatch", "none"],
        default="patchmatch",
        help="refine the network's depth by PatchMatch at full resolution (default), "
        "or keep the network's output (docs/design.md)",
    )
    s.add_argument(
        "--geometric",
        action="store_true",
        help="a second, geometric-consistency PatchMatch pass over the scene's views "
        "(better depth, about 1.3-1.5x the time; not with --shard; docs/design.md)",
    )
    s.add_argument(
        "--colmap-workspace",
        metavar="DIR",
        help="also lay the depth out as a COLMAP dense workspace (for colmap stereo_fusion)",
    )
    s.add_argument(
        "--min-confidence",
        type=float,
        help="with --colmap-workspace: zero the depth below this confidence",
    )
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=_cmd_depth)

    s = sub.add_parser("fuse", help="fuse a scene's depth maps into a PLY point cloud")
    _add_threads(s)
    s.add_argument("scene", help="the scene folder the depth maps belong to")
    s.add_argument("depths", help="output folder of 'gdmvs depth', or a folder of <view>.pfm")
    s.add_argument("--out", required=True, help="output .ply")
    s.add_argument("--format", choices=["mvsnet", "colmap"], help="default: detected")
    s.add_argument("--num-src", type=int, default=10, help="sources checked per view")
    # Chosen on the held-out scenes (benchmarks/fusion_grid.py, docs/performance.md).
    s.add_argument("--min-consistent", type=int, default=2, help="sources that must agree")
    s.add_argument("--max-reproj-px", type=float, default=2.0, help="round-trip distance, px")
    s.add_argument("--max-rel-depth", type=float, default=0.02, help="relative depth agreement")
    s.add_argument("--min-confidence", type=float, help="keep confidence above this")
    s.add_argument("--normals", action="store_true", help="estimate and write normals")
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=_cmd_fuse)

    s = sub.add_parser("eval", help="score depth maps or a point cloud against ground truth")
    _add_threads(s)
    what = s.add_mutually_exclusive_group(required=True)
    what.add_argument("--depth", help="folder of predicted .pfm depth maps (matched by name)")
    what.add_argument("--cloud", help="predicted .ply point cloud")
    s.add_argument("--gt", required=True, help="ground-truth folder of .pfm, or a .ply")
    s.add_argument(
        "--downsample",
        type=float,
        default=0.0,
        help="thin the cloud to this voxel size first, scene units (DTU: 0.2; default: 0, none,"
        " as pointcloud_metrics)",
    )
    s.add_argument(
        "--max-dist", type=float, default=20.0, help="cap on distances, scene units (DTU: 20)"
    )
    s.add_argument(
        "--threshold", type=float, help="also report precision/recall/F-score (absolute distance)"
    )
    s.add_argument(
        "--outliers",
        choices=["cap", "discard"],
        default="cap",
        help="distances beyond --max-dist: capped, or dropped as DTU's script does",
    )
    s.add_argument("--obs-mask", help="DTU ObsMask<scan>_10.mat: accuracy only where observed")
    s.add_argument("--ground-plane", help="DTU Plane<scan>.mat: completeness only above it")
    s.add_argument("--json", action="store_true", help="print one JSON line instead of a table")
    s.set_defaults(func=_cmd_eval)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``gdmvs`` command."""
    from gdmvs._version import __version__

    p = argparse.ArgumentParser(prog="gdmvs", description="Depth-range-free multi-view stereo.")
    p.add_argument("--version", action="version", version=f"gdmvs {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("demo", help="estimate the depth of a procedural scene and write pictures")
    _add_threads(s)
    s.add_argument("--out", default="demo_out", help="output folder")
    s.add_argument(
        "--seed", type=int, default=1_000_000, help="scene seed (default: held-out scene 0)"
    )
    s.add_argument("--size", type=int, nargs=2, default=[256, 320], metavar=("H", "W"))
    s.add_argument("--views", type=int, default=5, help="views, reference included")
    s.add_argument("--weights", help="a .safetensors file (default: the bundled weights)")
    s.add_argument("--device", help="cpu or cuda (default: cpu)")
    s.set_defaults(func=_cmd_demo)

    s = sub.add_parser("info", help="print a weights file's metadata and parameter count")
    s.add_argument("file", nargs="?", help="a .safetensors file (default: the bundled weights)")
    s.set_defaults(func=_cmd_info)

    s = sub.add_parser("convert", help="convert a PyTorch checkpoint to safetensors")
    s.add_argument("src", help="checkpoint (.pth/.pt/.ckpt), read with weights_only=True")
    s.add_argument("dst", help="output .safetensors")
    s.add_argument("--preset", help="architecture, if the checkpoint holds no config")
    s.set_defaults(func=_cmd_convert)

    s = sub.add_parser("train", help="train on procedural scenes or an MVSNet-format dataset")
    _add_threads(s)
    s.add_argument("--data", default="synthetic", help="'synthetic' or a dataset root")
    s.add_argument(
        "--dataset",
        default="dtu",
        choices=["dtu", "blendedmvs", "mvsnet"],
        help="layout of --data when it is a folder",
    )
    s.add_argument("--preset", default="small", help="model preset (base, small, pairwise, ...)")
    s.add_argument("--out", default="runs/train", help="run folder")
    s.add_argument("--epochs", type=int, default=16)
    s.add_argument("--steps-per-epoch", type=int, default=250)
    s.add_argument("--batch-size", type=int, default=4, help="global batch, split across ranks")
    s.add_argument("--lr", type=float, default=2e-4)
    s.add_argument("--lr-halve-every", type=int, default=4, help="epochs between lr halvings")
    s.add_argument("--views", type=int, default=5)
    s.add_argument("--height", type=int, default=128)
    s.add_argument("--width", type=int, default=160)
    s.add_argument("--iters", type=int, nargs=2, default=[8, 2], metavar=("COARSE", "FINE"))
    s.add_argument(
        "--seed",
        type=int,
        default=0,
        help="model init and real-data order (scenes: --synthetic-offset)",
    )
    s.add_argument("--bf16", action="store_true", help="bfloat16 autocast")
    s.add_argument("--device", help="cpu or cuda (default: cuda when available)")
    s.add_argument("--eval-every", type=int, default=0)
    s.add_argument("--eval-scenes", type=int, default=8)
    s.add_argument("--checkpoint-every", type=int, default=0)
    s.add_argument("--workers", type=int, default=0)
    s.add_argument("--max-steps", type=int, help="stop at this step (resume later)")
    s.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.safetensors")
    s.add_argument("--no-progress", action="store_true")
    s.add_argument(
        "--init", choices=["midpoint", "search"], help="initialisation (default: the preset's)"
    )
    s.add_argument("--loss", default="inverse", choices=["inverse", "log"])
    s.add_argument("--weighting", default="paper", choices=["paper", "raft"])
    s.add_argument("--gamma", type=float, default=0.9, help="sequence-loss decay")
    s.add_argument("--search-weight", type=float, default=0.5)
    s.add_argument("--schedule", default="step", choices=["step", "cosine"])
    s.add_argument("--warmup", type=int, default=0, help="linear warm-up steps")
    s.add_argument("--init-weights", help="start from these weights (matching parameters)")
    s.add_argument(
        "--rigs",
        nargs="+",
        default=["ring", "forward"],
        choices=["ring", "forward", "stereo"],
        help="synthetic rigs, drawn uniformly from the list (repeat one to weight it)",
    )
    s.add_argument("--photo-textures", action="store_true", help="needs scikit-image")
    s.add_argument("--augment", action="store_true", help="per-view photometric augmentation")
    s.add_argument(
        "--synthetic-offset", type=int, default=0, help="seed of the first synthetic scene"
    )
    s.set_defaults(func=_cmd_train)

    _add_scene_commands(sub)
    return p


def _optional_dependencies(args: argparse.Namespace) -> list[tuple[str, str]]:
    """The optional modules a command will need, as ``(module, purpose)``."""
    images = ("PIL.Image", f"gdmvs {args.command} (reading images)")
    if args.command == "demo":
        return [("matplotlib", "gdmvs demo (its figure)"), images]
    if args.command == "depth":
        return [images]
    if args.command == "fuse":
        return [("plyfile", "gdmvs fuse (writing the .ply)"), images]
    if args.command == "eval" and args.cloud is not None:
        return [("plyfile", "gdmvs eval --cloud"), ("scipy", "gdmvs eval --cloud")]
    return []


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``gdmvs`` command; returns the exit status."""
    from gdmvs.errors import GdmvsError
    from gdmvs.io._common import require

    args = build_parser().parse_args(argv)
    # A missing extra is said before any work, not after a long run.
    for module, purpose in _optional_dependencies(args):
        try:
            require(module, purpose)
        except ImportError as e:
            print(f"gdmvs {args.command}: error: {e}", file=sys.stderr)
            return 2
    if getattr(args, "threads", None) is not None:
        import torch

        torch.set_num_threads(args.threads)
    try:
        code: int = args.func(args)
        sys.stdout.flush()  # inside the try: a closed pipe shows here, not at exit
    except BrokenPipeError:
        # The reader stopped early (`gdmvs info | head`): end quietly, as Unix tools do.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except GdmvsError as e:
        print(f"gdmvs {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"gdmvs {args.command}: interrupted", file=sys.stderr)
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
