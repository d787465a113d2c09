"""Generate examples/estimate_depth.ipynb from examples/estimate_depth.py.

The notebook is not edited by hand: its code cells are the regions of the
script between a ``# %% <title>`` line and the next ``# %% end`` line
(dedented), and its parameter cell holds the defaults of the script's
command line. ``tests/test_examples.py`` checks that the committed notebook is
what this script generates.

Usage::

    PYTHONPATH=src python examples/make_notebook.py          # rewrite the notebook
    PYTHONPATH=src python examples/make_notebook.py --check  # exit 1 if it is stale
"""

from __future__ import annotations

import argparse
import importlib.util
import re
import sys
import textwrap
from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent
SCRIPT = HERE / "estimate_depth.py"
NOTEBOOK = HERE / "estimate_depth.ipynb"

_START = re.compile(r"^\s*# %% (?P<title>.+?)\s*$")
_END = re.compile(r"^\s*# %% end\s*$")

INTRO = """\
# Depth from calibrated views, without a depth range

This notebook renders a procedural scene with exact depth, estimates the
reference view's depth with `gdmvs.estimate_depth` and shows it beside the
confidence and the ground truth. The network gets images, intrinsics and
world-to-camera poses only: no depth range, near/far plane or scene bound.

It is generated from `examples/estimate_depth.py` by `examples/make_notebook.py`;
edit the script and regenerate rather than editing the notebook. See
`docs/quickstart.md` for your own data (COLMAP or MVSNet folders)."""

NOTES = {
    "Imports": "Everything comes from `gdmvs`; matplotlib only draws the result.",
    "Render a procedural scene": (
        "Every scene is a pure function of its seed. `scene.images` is `(V, 3, H, W)` in "
        "[0, 1], `scene.K` `(V, 3, 3)` in pixels, `scene.poses` `(V, 4, 4)` world-to-camera "
        "(OpenCV axes), `scene.depths` the exact z-depth of every view."
    ),
    "Estimate depth": (
        "`weights=None` uses the weights bundled with the package. `result.depth` is in the "
        "unit of the poses' translations; AbsRel is the mean of `|pred - gt| / gt`."
    ),
    "Plot the result": "Both depth maps share one colour scale, the ground truth's range.",
}

OUTRO = """\
Next: `docs/quickstart.md` runs the same call on a COLMAP or MVSNet scene
folder (`gdmvs.io.load_scene`), and `docs/conventions.md` pictures the camera
and pixel conventions."""


def regions(text: str) -> list[tuple[str, str]]:
    """The ``(title, code)`` regions of a script, in order.

    Raises:
        ValueError: on a region that is never closed, or an ``end`` without a start.
    """
    out: list[tuple[str, str]] = []
    title: str | None = None
    lines: list[str] = []
    for number, line in enumerate(text.splitlines(), start=1):
        if _END.match(line):
            if title is None:
                raise ValueError(f"{SCRIPT.name}:{number}: '# %% end' without a start")
            out.append((title, textwrap.dedent("\n".join(lines)).strip("\n")))
            title, lines = None, []
        elif (m := _START.match(line)) is not None:
            if title is not None:
                raise ValueError(f"{SCRIPT.name}:{number}: region {title!r} is not closed")
            title = m["title"]
        elif title is not None:
            lines.append(line)
    if title is not None:
        raise ValueError(f"{SCRIPT.name}: region {title!r} is not closed")
    return out


def parameters_cell() -> str:
    """The script's command-line defaults as notebook variables."""
    spec = importlib.util.spec_from_file_location("_gdmvs_example", SCRIPT)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {SCRIPT}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    defaults = vars(module.build_parser().parse_args(["--out", "unused"]))
    height, width = defaults["size"]
    return "\n".join(
        [
            f"seed = {defaults['seed']!r}  # the procedural scene's seed",
            f"height, width = {height!r}, {width!r}",
            f"views = {defaults['views']!r}  # 1 reference + sources",
            f"weights = {defaults['weights']!r}  # a .safetensors file; None: bundled",
        ]
    )


def build_notebook() -> nbformat.NotebookNode:
    """The notebook, with stable cell ids so that regenerating changes nothing."""
    found = dict(regions(SCRIPT.read_text(encoding="utf-8")))
    expected = ["Imports", "Plot the result", "Render a procedural scene", "Estimate depth"]
    missing = [t for t in expected if t not in found]
    if missing:
        raise ValueError(f"{SCRIPT.name}: missing regions {missing}")

    cells = [new_markdown_cell(INTRO, id="intro")]

    def section(title: str, code: str, key: str) -> None:
        cells.append(new_markdown_cell(f"## {title}\n\n{NOTES[title]}", id=f"{key}-md"))
        cells.append(new_code_cell(code, id=key))

    section("Imports", found["Imports"], "imports")
    cells.append(
        new_markdown_cell(
            "## Parameters\n\nThe defaults of `examples/estimate_depth.py`.", id="params-md"
        )
    )
    cells.append(new_code_cell(parameters_cell(), id="params"))
    section("Render a procedural scene", found["Render a procedural scene"], "render")
    section("Estimate depth", found["Estimate depth"], "estimate")
    plot = found["Plot the result"] + "\n\n\nfig = plot_result(scene, result)\nplt.show()"
    section("Plot the result", plot, "plot")
    cells.append(new_markdown_cell(OUTRO, id="next"))

    nb = new_notebook(cells=cells)
    nb.metadata = {
        "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
        "language_info": {"name": "python"},
    }
    nbformat.validate(nb)
    return nb


def render() -> str:
    """The notebook file's text."""
    return nbformat.writes(build_notebook()) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="only check the committed notebook")
    p.add_argument("--out", type=Path, default=NOTEBOOK)
    args = p.parse_args(argv)
    text = render()
    if args.check:
        current = args.out.read_text(encoding="utf-8") if args.out.is_file() else ""
        if current != text:
            print(f"{args.out} is stale: run python examples/make_notebook.py", file=sys.stderr)
            return 1
        print(f"{args.out} is up to date")
        return 0
    args.out.write_text(text, encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
