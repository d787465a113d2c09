"""The examples run, the notebook is what its generator writes, the figure script works.

Everything runs without installing the package: subprocesses and the notebook
kernel get ``PYTHONPATH=src`` (and ``OMP_NUM_THREADS=1``, to stay polite on
shared machines).
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    path = [str(ROOT / "src"), *filter(None, env.get("PYTHONPATH", "").split(os.pathsep))]
    env.update(PYTHONPATH=os.pathsep.join(path), OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    return env


def check_png(path: Path) -> tuple[int, int]:
    """Assert a complete PNG; return its (width, height)."""
    assert path.is_file(), f"{path} was not written"
    data = path.read_bytes()
    assert data.startswith(PNG_MAGIC), f"{path} is not a PNG"
    Image = pytest.importorskip("PIL.Image")
    with Image.open(path) as im:
        im.load()  # decodes every pixel: a truncated file fails here
        return im.size


def load_module(path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"_test_{path.stem}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_example_script_writes_a_figure(tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, str(EXAMPLES / "estimate_depth.py"), "--out", str(out)]
    cmd += ["--size", "64", "80", "--views", "3", "--seed", "1"]
    proc = subprocess.run(
        cmd, env=child_env(), cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    assert "AbsRel = " in proc.stdout
    width, height = check_png(out / "example.png")
    assert width > 2 * height  # four panels side by side


def test_example_script_refuses_a_missing_weights_file(tmp_path):
    cmd = [sys.executable, str(EXAMPLES / "estimate_depth.py"), "--out", str(tmp_path)]
    cmd += ["--size", "32", "32", "--views", "2", "--weights", str(tmp_path / "none.safetensors")]
    proc = subprocess.run(
        cmd, env=child_env(), cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode != 0
    assert "none.safetensors: no such file" in proc.stderr


def test_committed_notebook_is_what_make_notebook_generates():
    pytest.importorskip("nbformat")
    gen = load_module(EXAMPLES / "make_notebook.py")
    committed = (EXAMPLES / "estimate_depth.ipynb").read_text(encoding="utf-8")
    assert committed == gen.render(), (
        "examples/estimate_depth.ipynb is stale: run `python examples/make_notebook.py`"
    )


def test_notebook_cells_come_from_the_script():
    nbformat = pytest.importorskip("nbformat")
    nb = nbformat.reads((EXAMPLES / "estimate_depth.ipynb").read_text(), as_version=4)
    script = (EXAMPLES / "estimate_depth.py").read_text()
    code = [c.source for c in nb.cells if c.cell_type == "code"]
    assert "gdmvs.estimate_depth(" in "\n".join(code)
    assert code[-1].rstrip().endswith("plt.show()")
    # Every code line is a line of the script, but for the parameters and plt.show().
    script_lines = {line.strip() for line in script.splitlines()}
    own = ("seed =", "height, width =", "views =", "weights =", "plt.show()")
    for source in code:
        for line in source.splitlines():
            if line.strip() and not line.startswith(own):
                assert line.strip() in script_lines, f"notebook line not in the script: {line}"


def test_make_notebook_rejects_an_unclosed_region():
    pytest.importorskip("nbformat")
    gen = load_module(EXAMPLES / "make_notebook.py")
    with pytest.raises(ValueError, match="not closed"):
        gen.regions("# %% A\nx = 1\n")
    assert gen.regions("# %% A\n    x = 1\n# %% end\n") == [("A", "x = 1")]


def test_notebook_executes(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    # The kernel inherits this process's environment: gdmvs from src/, one thread,
    # and matplotlib's inline backend (not Agg), so that plt.show() yields a PNG.
    for key, value in child_env().items():
        monkeypatch.setenv(key, value)
    monkeypatch.delenv("MPLBACKEND")
    nb = nbformat.reads((EXAMPLES / "estimate_depth.ipynb").read_text(), as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=300,
        kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},
    )
    client.execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    text = "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
    assert "AbsRel = " in text
    assert any("image/png" in o.get("data", {}) for o in outputs), "the plot cell shows no figure"


def test_conventions_figure_script_runs(tmp_path):
    out = tmp_path / "conventions.png"
    script = ROOT / "docs" / "figures" / "make_conventions_figure.py"
    cmd = [sys.executable, str(script), "--out", str(out), "--dpi", "40"]
    proc = subprocess.run(
        cmd, env=child_env(), cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    check_png(out)


def test_committed_conventions_figure_is_a_png():
    width, height = check_png(ROOT / "docs" / "figures" / "conventions.png")
    assert width > height > 400


def _fake_run(
    folder: Path, steps_seconds: list[tuple[int, float]], scored: dict[int, float]
) -> None:
    """A minimal ``gdmvs train`` output folder: log.csv, train_config.json, curve.jsonl."""
    folder.mkdir()
    rows = ["step,seconds"] + [f"{s},{t}" for s, t in steps_seconds]
    (folder / "log.csv").write_text("\n".join(rows) + "\n")
    (folder / "train_config.json").write_text('{"height": 64, "width": 80}')
    real = {"abs_rel": 0.2, "median_rel": 0.05, "delta_1.05": 0.5}
    lines = []
    for step, held in scored.items():
        entry = {
            "step": step,
            "real": {"models": {f"{folder}/step{step}.safetensors": real}},
            "heldout": {"models": {"x": {"abs_rel": held, "delta_1.05": 0.5}}},
        }
        lines.append(json.dumps(entry))
    (folder / "curve.jsonl").write_text("\n".join(lines) + "\n")


def test_lineage_curve_counts_cpu_hours_across_stages_and_resumes(tmp_path):
    gen = load_module(ROOT / "docs" / "figures" / "make_lineage_curve.py")
    # The second run was resumed after step 2: its clock restarts at 0.
    _fake_run(tmp_path / "a", [(1, 900.0), (2, 1800.0)], {2: 0.3})
    _fake_run(tmp_path / "b", [(1, 1800.0), (2, 3600.0), (3, 900.0), (4, 1800.0)], {4: 0.2})
    hours = gen.run_hours(tmp_path / "b")
    assert hours == {1: 1.0, 2: 2.0, 3: 2.5, 4: 3.0}  # 2 cores x wall time

    extra = {
        "init.safetensors": {"abs_rel": 0.5, "delta_1.05": 0.1},
        f"{tmp_path / 'a'}/step1.safetensors": {"abs_rel": 0.4, "delta_1.05": 0.2},
    }
    real, held, bounds = gen.gather([tmp_path / "a", tmp_path / "b"], extra, 1.0)
    # a starts after the initial weights' hour and lasts 1 hour; b starts at 2.0.
    assert bounds == [(1.0, "64x80"), (2.0, "64x80")]
    assert [r[0] for r in real] == [2.0, 5.0]
    assert held == [(1.0, 0.5, 0.1), (1.5, 0.4, 0.2), (2.0, 0.3, 0.5), (5.0, 0.2, 0.5)]

    heldout = tmp_path / "heldout.json"
    heldout.write_text(json.dumps({"models": extra}))
    out = tmp_path / "lineage.png"
    cmd = [sys.executable, str(ROOT / "docs" / "figures" / "make_lineage_curve.py"), str(out)]
    cmd += [str(tmp_path / "a"), str(tmp_path / "b"), "--heldout", str(heldout)]
    cmd += ["--start-hours", "1.0"]
    proc = subprocess.run(cmd, env=child_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    check_png(out)


def test_training_curve_draws_a_resumed_run(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    # Resumed after step 2: the clock restarts; the held-out columns are filled every 2 steps.
    rows = [
        "step,seconds,abs_rel,delta_1.05",
        "1,900,,",
        "2,1800,0.3,0.4",
        "3,900,,",
        "4,1800,0.2,0.5",
    ]
    (run / "log.csv").write_text("\n".join(rows) + "\n")
    cfg = {"eval_scenes": 4, "height": 64, "width": 80, "num_views": 3}
    (run / "train_config.json").write_text(json.dumps(cfg))
    real = {"models": {"m": {"abs_rel": 0.2, "median_rel": 0.05, "delta_1.05": 0.5}}}
    lines = [json.dumps({"step": s, "real": real}) for s in (2, 4)]
    (run / "curve.jsonl").write_text("\n".join(lines) + "\n")
    out = tmp_path / "curve.png"
    cmd = [
        sys.executable,
        str(ROOT / "docs" / "figures" / "make_training_curve.py"),
        str(run),
        str(out),
    ]
    proc = subprocess.run(cmd, env=child_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    check_png(out)


def test_lineage_figures_redraw_from_the_committed_scores(tmp_path):
    """docs/weights.md's lineage figures come from docs/figures/data alone."""
    gen = load_module(ROOT / "docs" / "figures" / "make_lineage_curve.py")
    scores = ROOT / "docs" / "figures" / "data" / "lineage_scores.csv"
    real, held, bounds = gen.gather_scores(scores)
    assert [b[1] for b in bounds] == [
        "128x160",
        "192x256",
        "192x256",
        "256x320",
        "384x512",
        "384x512",
    ]
    assert real[0][0] == 1.25 and real[-1][0] == 15.17 and len(real) == len(held) == 11
    # The shipped weights' row is the one docs/weights.md quotes.
    assert real[-1][1:] == (0.0656, 0.0215, 0.710) and held[-1][1:] == (0.0799, 0.608)
    real5, _, bounds5 = gen.gather_scores(scores, ["real5"])
    assert bounds5 == [(11.75, "384x512")] and real5[0] == real[5] and len(real5) == 6
    for args in ([], ["--stages", "real5"]):
        out = tmp_path / f"lineage{len(args)}.png"
        cmd = [sys.executable, str(ROOT / "docs" / "figures" / "make_lineage_curve.py"), str(out)]
        cmd += ["--scores", str(scores), *args]
        proc = subprocess.run(cmd, env=child_env(), capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        check_png(out)


def test_ablation_figure_redraws_from_the_committed_scores(tmp_path):
    """docs/weights.md's ablation table and figure come from docs/figures/data alone."""
    data = ROOT / "docs" / "figures" / "data"
    scores = json.loads((data / "ablation.json").read_text())
    spec = importlib.util.spec_from_file_location(
        "_abl", ROOT / "benchmarks" / "ablate_training.py"
    )
    assert spec is not None and spec.loader is not None
    abl = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(abl)
    # Every row of the driver was measured, with the flags the driver gives it today.
    assert list(scores["rows"]) == list(abl.ROWS)
    for name, row in scores["rows"].items():
        assert row["flags"] == abl.row_flags(abl.ROWS[name][1]), name
        assert (data / "ablation" / f"{name}.csv").is_file(), name
        steps = [
            line.split(",")[0] for line in (data / "ablation" / f"{name}.csv").read_text().split()
        ]
        assert steps[-1] == str(scores["steps"]), name
    out = tmp_path / "ablation.png"
    cmd = [sys.executable, str(ROOT / "docs" / "figures" / "make_ablation_figure.py")]
    cmd += [str(data / "ablation.json"), str(out)]
    proc = subprocess.run(cmd, env=child_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    check_png(out)
