"""The benchmark scripts run and print the JSON lines the docs quote (no timing asserted)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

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


def test_bench_forward_times_the_refinement_beside_the_network():
    out = _run(
        "bench_forward.py", "--bundled", "--refine", "--sizes", "64x80:2", "--repeats", "2",
        "--scaling-views", "3",
    )  # fmt: skip
    (row,) = out["results"]
    assert out["preset"] == "bundled" and row["views"] == 2
    assert row["refine_seconds"] > 0
    # One refinement after each of the network's runs; the medians are compared.
    assert len(row["refine_seconds_all"]) == len(row["seconds_all"]) == 2
    assert abs(row["refine_seconds"] - sum(row["refine_seconds_all"]) / 2) <= 1e-3
    # Both times are printed rounded to the millisecond; the ratio is of the raw times.
    ratio = row["refine_seconds"] / row["seconds"]
    assert abs(row["refine_over_network"] - ratio) <= 0.005 + 0.001 * (1 + ratio) / row["seconds"]


def test_eval_heldout_takes_iterations_and_dtype():
    base = ["untrained:small", "--scenes", "1", "--size", "64", "80", "--iters", "1", "1"]
    a = _run("eval_heldout.py", *base)
    b = _run("eval_heldout.py", *base, "--dtype", "bfloat16")
    assert a["iters"] == [1, 1] and b["dtype"] == "bfloat16"
    ra, rb = a["models"]["untrained:small"], b["models"]["untrained:small"]
    assert 0 < ra["abs_rel"] < 10 and 0 <= ra["delta_1.05"] <= 1
    # Half precision changes the networks' arithmetic, not what is measured.
    assert abs(ra["abs_rel"] - rb["abs_rel"]) < 0.1 * ra["abs_rel"]
    # Both outputs by default: the network's and its PatchMatch refinement.
    refined = a["models"]["untrained:small+patchmatch"]
    assert 0 <= refined["delta_1.01"] <= refined["delta_1.05"] <= refined["delta_1.25"] <= 1
    assert refined["seconds_per_scene"] > ra["seconds_per_scene"]
    only = _run("eval_heldout.py", *base, "--refine", "none")
    assert list(only["models"]) == ["untrained:small"]


def _load(script: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"_bench_{script}", ROOT / "benchmarks" / script)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_visibility_of_a_plane_seen_by_a_sideways_camera():
    import torch

    bd = _load("heldout_breakdown.py")
    H, W, f, Z, b = 20, 40, 50.0, 5.0, 1.0
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]]).expand(2, 3, 3)
    poses = torch.eye(4).repeat(2, 1, 1)
    poses[1, 0, 3] = -b  # the source sits b to the right: a point moves f b / Z = 10 px left
    depths = torch.full((2, H, W), Z)
    (seen,) = bd.seen_by_sources(depths, K, poses)
    u = torch.arange(W).expand(H, W)
    assert torch.equal(seen, u - 10 >= 0)
    # A 5% deeper point moves 10 - 10 / 1.05 px along the baseline.
    tol = bd.pixel_tolerance(depths[0], K, poses, seen[None])
    assert torch.allclose(tol[seen], torch.tensor(10 - 10 / 1.05, dtype=torch.float64))
    assert (tol[~seen] == 0).all()
    # A source that sees a nearer surface everywhere sees none of the reference's.
    depths[1] = 2.0
    assert not bd.seen_by_sources(depths, K, poses).any()


def test_depth_edges_mark_a_step_within_the_radius():
    import torch

    bd = _load("heldout_breakdown.py")
    depth = torch.ones(8, 16)
    depth[:, 8:] = 1.2
    cols = bd.depth_edges(depth, jump=0.05, radius=2).any(dim=0).nonzero().flatten()
    assert cols.tolist() == [6, 7, 8, 9]
    assert not bd.depth_edges(depth, jump=0.5).any()  # log(1.2) = 0.18 < 0.5


def test_heldout_breakdown_groups_cover_every_pixel():
    out = _run("heldout_breakdown.py", "--scenes", "1", "--size", "64", "80")
    groups = out["groups"]
    assert abs(sum(g["fraction"] for g in groups.values()) - 1) < 1e-3
    assert 0 <= out["delta_1.05"] <= 1 and 0.5 < out["ceiling_quarter_res"] <= 1
    total = sum(g["fraction"] * g["delta_1.05"] for g in groups.values())
    assert abs(total - out["delta_1.05"]) < 2e-3
    bins = out["interior_by_tolerance_px"].values()
    assert (
        abs(sum(b["fraction"] for b in bins) - 1) < 1e-3 and out["interior_tolerance_px_median"] > 0
    )
    # The refined output, by the same groups: they add up to its own score.
    refined = out["refined"]
    total = sum(groups[g]["fraction"] * r["delta_1.05"] for g, r in refined["groups"].items())
    assert abs(total - refined["delta_1.05"]) < 2e-3


def test_heldout_breakdown_stage_errors_add_up_to_the_interior_score():
    out = _run("heldout_breakdown.py", "--scenes", "1", "--size", "64", "80")
    interior = out["groups"]["interior"]["delta_1.05"]
    for stage in ("init_1/16", "coarse_1/4"):
        bins = out["interior_by_stage_error"][stage].values()
        assert abs(sum(b["fraction"] for b in bins) - 1) < 1e-3
        assert abs(sum(b["fraction"] * b["delta_1.05"] for b in bins) - interior) < 2e-3


def test_fusion_grid_scores_every_setting_and_stricter_keeps_fewer_points():
    out = _run("fusion_grid.py", "--scenes", "1", "--refine", "none")
    rows = {(r["min_consistent"], r["max_rel_depth"], r["max_reproj_px"]): r for r in out["rows"]}
    assert len(rows) == 18 and out["scenes"] == 1
    for (n, rel, px), r in rows.items():
        assert 0 <= r["precision"] <= 1 and 0 <= r["recall"] <= 1 and r["points"] >= 0
        if n > 1:  # one more agreeing source can only remove points
            assert r["points"] <= rows[(n - 1, rel, px)]["points"]
        if px > 1:  # a looser round trip can only add them
            assert r["points"] >= rows[(n, rel, 1.0)]["points"]


def test_weak_source_benchmark_shows_a_source_beside_the_reference_hurting():
    out = _run("weak_source.py", "--scenes", "1", "--ratios", "0.001", "0.1")
    rows = out["abs_rel"]
    assert set(rows) == {"as rendered", "0.001", "0.1"}
    # The rendered scene's sources are kept in full, so "without" is the same in every row.
    assert len({r["without"] for r in rows.values()}) == 1
    # A source a thousandth of the baseline away ruins the depth; at a tenth it does not.
    assert rows["0.001"]["network"] > 2 * rows["0.001"]["without"]
    assert rows["0.1"]["network"] < 1.1 * rows["0.1"]["without"]


def test_train_lineage_rebuilds_every_recorded_stage(tmp_path):
    """Each stage's command builds the TrainConfig the bundled weights record for it."""
    import dataclasses

    from gdmvs.cli import _train_config, build_parser
    from gdmvs.train import TrainConfig
    from gdmvs.weights import bundled_weights_path, read_metadata

    out = _run("train_lineage.py")
    stages = out["stages"]
    assert list(stages) == ["small", "real1", "real2", "real3", "real4", "real5"]
    assert stages["small"]["max_steps"] == 1600 and stages["real5"]["max_steps"] == 1250
    assert stages["real4"]["max_steps"] is None
    # Each stage starts from the previous one, or from a file that git history holds.
    assert stages["real1"]["init"] == "runs/init-bundled.safetensors"
    assert stages["real3"]["init"] == "runs/real2/final.safetensors"
    assert stages["real5"]["init"] == "runs/init-ship3.safetensors"
    defaults = dataclasses.asdict(TrainConfig())
    recorded = read_metadata(bundled_weights_path())["provenance"]["stages"]
    checked = 0
    for rec in recorded:
        if "train_config" not in rec:
            continue
        args = stages[Path(rec["stage"]).name]["command"]
        cfg = dataclasses.asdict(
            _train_config(build_parser().parse_args(args[args.index("gdmvs") + 1 :]))
        )
        cfg = json.loads(json.dumps(cfg))  # tuples as the record's lists
        want = rec["train_config"]
        for key, value in cfg.items():
            if key == "init_weights":
                continue
            # A setting added after the stage ran must default to what the code then did.
            expected = want.get(key, json.loads(json.dumps(defaults[key])))
            assert value == expected, (rec["stage"], key)
        checked += 1
    assert checked == 5
    # Printing a stage writes its starting weights from git and adds --max-steps.
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "train_lineage.py"), "real5"],
        capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path,
    )  # fmt: skip
    if (ROOT / ".git").exists():
        assert run.returncode == 0, run.stderr[-3000:]
        cmd = json.loads(run.stdout)["command"]
        assert cmd[-2:] == ["--max-steps", "1250"] and "--resume" not in cmd
        from gdmvs.weights import load_model

        assert load_model(tmp_path / "runs" / "init-ship3.safetensors").config.init == "search"
        # A stage stopped part-way resumes from its checkpoint.
        (tmp_path / "runs" / "real5").mkdir()
        (tmp_path / "runs" / "real5" / "checkpoint.safetensors").touch()
        again = subprocess.run(run.args, capture_output=True, text=True, env=env, cwd=tmp_path)
        assert json.loads(again.stdout)["command"][-1] == "--resume"


