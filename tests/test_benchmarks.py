"""The benchmark scripts run and print the JSON lines the docs quote (no timing asserted)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, *args: str) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *args],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_bench_forward_reports_time_memory_flops_and_dtype():
    out = _run(
        "bench_forward.py", "--preset", "small", "--init", "search", "--sizes", "64x80",
        "--repeats", "1", "--scaling-views", "3", "--dtype", "bfloat16",
    )  # fmt: skip
    assert out["dtype"] == "bfloat16" and out["init"] == "search"
    (row,) = out["results"]
    assert row["size"] == "64x80" and row["views"] == 5
    assert row["seconds"] > 0 and 0.1 < row["peak_rss_gb"] < 8 and row["gflop"] > 0
    assert 0 < row["fraction_of_matmul_peak"] and out["matmul_gflops_per_s"] > 0
    assert out["scaling_views"]["views"] == 3


def test_eval_heldout_takes_iterations_and_dtype():
    base = ["untrained:small", "--scenes", "1", "--size", "64", "80", "--iters", "1", "1"]
    a = _run("eval_heldout.py", *base)
    b = _run("eval_heldout.py", *base, "--dtype", "bfloat16")
    assert a["iters"] == [1, 1] and b["dtype"] == "bfloat16"
    ra, rb = a["models"]["untrained:small"], b["models"]["untrained:small"]
    assert 0 < ra["abs_rel"] < 10 and 0 <= ra["delta_1.05"] <= 1
    # Half precision changes the networks' arithmetic, not what is measured.
    assert abs(ra["abs_rel"] - rb["abs_rel"]) < 0.1 * ra["abs_rel"]
