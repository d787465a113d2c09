"""Guards on the bundled weights' quality, and the real-image benchmark itself.

The thresholds sit a little under what the shipped weights reach (the
figures are in docs/weights.md), so a change that makes them worse fails.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from gdmvs import DepthPredictor
from gdmvs.data.synthetic import heldout_scenes

ROOT = Path(__file__).resolve().parents[1]

# What the bundled weights reach (docs/weights.md, docs/design.md), and the guards a little under.
# The first 5 held-out scenes (256x320, 5 views), over all their reference pixels
# (benchmarks/eval_heldout.py --scenes 5): network AbsRel 0.0789, delta < 1.05 0.607;
# refined 0.0738, 0.7305.
HELDOUT_SCENES = 5
HELDOUT_NETWORK = {"abs_rel": 0.085, "delta_1.05": 0.58}
HELDOUT_REFINED = {"abs_rel": 0.08, "delta_1.05": 0.70}
REAL_ABS_REL = 0.075  # Middlebury Motorcycle at 640 px wide, network: 0.0656
# refined: AbsRel 0.0344, bad-2 15.2%, delta < 1.01 0.728
REAL_REFINED = {"abs_rel": 0.045, "bad2_pct": 18.0, "delta_1.01": 0.70}


def _pooled(ratios: list[torch.Tensor]) -> dict[str, float]:
    """AbsRel and delta < 1.05 over every pixel of every scene, as eval_heldout.py pools them."""
    r = torch.cat([x.flatten() for x in ratios])
    return {
        "abs_rel": float((r - 1).abs().mean()),
        "delta_1.05": float((torch.maximum(r, 1 / r) < 1.05).float().mean()),
    }


@pytest.mark.slow
def test_bundled_weights_on_the_first_held_out_scenes():
    predict = DepthPredictor()
    network, refined = [], []
    for s in heldout_scenes(HELDOUT_SCENES, 256, 320, 5):
        res = predict(s.images[0], s.images[1:], s.K, s.poses, refine=None)
        network.append(res.depth / s.depths[0])
        res = predict(s.images[0], s.images[1:], s.K, s.poses)
        refined.append(res.depth / s.depths[0])
    net, ref = _pooled(network), _pooled(refined)
    assert net["abs_rel"] < HELDOUT_NETWORK["abs_rel"], net
    assert net["delta_1.05"] > HELDOUT_NETWORK["delta_1.05"], net
    assert ref["abs_rel"] < HELDOUT_REFINED["abs_rel"], ref
    assert ref["delta_1.05"] > HELDOUT_REFINED["delta_1.05"], ref


@pytest.mark.slow
def test_real_pair_benchmark_and_the_bundled_weights_on_it(tmp_path):
    pytest.importorskip("skimage")
    pytest.importorskip("cv2")
    figure = tmp_path / "real.png"
    run = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "eval_real.py"), "--figure", str(figure)],
        capture_output=True,
        text=True,
        timeout=600,
        env={"OMP_NUM_THREADS": "1", "PATH": "", "HOME": str(tmp_path)},
    )
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    rows = out["models"]
    sgbm = rows.pop("opencv_sgbm")
    (refined,) = (v for k, v in rows.items() if k.endswith("+patchmatch"))
    (ours,) = (v for k, v in rows.items() if not k.endswith("+patchmatch"))
    # The calibration and the metrics are right: SGBM, a well-known baseline, is good here.
    assert sgbm["abs_rel"] < 0.05 and sgbm["delta_1.05"] > 0.85 and sgbm["bad2_pct"] < 20
    for row in (ours, refined, sgbm):
        assert set(row) >= {"abs_rel", "delta_1.05", "epe_px", "bad2_pct"}
        assert all(np.isfinite(v) for v in row.values())
    assert ours["abs_rel"] < REAL_ABS_REL, ours
    assert refined["abs_rel"] < REAL_REFINED["abs_rel"], refined
    assert refined["bad2_pct"] < REAL_REFINED["bad2_pct"], refined
    assert refined["delta_1.01"] > REAL_REFINED["delta_1.01"], refined
    assert figure.stat().st_size > 10_000


def test_real_pair_ground_truth_depth_follows_the_calibration():
    pytest.importorskip("skimage")
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import eval_real
    finally:
        sys.path.pop(0)
    pair = eval_real.load_pair()
    valid = pair.depth > 0
    # Z = f B / (d + doffs), the Middlebury relation, and back.
    d = eval_real.F_PX * eval_real.BASELINE_MM / pair.depth[valid] - (eval_real.CX1 - eval_real.CX0)
    np.testing.assert_allclose(d, pair.disparity[valid], rtol=1e-5)
    # A perfect prediction scores perfectly; a 10% scaling scores AbsRel 0.1.
    truth = np.where(valid, pair.depth, 1.0)
    assert eval_real.scores(truth, pair)["abs_rel"] == 0.0
    assert eval_real.scores(1.1 * truth, pair)["abs_rel"] == pytest.approx(0.1, abs=1e-4)
    # The rig as gdmvs sees it: the match of a ground-truth point lies at its disparity.
    from gdmvs import geometry as G

    v, u = np.argwhere(valid)[1234]
    K0, K1 = torch.tensor(pair.K_left), torch.tensor(pair.K_right)
    P = torch.tensor(eval_real.poses())
    X = G.unproject(
        torch.tensor([[float(u), float(v)]], dtype=torch.float64),
        torch.tensor([pair.depth[v, u]]),
        K0,
    )
    uv = G.project(G.transform_points(G.relative_pose(P[0], P[1]), X), K1)
    assert float(uv[0, 0]) == pytest.approx(u - pair.disparity[v, u], abs=1e-3)
    assert float(uv[0, 1]) == pytest.approx(v, abs=1e-9)
