"""Draw one training run's curves from its log.csv and its real-pair scores.

    python docs/figures/make_training_curve.py runs/real3 runs/real3/curve.png

``RUN/log.csv`` is what ``gdmvs train`` writes (held-out AbsRel at the
training size every ``--eval-every`` steps); ``RUN/curve.jsonl`` holds one
line per scored checkpoint, ``{"step": N, "real": <eval_real.py output>}``.
The CPU-hours axis undoes the clock restart of a resumed run, as
``make_lineage_curve.py`` does.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from make_lineage_curve import run_hours  # this folder is on sys.path when run as a script


def cpu_hours_per_step(run: Path) -> float:
    """RUN's CPU-hours per step over the whole run (2 cores, the clock of each resume added)."""
    hours = run_hours(run)
    return hours[max(hours)] / max(hours)


def main(run: Path, out: Path) -> None:
    """Draw the two panels from RUN and write them to OUT."""
    rows = list(csv.DictReader((run / "log.csv").open()))
    held = [
        (int(r["step"]), float(r["abs_rel"]), float(r["delta_1.05"])) for r in rows if r["abs_rel"]
    ]
    per_step = cpu_hours_per_step(run)
    real = []
    for line in (run / "curve.jsonl").read_text().splitlines():
        d = json.loads(line)
        (m,) = d["real"]["models"].values()
        real.append((d["step"], m["abs_rel"], m["median_rel"], m["delta_1.05"]))
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    s, a, med, d105 = zip(*real, strict=True)
    ax[0].plot(s, a, "o-", label="mean AbsRel")
    ax[0].plot(s, med, "s-", label="median relative error")
    ax[0].plot(s, d105, "^-", label="delta < 1.05")
    ax[0].axhline(0.10, color="grey", ls=":", label="issue target, AbsRel 0.10")
    ax[0].set_title("real pair (Middlebury Motorcycle, 640 px)")
    hs, ha, hd = zip(*held, strict=True)
    ax[1].plot(hs, ha, "o-", label="AbsRel")
    ax[1].plot(hs, hd, "^-", label="delta < 1.05")
    cfg = json.loads((run / "train_config.json").read_text())
    ax[1].set_title(
        f"{cfg['eval_scenes']} held-out procedural scenes, "
        f"{cfg['height']}x{cfg['width']}, {cfg['num_views']} views"
    )
    for axis in ax:
        axis.set_xlabel("step (batch 2)")
        axis.set_ylim(0, 1)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    top = ax[0].secondary_xaxis(
        "top",
        functions=(
            lambda x: x * per_step,
            lambda h: h / per_step,
        ),
    )
    top.set_xlabel("CPU-hours (2 cores)")
    fig.savefig(out, dpi=80)


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
