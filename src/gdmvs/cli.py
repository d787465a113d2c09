"""The ``gdmvs`` command: demo, train, info, convert, depth, fuse, eval."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["main"]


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


def _cmd_train(args: argparse.Namespace) -> int:
    from gdmvs.train import TrainConfig, train

    dataset = "synthetic" if args.data == "synthetic" else args.dataset
    cfg = TrainConfig(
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
    )
    train(cfg, resume=args.resume, max_steps=args.max_steps, progress=not args.no_progress)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``gdmvs`` command."""
    from gdmvs._version import __version__

    p = argparse.ArgumentParser(prog="gdmvs", description="Depth-range-free multi-view stereo.")
    p.add_argument("--version", action="version", version=f"gdmvs {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("info", help="print a weights file's metadata and parameter count")
    s.add_argument("file", nargs="?", help="a .safetensors file (default: the bundled weights)")
    s.set_defaults(func=_cmd_info)

    s = sub.add_parser("convert", help="convert a PyTorch checkpoint to safetensors")
    s.add_argument("src", help="checkpoint (.pth/.pt/.ckpt), read with weights_only=True")
    s.add_argument("dst", help="output .safetensors")
    s.add_argument("--preset", help="architecture, if the checkpoint holds no config")
    s.set_defaults(func=_cmd_convert)

    s = sub.add_parser("train", help="train on procedural scenes or an MVSNet-format dataset")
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
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--bf16", action="store_true", help="bfloat16 autocast")
    s.add_argument("--device", help="cpu or cuda (default: cuda when available)")
    s.add_argument("--eval-every", type=int, default=0)
    s.add_argument("--eval-scenes", type=int, default=8)
    s.add_argument("--checkpoint-every", type=int, default=0)
    s.add_argument("--workers", type=int, default=0)
    s.add_argument("--max-steps", type=int, help="stop at this step (resume later)")
    s.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.safetensors")
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=_cmd_train)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``gdmvs`` command; returns the exit status."""
    from gdmvs.errors import GdmvsError

    args = build_parser().parse_args(argv)
    try:
        code: int = args.func(args)
    except GdmvsError as e:
        print(f"gdmvs {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"gdmvs {args.command}: interrupted", file=sys.stderr)
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
