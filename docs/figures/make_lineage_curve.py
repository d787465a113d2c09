r"""Draw docs/figures/training_lineage.png: every stage of the bundled weights, against CPU-hours.

    python docs/figures/make_lineage_curve.py docs/figures/training_lineage.png \
        --scores docs/figures/data/lineage_scores.csv            # from the repo alone
    python docs/figures/make_lineage_curve.py docs/figures/training_lineage.png \
        runs/real1 runs/real2 runs/real3 runs/real4 \
        --heldout runs/lineage_heldout.json --start-hours 1.25   # from training runs

``--scores`` reads the committed checkpoint scores (one row per scored
checkpoint: stage, size, step, cumulative CPU-hours, the real pair's mean
AbsRel, median and delta < 1.05, the held-out AbsRel and delta < 1.05;
``--stages real5`` keeps some stages, drawn from the end of the stage
before). Otherwise:

Each ``RUN`` is a ``gdmvs train`` output folder, in the order the stages ran.
``RUN/log.csv`` gives each step's wall time (x 2 cores = CPU time; a run that
was resumed restarts its clock, which is undone here). ``RUN/curve.jsonl``
holds one line per scored checkpoint, ``{"step": N, "real": <eval_real.py
output>}``, optionally with ``"heldout": <eval_heldout.py output>``.
``--heldout`` is one more ``eval_heldout.py`` output whose models are named
``RUN/stepN.safetensors`` (any other name is drawn at the start of the
lineage). ``--start-hours`` is the CPU time behind the first stage's initial
weights.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from gdmvs.train import elapsed_seconds

CORES = 2


def run_hours(run: Path) -> dict[int, float]:
    """Step -> CPU-hours since the run's start, from its log.csv (resumes undone)."""
    return {step: s * CORES / 3600 for step, s in elapsed_seconds(run / "log.csv").items()}


def gather(
    runs: list[Path], held_extra: dict[str, dict[str, float]], start: float
) -> tuple[list[tuple[float, ...]], list[tuple[float, ...]], list[tuple[float, str]]]:
    """Every scored checkpoint of RUNS placed at its cumulative CPU-hours.

    Returns:
        ``(real, held, bounds)``: ``(hours, mean AbsRel, median, delta<1.05)`` on the
        real pair, ``(hours, AbsRel, delta<1.05)`` on the held-out set, and each
        stage's ``(start hours, "HxW")``.
    """
    real: list[tuple[float, ...]] = []
    held: list[tuple[float, ...]] = []
    bounds: list[tuple[float, str]] = []
    for name, m in held_extra.items():
        if not any(name.startswith(str(run) + "/") for run in runs):
            held.append((start, m["abs_rel"], m["delta_1.05"]))
    for run in runs:
        hours = run_hours(run)
        cfg = json.loads((run / "train_config.json").read_text())
        bounds.append((start, f"{cfg['height']}x{cfg['width']}"))
        for line in (run / "curve.jsonl").read_text().splitlines():
            d = json.loads(line)
            x = start + hours[d["step"]]
            (m,) = d["real"]["models"].values()
            real.append((x, m["abs_rel"], m["median_rel"], m["delta_1.05"]))
            if "heldout" in d:
                (h,) = d["heldout"]["models"].values()
                held.append((x, h["abs_rel"], h["delta_1.05"]))
        for name, m in held_extra.items():
            match = re.fullmatch(re.escape(str(run)) + r"/step(\d+)\.safetensors", name)
            if match:
                held.append((start + hours[int(match[1])], m["abs_rel"], m["delta_1.05"]))
        start += hours[max(hours)]
    return sorted(real), sorted(held), bounds


def gather_scores(
    path: Path, stages: list[str] | None = None
) -> tuple[list[tuple[float, ...]], list[tuple[float, ...]], list[tuple[float, str]]]:
    """What :func:`gather` returns, from a CSV of checkpoint scores (see the module docstring)."""
    rows = list(csv.DictReader(path.open()))
    real: list[tuple[float, ...]] = []
    held: list[tuple[float, ...]] = []
    bounds: list[tuple[float, str]] = []
    end = 0.0  # where the stage before ended
    for i, r in enumerate(rows):
        first_of_stage = i == 0 or rows[i - 1]["stage"] != r["stage"]
        if first_of_stage and i > 0:
            end = float(rows[i - 1]["cpu_hours"])
        if stages is not None and r["stage"] not in stages:
            continue
        if first_of_stage:
            bounds.append((end, r["size"]))
            if i > 0 and stages is not None and rows[i - 1]["stage"] not in stages:
                _add(rows[i - 1], real, held)  # the stage's starting weights
        _add(r, real, held)
    return real, held, bounds


def _add(r: dict[str, str], real: list[tuple[float, ...]], held: list[tuple[float, ...]]) -> None:
    hours = float(r["cpu_hours"])
    real.append(
        (hours, float(r["real_abs_rel"]), float(r["real_median"]), float(r["real_delta_1.05"]))
    )
    held.append((hours, float(r["heldout_abs_rel"]), float(r["heldout_delta_1.05"])))


def main() -> None:
    """Parse the arguments, gather every scored checkpoint, draw the two panels."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path)
    p.add_argument("runs", type=Path, nargs="*")
    p.add_argument("--scores", type=Path, help="a CSV of checkpoint scores instead of RUNS")
    p.add_argument("--stages", nargs="+", help="with --scores: only these stages")
    p.add_argument("--heldout", type=Path, action="append", default=[])
    p.add_argument("--start-hours", type=float, default=0.0)
    args = p.parse_args()
    if (args.scores is None) == (not args.runs):
        p.error("give RUNS or --scores")

    if args.scores is not None:
        real, held, bounds = gather_scores(args.scores, args.stages)
    else:
        held_extra: dict[str, dict[str, float]] = {}
        for f in args.heldout:
            held_extra.update(json.loads(f.read_text())["models"])
        real, held, bounds = gather(args.runs, held_extra, args.start_hours)

    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8), constrained_layout=True, sharex=True)
    x, a, med, d105 = zip(*real, strict=True)
    ax[0].plot(x, a, "o-", ms=3, label="mean AbsRel")
    ax[0].plot(x, med, "s-", ms=3, label="median relative error")
    ax[0].plot(x, d105, "^-", ms=3, label="delta < 1.05")
    ax[0].axhline(0.10, color="grey", ls=":", label="target: AbsRel 0.10")
    ax[0].set_title("real pair (Middlebury Motorcycle, 640 px)")
    x, a, d105 = zip(*held, strict=True)
    ax[1].plot(x, a, "o-", ms=3, label="AbsRel")
    ax[1].plot(x, d105, "^-", ms=3, label="delta < 1.05")
    ax[1].axhline(0.10, color="grey", ls=":", label="targets: AbsRel 0.10")
    ax[1].axhline(0.70, color="grey", ls="--", label="delta < 1.05 at 0.70")
    ax[1].set_title("held-out procedural set (50 scenes, 256x320, 5 views)")
    for axis in ax:
        for i, (b, label) in enumerate(bounds):
            axis.axvline(b, color="k", alpha=0.15)
            y = 0.97 - 0.06 * (i % 2)  # short stages sit close: alternate the heights
            axis.text(b, y, f" {label}", fontsize=7, va="top", transform=axis.get_xaxis_transform())
        axis.set_xlabel("cumulative CPU-hours (2 cores)")
        axis.set_ylim(0, 0.8)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=7, loc="center right")
    fig.savefig(args.out, dpi=110)


if __name__ == "__main__":
    main()