def test_training_ablation_changes_one_setting_per_row():
    abl = _load("ablate_training.py")
    base = abl.row_flags({})
    assert "--init-weights" not in base and "--steps-per-epoch" not in base  # set per run
    assert abl.ROWS["base"][1] == {}
    for name, (_, changes) in abl.ROWS.items():
        if name == "base":
            continue
        assert changes, name
        # One setting: a flag, or the two flags of the training resolution.
        assert len(changes) == 1 or set(changes) == {"--height", "--width"}, name
        assert abl.row_flags(changes) != base, name
        for flag, value in changes.items():
            assert flag in abl.BASE, (name, flag)
            assert value != abl.BASE[flag], (name, flag)
    # A removed flag is gone from the command, a changed one replaced in place.
    assert "--photo-textures" not in abl.row_flags(abl.ROWS["textures"][1])
    flags = abl.row_flags(abl.ROWS["init"][1])
    assert flags[flags.index("--init") + 1] == "midpoint" and flags.count("--init") == 1


def test_real_breakdown_groups_partition_the_known_pixels_and_score_the_truth_clean():
    pytest.importorskip("skimage")
    pytest.importorskip("scipy")
    real_breakdown = _load("real_breakdown.py")
    pair = real_breakdown.eval_real.load_pair()
    masks = real_breakdown.groups(pair)
    count = sum(m.astype(int) for m in masks.values())
    assert (count == (pair.depth > 0)).all()  # every known pixel in exactly one group
    # The left strip is outside the right image by the disparity itself.
    assert masks["outside"][:, :5].sum() > 0.9 * (pair.depth[:, :5] > 0).sum()
    truth = np.where(pair.depth > 0, pair.depth, 1.0)
    rows = real_breakdown.breakdown(truth, pair, masks)
    assert all(r["bad2"] == 0 for r in rows.values())
    assert sum(r["share"] for r in rows.values()) == pytest.approx(1, abs=1e-3)
    # Depth 10% too far: the disparity shrinks by ~9% plus the offset, most pixels off by 2 px.
    assert real_breakdown.breakdown(1.1 * truth, pair, masks)["rest"]["bad2"] > 0.5


