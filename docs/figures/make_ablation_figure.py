"""Draw docs/figures/ablation.png from the training ablation's committed scores.

    python docs/figures/make_ablation_figure.py docs/figures/data/ablation.json \
        docs/figures/ablation.png

The input is the JSON line ``benchmarks/ablate_training.py`` prints (kept in
the repo as docs/figures/data/ablation.json, with each row's ``log.csv``
under docs/figures/data/ablation/). One bar per row, in the driver's order,
on each benchmark: the real pair's mean AbsRel and median error, the held-out
set's AbsRel and delta < 1.05; the shaded band spans the ``base`` and
``scenes`` rows (the same recipe on two sets of scenes: the noise of one run).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

PANELS = (
    ("real", "abs_rel", "real pair: mean AbsRel (lower is better)"),
    ("real", "median_rel", "real pair: median relative error (lower is better)"),
    ("heldout", "abs_rel", "held-out: AbsRel (lower is better)"),
    ("heldout", "delta_1.05", "held-out: delta < 1.05 (higher is better)"),
)


def main(scores: Path, out: Path) -> None:
    """Read the driver's JSON line from SCORES and write the four panels to OUT."""
    data = json.loads(scores.read_text())
    rows = data["rows"]
    names = list(rows)
    fig, axes = plt.subplots(1, 4, figsize=(14, 0.35 * len(names) + 1.6), sharey=True)
    for ax, (bench, key, title) in zip(axes, PANELS, strict=True):
        values = [rows[n][bench][key] for n in names]
        colours = ["tab:grey" if n in ("base", "scenes") else "tab:blue" for n in names]
        ax.barh(range(len(names)), values, color=colours)
        noise = [rows[n][bench][key] for n in ("base", "scenes") if n in rows]
        if noise:
            ax.axvspan(min(noise), max(noise), color="tab:orange", alpha=0.25, lw=0)
        ax.set_title(title, fontsize=9)
        ax.grid(axis="x", alpha=0.3)
        ax.tick_params(labelsize=8)
    axes[0].set_yticks(range(len(names)), names)
    axes[0].invert_yaxis()
    fig.suptitle(
        f"training ablation: {data['steps']} steps per row from the first bundled weights "
        f"(held-out: {data['heldout_scenes']} scenes; band: base and scenes, the noise)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(out, dpi=90)


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
