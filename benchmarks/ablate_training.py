"""The training ablation of docs/weights.md: one change per row, the same start and budget.

    python benchmarks/ablate_training.py                       # every row, then the scores
    python benchmarks/ablate_training.py --rows base loss --steps 20 --out runs/abl_try

Every row trains ``--steps`` steps (200) of ``gdmvs train`` from the same
start, the first bundled weights (1600 steps of the paper's recipe at
128x160; read from git, ``git show 2f5ca82:src/gdmvs/weights/...``, or given
with ``--init-weights``), with the same data seed and scenes, over
``--nproc`` processes (2, one thread each). ``BASE`` is the shipped recipe
at the start's resolution, 128x160, with 3 views (a step there takes about
1.4 s on 2 cores, 3.3 s at the long run's 192x256); each row of ``ROWS``
changes one setting of it, and ``scenes`` repeats the base on other
scenes, which measures the noise. (``--seed`` would not: from given weights
on procedural scenes it changes nothing, since it seeds the model's
initialisation and a real dataset's order only.)
A row whose ``final.safetensors`` exists is not trained again; one stopped
part-way resumes from its checkpoint.

Then every row's final weights (the network alone, ``refine=None``) are scored
by ``eval_real.py`` (the real pair, 640 px) and ``eval_heldout.py`` (the first
``--scenes`` held-out scenes, 256x320, 5 views), and one JSON line is
printed: ``{"rows": {ROW: {"change": ..., "real": {...}, "heldout": {...},
"train_seconds": ...}}, ...}``. ``--logs DIR`` copies each row's ``log.csv``
to ``DIR/ROW.csv`` (docs/figures/data/ablation/ is what docs/weights.md uses).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from gdmvs.train import elapsed_seconds

ROOT = Path(__file__).resolve().parents[1]
FIRST_WEIGHTS_COMMIT = "2f5ca82"
FIRST_WEIGHTS_PATH = "src/gdmvs/weights/gdmvs-small-synthetic.safetensors"

# The shipped recipe (docs/weights.md, "How they were trained"), at the long run's resolution.
BASE: dict[str, list[str] | None] = {
    "--preset": ["small"],
    "--init": ["search"],
    "--loss": ["log"],
    "--weighting": ["raft"],
    "--gamma": ["0.85"],
    "--schedule": ["cosine"],
    "--warmup": ["20"],
    "--lr": ["3e-4"],
    "--batch-size": ["2"],
    "--views": ["3"],
    "--height": ["128"],
    "--width": ["160"],
    "--iters": ["8", "2"],
    "--rigs": ["ring", "forward", "stereo"],
    "--photo-textures": [],
    "--augment": [],
    "--seed": ["1"],
    "--synthetic-offset": ["0"],
}

# Row -> (what it changes, the flags it sets; None removes a flag).
ROWS: dict[str, tuple[str, dict[str, list[str] | None]]] = {
    "base": ("the shipped recipe", {}),
    "scenes": (
        "the base on other scenes (`--synthetic-offset 100000`): the noise of one run",
        {"--synthetic-offset": ["100000"]},
    ),
    "weighting": ("the paper's loss weighting (`--weighting paper`)", {"--weighting": ["paper"]}),
    "loss": ("the paper's loss form (`--loss inverse`)", {"--loss": ["inverse"]}),
    "init": ("the paper's midpoint initialisation (`--init midpoint`)", {"--init": ["midpoint"]}),
    "textures": ("procedural textures only (no `--photo-textures`)", {"--photo-textures": None}),
    "rigs": ("no stereo rigs (`--rigs ring forward`)", {"--rigs": ["ring", "forward"]}),
    "resolution": (
        "training at 192x256, the long run's (`--height 192 --width 256`), 2.4x the time",
        {"--height": ["192"], "--width": ["256"]},
    ),
    "iterations": ("half the training iterations (`--iters 4 1`)", {"--iters": ["4", "1"]}),
    "schedule": (
        "a constant learning rate after the warm-up (`--schedule step`, no halving in one epoch)",
        {"--schedule": ["step"]},
    ),
}


def row_flags(changes: dict[str, list[str] | None]) -> list[str]:
    """The ``gdmvs train`` flags of a row: ``BASE`` with ``changes`` applied."""
    flags = {**BASE, **changes}
    return [a for k, v in flags.items() if v is not None for a in (k, *v)]


def first_weights(out: Path) -> Path:
    """The first bundled weights, written from git history to ``out/init.safetensors``."""
    dst = out / "init.safetensors"
    if not dst.exists():
        blob = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"{FIRST_WEIGHTS_COMMIT}:{FIRST_WEIGHTS_PATH}"],
            capture_output=True,
            check=False,
        )
        if blob.returncode != 0:
            raise SystemExit(
                f"cannot read the first bundled weights from git ({FIRST_WEIGHTS_COMMIT}): "
                f"{blob.stderr.decode().strip()}; pass --init-weights"
            )
        dst.write_bytes(blob.stdout)
    return dst


def train_row(name: str, init: Path, out: Path, steps: int, nproc: int) -> float:
    """Train one row (resuming if it stopped part-way); returns its wall seconds."""
    run = out / name
    if (run / "final.safetensors").exists():
        return last_seconds(run)
    _, changes = ROWS[name]
    launcher = [sys.executable, "-m", "gdmvs"]
    if nproc > 1:
        launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
        launcher += [f"--nproc-per-node={nproc}", "-m", "gdmvs"]
    cmd = [*launcher, "train", *row_flags(changes), "--init-weights", str(init)]
    cmd += ["--epochs", "1", "--steps-per-epoch", str(steps), "--checkpoint-every", "25"]
    cmd += ["--out", str(run), "--no-progress"]
    if (run / "checkpoint.safetensors").exists():
        cmd.append("--resume")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    print(f"[{name}] {' '.join(cmd)}", file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True, env=env)
    return last_seconds(run)


def last_seconds(run: Path) -> float:
    """Wall seconds of a run, resumes included (``gdmvs.train.elapsed_seconds``)."""
    return round(max(elapsed_seconds(run / "log.csv").values()), 1)


def score(script: str, models: list[str], *extra: str) -> dict[str, dict[str, float]]:
    """One benchmark script's ``models`` rows for these weights files."""
    cmd = [sys.executable, str(ROOT / "benchmarks" / script), *models, "--refine", "none", *extra]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])["models"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--nproc", type=int, default=2)
    p.add_argument("--scenes", type=int, default=20, help="held-out scenes scored")
    p.add_argument("--init-weights", type=Path, help="default: the first bundled weights")
    p.add_argument("--out", type=Path, default=Path("runs/ablate_training"))
    p.add_argument("--logs", type=Path, help="copy each row's log.csv to LOGS/ROW.csv")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    init = args.init_weights or first_weights(args.out)
    seconds = {n: train_row(n, init, args.out, args.steps, args.nproc) for n in args.rows}
    finals = [str(args.out / n / "final.safetensors") for n in args.rows]
    real = score("eval_real.py", finals, "--no-sgbm")
    held = score("eval_heldout.py", finals, "--scenes", str(args.scenes))
    rows = {}
    for name, final in zip(args.rows, finals, strict=True):
        rows[name] = {
            "change": ROWS[name][0],
            "flags": row_flags(ROWS[name][1]),
            "real": real[final],
            "heldout": held[final],
            "train_seconds": seconds[name],
        }
        if args.logs:
            args.logs.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(args.out / name / "log.csv", args.logs / f"{name}.csv")
    print(
        json.dumps(
            {
                "benchmark": "ablate_training",
                "steps": args.steps,
                "nproc": args.nproc,
                "heldout_scenes": args.scenes,
                "rows": rows,
            }
        )
    )


if __name__ == "__main__":
    main()
