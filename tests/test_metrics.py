"""Tests for gdmvs.metrics against hand-computed values and brute-force oracles."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from gdmvs.errors import InputError, InputTypeError
from gdmvs.metrics import (
    DEPTH_METRIC_KEYS,
    depth_metrics,
    epipolar_epe,
    pointcloud_metrics,
    voxel_downsample,
)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# --------------------------------------------------------------------------- #
# depth_metrics
# --------------------------------------------------------------------------- #


def test_depth_metrics_biased_prediction():
    gt = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 0.0]])
    m = depth_metrics(gt * 1.1, gt)
    assert tuple(m) == DEPTH_METRIC_KEYS
    g = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert m["abs_rel"] == pytest.approx(0.1, abs=1e-12)
    assert m["sq_rel"] == pytest.approx(0.01 * g.mean(), abs=1e-12)
    assert m["rmse"] == pytest.approx(0.1 * np.sqrt((g**2).mean()), abs=1e-12)
    assert m["mae"] == pytest.approx(0.1 * g.mean(), abs=1e-12)
    assert m["delta_1.05"] == 0.0
    assert m["delta_1.25"] == m["delta_1.25^2"] == m["delta_1.25^3"] == 1.0
    assert all(isinstance(v, float) for v in m.values())


def test_depth_metrics_hand_computed_mixed():
    pred = torch.tensor([1.02, 2.6, 0.0, 8.0, 7.0])
    gt = torch.tensor([1.0, 2.0, 3.0, 4.0, 0.0])  # the last pixel is invalid
    m = depth_metrics(pred, gt)
    err = np.array([0.02, 0.6, -3.0, 4.0])
    g = np.array([1.0, 2.0, 3.0, 4.0])
    assert m["abs_rel"] == pytest.approx(np.mean(np.abs(err) / g), rel=1e-6)
    assert m["sq_rel"] == pytest.approx(np.mean(err**2 / g), rel=1e-6)
    assert m["rmse"] == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-6)
    assert m["mae"] == pytest.approx(np.mean(np.abs(err)), rel=1e-6)
    # ratios: 1.02, 1.3, miss (pred 0), 2.0
    assert m["delta_1.05"] == 0.25
    assert m["delta_1.25"] == 0.25
    assert m["delta_1.25^2"] == 0.5  # 1.3 < 1.5625
    assert m["delta_1.25^3"] == 0.5  # 2.0 >= 1.953125


def test_depth_metrics_mask_and_invalid_never_nan():
    gt = np.array([1.0, 2.0, np.nan, np.inf, -1.0, 2.0])
    pred = np.array([1.0, -5.0, np.nan, 3.0, 1.0, 2.2])
    m = depth_metrics(pred, gt)
    assert all(np.isfinite(v) for v in m.values())
    assert m["delta_1.25"] == pytest.approx(2 / 3)  # the negative prediction is a miss
    masked = depth_metrics(pred, gt, mask=np.array([1, 0, 1, 1, 1, 0], bool))
    assert masked["abs_rel"] == 0.0 and masked["delta_1.05"] == 1.0
    # torch and numpy agree, float32 inputs are evaluated in float64
    t = depth_metrics(
        torch.tensor(pred, dtype=torch.float32), torch.tensor(gt, dtype=torch.float32)
    )
    assert t["delta_1.25"] == m["delta_1.25"]


def test_depth_metrics_errors():
    gt = np.ones((2, 2))
    with pytest.raises(InputError, match="pred"):
        depth_metrics(np.ones(3), gt)
    with pytest.raises(InputError, match="gt"):
        depth_metrics(gt, np.zeros((2, 2)))
    with pytest.raises(InputError, match="NaN"):
        depth_metrics(np.full((2, 2), np.nan), gt)
    with pytest.raises(InputError, match="mask"):
        depth_metrics(gt, gt, mask=np.ones(4, bool))
    with pytest.raises(InputTypeError, match="pred"):
        depth_metrics([[1.0]], gt)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- #
# epipolar_epe
# --------------------------------------------------------------------------- #


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    A = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * A + (1 - np.cos(angle)) * A @ A


@pytest.fixture(scope="module")
def rig():
    rng = np.random.default_rng(0)
    K_ref = np.array([[50.0, 0.0, 3.5], [0.0, 52.0, 2.5], [0.0, 0.0, 1.0]])
    K_src = np.array([[45.0, 0.5, 4.0], [0.0, 47.0, 3.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = rotation(np.array([0.2, 1.0, 0.1]), 0.15)
    T[:3, 3] = [-0.3, 0.05, 0.02]
    gt = rng.uniform(2.0, 4.0, (6, 8))
    gt[0, 0] = 0.0
    pred = gt * rng.uniform(0.8, 1.2, gt.shape)
    pred[1, 1] = 0.0
    return K_ref, K_src, T, gt, pred


def brute_force_epe(pred, gt, K_ref, K_src, T, mask=None):
    errs = []
    for v in range(gt.shape[0]):
        for u in range(gt.shape[1]):
            if gt[v, u] <= 0 or pred[v, u] <= 0 or (mask is not None and not mask[v, u]):
                continue
            ray = np.linalg.solve(K_ref, [u, v, 1.0])
            uvs = []
            for d in (pred[v, u], gt[v, u]):
                X = T[:3, :3] @ (ray * d) + T[:3, 3]
                x = K_src @ X
                uvs.append(x[:2] / x[2])
            errs.append(np.linalg.norm(uvs[0] - uvs[1]))
    return float(np.mean(errs))


def test_epipolar_epe_zero_for_exact_depth(rig):
    K_ref, K_src, T, gt, _ = rig
    assert epipolar_epe(gt, gt, K_ref, K_src, T) == pytest.approx(0.0, abs=1e-9)


def test_epipolar_epe_matches_brute_force(rig):
    K_ref, K_src, T, gt, pred = rig
    want = brute_force_epe(pred, gt, K_ref, K_src, T)
    assert want > 0.1
    assert epipolar_epe(pred, gt, K_ref, K_src, T) == pytest.approx(want, rel=1e-9)
    got32 = epipolar_epe(
        torch.tensor(pred, dtype=torch.float32),
        torch.tensor(gt, dtype=torch.float32),
        K_ref,
        K_src,
        T,
    )
    assert got32 == pytest.approx(want, rel=1e-4)
    mask = np.zeros(gt.shape, bool)
    mask[:, :4] = True
    want_m = brute_force_epe(pred, gt, K_ref, K_src, T, mask)
    assert epipolar_epe(pred, gt, K_ref, K_src, T, mask=mask) == pytest.approx(want_m, rel=1e-9)


def test_epipolar_epe_batched_pools_pixels(rig):
    K_ref, K_src, T, gt, pred = rig
    both = np.stack([pred, gt * 1.01])
    gts = np.stack([gt, gt])
    got = epipolar_epe(both, gts, K_ref, K_src, np.stack([T, T]))
    e0 = brute_force_epe(pred, gt, K_ref, K_src, T)
    e1 = brute_force_epe(gt * 1.01, gt, K_ref, K_src, T)
    n0, n1 = int(((pred > 0) & (gt > 0)).sum()), int((gt > 0).sum())
    assert got == pytest.approx((e0 * n0 + e1 * n1) / (n0 + n1), rel=1e-9)


def test_epipolar_epe_invalid_and_errors(rig):
    K_ref, K_src, T, gt, pred = rig
    with pytest.raises(InputError, match="valid pixel"):
        epipolar_epe(np.zeros_like(gt), gt, K_ref, K_src, T)
    with pytest.raises(InputError, match="depth_gt"):
        epipolar_epe(pred, gt[:3], K_ref, K_src, T)
    with pytest.raises(InputError, match="src_T_ref"):
        epipolar_epe(pred, gt, K_ref, K_src, T[:3])
    bad = T.copy()
    bad[0, 3] = np.nan
    with pytest.raises(InputError, match="finite"):
        epipolar_epe(pred, gt, K_ref, K_src, bad)


def test_epipolar_epe_excludes_points_behind_source():
    K = np.array([[10.0, 0, 1], [0, 10.0, 1], [0, 0, 1]])
    T = np.eye(4)
    T[2, 3] = -3.0  # the source sits 3 units in front of the reference, same direction
    gt = np.array([[2.0, 4.0], [4.0, 4.0]])  # the first point is behind the source
    pred = gt * 1.25
    got = epipolar_epe(pred, gt, K, K, T)
    assert np.isfinite(got)
    want = []
    for v in range(2):
        for u in range(2):
            if (v, u) == (0, 0):
                continue
            ray = np.linalg.solve(K, [u, v, 1.0])
            p = [K @ (ray * d + T[:3, 3]) for d in (pred[v, u], gt[v, u])]
            want.append(np.linalg.norm(p[0][:2] / p[0][2] - p[1][:2] / p[1][2]))
    assert got == pytest.approx(np.mean(want), rel=1e-9)


# --------------------------------------------------------------------------- #
# point clouds
# --------------------------------------------------------------------------- #


def plane_grid(n: int = 21, spacing: float = 0.1) -> np.ndarray:
    g = np.arange(n) * spacing
    x, y = np.meshgrid(g, g)
    return np.stack([x, y, np.zeros_like(x)], -1).reshape(-1, 3)


def test_pointcloud_identical_and_shifted():
    gt = plane_grid()
    m = pointcloud_metrics(gt, gt, downsample=None, threshold=0.05)
    assert m == {
        "accuracy": 0.0,
        "completeness": 0.0,
        "overall": 0.0,
        "precision": 1.0,
        "recall": 1.0,
        "fscore": 1.0,
    }
    shifted = pointcloud_metrics(gt + np.array([0.0, 0.0, 0.5]), gt, downsample=None, threshold=0.3)
    assert shifted["accuracy"] == pytest.approx(0.5, abs=1e-12)
    assert shifted["completeness"] == pytest.approx(0.5, abs=1e-12)
    assert shifted["overall"] == pytest.approx(0.5, abs=1e-12)
    assert shifted["fscore"] == 0.0
    # With thinning the kept points are still exactly 0.5 away.
    thinned = pointcloud_metrics(gt + np.array([0.0, 0.0, 0.5]), gt, downsample=0.2)
    assert thinned["accuracy"] == pytest.approx(0.5, abs=1e-12)
    assert thinned["completeness"] > 0.5


def test_pointcloud_max_dist_cap_and_discard():
    gt = plane_grid()
    far = gt + np.array([0.0, 0.0, 30.0])
    assert pointcloud_metrics(far, gt, downsample=None)["accuracy"] == 20.0
    assert pointcloud_metrics(far, gt, downsample=None, max_dist=5.0)["completeness"] == 5.0
    # Half the prediction is 0.5 off, half 30 off: cap gives (0.5 + 20) / 2, discard 0.5.
    half = gt.copy()
    half[:, 2] = np.where(np.arange(len(gt)) % 2 == 0, 0.5, 30.0)
    capped = pointcloud_metrics(half, gt, downsample=None)
    n_near = int((half[:, 2] == 0.5).sum())
    assert capped["accuracy"] == pytest.approx((0.5 * n_near + 20.0 * (len(gt) - n_near)) / len(gt))
    dropped = pointcloud_metrics(half, gt, downsample=None, outliers="discard")
    assert dropped["accuracy"] == pytest.approx(0.5)
    assert pointcloud_metrics(far, gt, downsample=None, outliers="discard")["accuracy"] == 20.0


def test_pointcloud_completeness_grows_when_half_removed():
    gt = plane_grid()
    half = gt[gt[:, 0] < 1.0 - 1e-9]
    full = pointcloud_metrics(gt, gt, downsample=None, threshold=0.05)
    m = pointcloud_metrics(half, gt, downsample=None, threshold=0.05)
    assert m["accuracy"] == 0.0 and full["completeness"] == 0.0
    assert m["completeness"] > 0.2
    # Brute force: the removed columns x = 1.0 .. 2.0 are 0.1 .. 1.1 from the kept edge x = 0.9.
    x = np.round(gt[:, 0], 6)
    want = np.where(x >= 1.0, x - 0.9, 0.0).mean()
    assert m["completeness"] == pytest.approx(want, rel=1e-9)
    assert m["precision"] == 1.0 and m["recall"] == pytest.approx(len(half) / len(gt))
    assert m["fscore"] == pytest.approx(2 * m["recall"] / (1 + m["recall"]))


def test_pointcloud_masks():
    gt = plane_grid()
    outliers = np.array([[5.0, 5.0, 5.0], [-3.0, 0.0, 2.0]])
    pred = np.concatenate([gt, outliers])
    assert pointcloud_metrics(pred, gt, downsample=None)["accuracy"] > 0
    keep = np.r_[np.ones(len(gt), bool), np.zeros(2, bool)]
    assert pointcloud_metrics(pred, gt, downsample=None, obs_mask=keep)["accuracy"] == 0.0
    in_box = pointcloud_metrics(pred, gt, downsample=0.05, obs_mask=lambda p: np.abs(p[:, 2]) < 1.0)
    assert in_box["accuracy"] == 0.0
    # gt_mask: completeness only over the ground-truth points it keeps.
    left = pred[pred[:, 0] < 1.0 - 1e-9]
    m = pointcloud_metrics(left, gt, downsample=None, gt_mask=gt[:, 0] < 0.5)
    assert m["completeness"] == 0.0
    with pytest.raises(InputError, match="obs_mask"):
        pointcloud_metrics(pred, gt, obs_mask=np.zeros(len(pred), bool))
    with pytest.raises(InputError, match="obs_mask"):
        pointcloud_metrics(pred, gt, obs_mask=np.ones(3, bool))
    with pytest.raises(InputError, match="gt_mask"):
        pointcloud_metrics(pred, gt, gt_mask=lambda p: np.ones(2, bool))


def test_pointcloud_errors():
    gt = plane_grid(3)
    with pytest.raises(InputError, match="pred_xyz"):
        pointcloud_metrics(np.zeros((4, 2)), gt)
    with pytest.raises(InputError, match="pred_xyz"):
        pointcloud_metrics(np.zeros((0, 3)), gt)
    with pytest.raises(InputError, match="gt_xyz"):
        pointcloud_metrics(gt, np.full((2, 3), np.nan))
    with pytest.raises(InputError, match="max_dist"):
        pointcloud_metrics(gt, gt, max_dist=0)
    with pytest.raises(InputError, match="downsample"):
        pointcloud_metrics(gt, gt, downsample=-1.0)
    with pytest.raises(InputError, match="outliers"):
        pointcloud_metrics(gt, gt, outliers="clip")  # type: ignore[arg-type]


def test_pointcloud_missing_scipy(monkeypatch):
    monkeypatch.setitem(sys.modules, "scipy.spatial", None)
    with pytest.raises(ImportError, match=r"gdmvs\[eval\]"):
        pointcloud_metrics(plane_grid(3), plane_grid(3))


def test_pointcloud_accepts_torch():
    gt = plane_grid(5)
    m = pointcloud_metrics(
        torch.tensor(gt + np.array([0.0, 0.0, 0.25]), dtype=torch.float32), torch.tensor(gt)
    )
    assert m["accuracy"] == pytest.approx(0.25, rel=1e-6)


def test_voxel_downsample():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 1, (2000, 3))
    idx = voxel_downsample(pts, 0.25)
    assert idx.dtype == np.int64 and np.all(np.diff(idx) > 0)
    assert len(idx) == 64  # 4 x 4 x 4 voxels, all occupied
    cells = np.floor((pts[idx] - pts.min(0)) / 0.25)
    assert len(np.unique(cells, axis=0)) == len(idx)
    # Deterministic and first-in-order: the first point always survives.
    assert np.array_equal(idx, voxel_downsample(pts, 0.25)) and idx[0] == 0
    # Every point has a kept point in its voxel, within a voxel diagonal.
    from scipy.spatial import cKDTree

    d, _ = cKDTree(pts[idx]).query(pts)
    assert d.max() <= 0.25 * np.sqrt(3)
    # A grid with spacing 0.1 thinned at 0.2 keeps every other point per axis.
    assert len(voxel_downsample(plane_grid(20), 0.2)) == 100
    assert len(voxel_downsample(np.zeros((0, 3)), 0.1)) == 0
    with pytest.raises(InputError, match="voxel_size"):
        voxel_downsample(pts, 0.0)