def test_bench_fill_times_each_case():
    out = _run("bench_fill.py", "--size", "40x64", "--rows", "0", "1", "40", "--repeats", "1")
    assert out["benchmark"] == "fill" and out["size"] == "40x64"
    assert set(out["seconds_by_kept_rows"]) == {"0", "1", "40"}
    assert all(t >= 0 for t in out["seconds_by_kept_rows"].values())


def test_speckle_fill_finds_the_nearest_kept_pixel_and_continues_its_plane():
    import torch

    from gdmvs import geometry as G
    from gdmvs.patchmatch import PatchMatchResult

    sf = _load("speckle_fill.py")
    gen = torch.Generator().manual_seed(0)
    keep = torch.rand(7, 9, generator=gen) < 0.4
    for dim in (0, 1):
        for backwards in (False, True):
            got = sf.nearest_kept(keep, dim, backwards)
            for v in range(7):
                for u in range(9):
                    line = keep[v] if dim == 1 else keep[:, u]
                    at = u if dim == 1 else v
                    idx = range(at, len(line)) if backwards else range(at, -1, -1)
                    expect = next((i for i in idx if line[i]), -1)  # brute force
                    assert int(got[v, u]) == expect
    # A slanted plane, kept everywhere but a hole: every direction continues it exactly.
    H, W, f = 12, 16, 20.0
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    rays = G.unproject(G.pixel_grid(H, W, torch.float32), torch.ones(H * W), K).reshape(H, W, 3)
    n = torch.nn.functional.normalize(torch.tensor([0.3, -0.2, -1.0]), dim=0)
    depth = 4.0 / -(rays @ n)  # the plane n . X = 4, in z-depth
    hole = torch.zeros(H, W, dtype=torch.bool)
    hole[4:7, 5:9] = True
    res = PatchMatchResult(
        depth=torch.where(hole, 99.0, depth), normals=n.expand(H, W, 3), cost=torch.zeros(H, W),
        matched=~hole, hidden=torch.zeros_like(hole), speckle=hole,
    )  # fmt: skip
    planes = sf.direction_planes(res, K)
    assert planes.isfinite().all()  # every pixel has a kept one in each direction
    assert torch.allclose(planes[:, hole], depth[hole].expand(4, -1), rtol=1e-5)
    # A hole in the top-left corner: nothing kept above (dim 0 forwards) or left of it.
    corner = torch.zeros_like(hole)
    corner[:3, :2] = True
    planes = sf.direction_planes(res._replace(speckle=corner), K)
    assert planes[0][corner].isnan().all() and planes[2][corner].isnan().all()
    assert torch.allclose(planes[[1, 3]][:, corner], depth[corner].expand(2, -1), rtol=1e-5)
    ref = depth * 1.1
    candidates = torch.stack([depth, depth * 1.2, depth * 0.5])
    assert torch.equal(sf.closest(ref, candidates), depth * 1.2)


def test_patchmatch_ablation_rows_each_change_a_default():
    from gdmvs.patchmatch import PatchMatchConfig

    abl = _load("ablate_patchmatch.py")
    default = PatchMatchConfig()
    unchanged = {"network", "default", "geometric"}  # the seed, the defaults, the defaults + pass 2
    for name, changes in abl.ROWS.items():
        PatchMatchConfig(**changes)  # every row is a valid configuration
        assert bool(changes) != (name in unchanged), name
        if changes:  # a row whose settings are all today's defaults measures nothing
            assert any(getattr(default, k) != v for k, v in changes.items()), name
