"""Depth-map and point-cloud metrics.

Depth metrics pool every valid pixel of the inputs (ground truth ``> 0``,
finite, and inside the optional mask); a prediction ``<= 0`` there is a miss
in the delta accuracies and its error counts in full in the others, never a
NaN. Point-cloud metrics follow the DTU protocol (accuracy, completeness,
overall) with ``scipy.spatial.cKDTree``; scipy is the optional extra
``gdmvs[eval]`` and is imported only where it is needed.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
import torch

from gdmvs.errors import InputError, InputTypeError, check_finite, check_shape

__all__ = [
    "DEPTH_METRIC_KEYS",
    "depth_metrics",
    "dtu_ground_plane",
    "dtu_observation_mask",
    "epipolar_epe",
    "pointcloud_metrics",
    "voxel_downsample",
]

ArrayLike = torch.Tensor | np.ndarray
"""A torch tensor or a numpy array."""

PointMask = np.ndarray | torch.Tensor | Callable[[np.ndarray], Any]
"""A bool array with one entry per point, or ``f(xyz (N, 3)) -> bool (N,)``."""

DEPTH_METRIC_KEYS = (
    "abs_rel",
    "sq_rel",
    "rmse",
    "mae",
    "delta_1.05",
    "delta_1.25",
    "delta_1.25^2",
    "delta_1.25^3",
)
"""The keys :func:`depth_metrics` returns, in order."""


def _to_numpy(x: object, arg: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return np.asarray(x.detach().cpu().numpy())
    if isinstance(x, np.ndarray):
        return x
    raise InputTypeError(arg, "a torch.Tensor or numpy.ndarray", x)


def _to_tensor(x: object, arg: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu()
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    raise InputTypeError(arg, "a torch.Tensor or numpy.ndarray", x)


def _require_scipy() -> Any:
    try:
        from scipy.spatial import cKDTree
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError('point-cloud metrics need scipy: pip install "gdmvs[eval]"') from err
    return cKDTree


# --------------------------------------------------------------------------- #
# depth metrics
# --------------------------------------------------------------------------- #


def depth_metrics(
    pred: ArrayLike, gt: ArrayLike, mask: ArrayLike | None = None
) -> dict[str, float]:
    """Standard depth-error metrics over the valid pixels.

    Valid pixels have a finite ``gt > 0`` and, when given, ``mask`` True;
    every metric pools all of them (a batch is one pool, not a mean of
    per-image means). With ``e = pred - gt``:

    - ``abs_rel`` mean ``|e| / gt``; ``sq_rel`` mean ``e**2 / gt``;
    - ``rmse`` ``sqrt(mean e**2)``; ``mae`` mean ``|e|``;
    - ``delta_t`` fraction with ``max(pred/gt, gt/pred) < t`` for
      ``t = 1.05, 1.25, 1.25**2, 1.25**3``; a ``pred <= 0`` is a miss.

    Args:
        pred: predicted depth, any shape ``(*)``.
        gt: ground-truth depth, the same shape; ``<= 0`` or non-finite is invalid.
        mask: optional bool mask, the same shape.

    Returns:
        A dict with the keys of :data:`DEPTH_METRIC_KEYS`, plain floats.

    Raises:
        InputError: on mismatched shapes, no valid pixel, or a non-finite
            prediction at a valid pixel.
        InputTypeError: when an argument is neither a tensor nor an array.

    Example:
        >>> gt = torch.tensor([[1.0, 2.0], [4.0, 0.0]])
        >>> m = depth_metrics(gt * 1.1, gt)
        >>> round(m["abs_rel"], 6), round(m["mae"], 6), m["delta_1.05"], m["delta_1.25"]
        (0.1, 0.233333, 0.0, 1.0)
        >>> depth_metrics(torch.zeros(2, 2), gt)["delta_1.25^3"]
        0.0
    """
    p = _to_numpy(pred, "pred").astype(np.float64, copy=False)
    g = _to_numpy(gt, "gt").astype(np.float64, copy=False)
    if p.shape != g.shape:
        raise InputError("pred", f"the shape of gt {g.shape}", str(p.shape))
    valid = np.isfinite(g) & (g > 0)
    if mask is not None:
        m = _to_numpy(mask, "mask")
        if m.shape != g.shape:
            raise InputError("mask", f"the shape of gt {g.shape}", str(m.shape))
        valid &= m.astype(bool)
    if not valid.any():
        raise InputError("gt", "at least one valid pixel (finite gt > 0, inside mask)", "none")
    p, g = p[valid], g[valid]
    if not np.isfinite(p).all():
        bad = int((~np.isfinite(p)).sum())
        raise InputError("pred", "finite values where gt is valid", f"NaN or Inf at {bad} pixels")
    err = p - g
    positive = p > 0
    # max(p/g, g/p) without dividing by a non-positive prediction: those are misses.
    ratio = np.full_like(g, np.inf)
    ratio[positive] = np.maximum(p[positive] / g[positive], g[positive] / p[positive])
    out = {
        "abs_rel": float(np.mean(np.abs(err) / g)),
        "sq_rel": float(np.mean(err**2 / g)),
        "rmse": float(np.sqrt(np.mean(err**2))),
        "mae": float(np.mean(np.abs(err))),
    }
    for key, t in (
        ("delta_1.05", 1.05),
        ("delta_1.25", 1.25),
        ("delta_1.25^2", 1.25**2),
        ("delta_1.25^3", 1.25**3),
    ):
        out[key] = float(np.mean(ratio < t))
    return out


def epipolar_epe(
    depth_pred: ArrayLike,
    depth_gt: ArrayLike,
    K_ref: ArrayLike,
    K_src: ArrayLike,
    src_T_ref: ArrayLike,
    mask: ArrayLike | None = None,
) -> float:
    """Mean end-point error, in source pixels, of the points the two depths give.

    Each reference pixel is back-projected with the predicted and with the
    ground-truth depth and both points are projected into the source view;
    the error is the distance between the two projections. Both lie on the
    pixel's epipolar line, so this is the error along it (the flow error of
    the paper's epipolar formulation).

    Valid pixels have finite depths ``> 0`` in both maps, both points in front
    of the source camera, and ``mask`` True where given. A leading batch
    dimension is optional and broadcasts over the cameras; the mean pools
    every valid pixel of the batch.

    Args:
        depth_pred: ``(H, W)`` or ``(B, H, W)`` predicted reference depth.
        depth_gt: the ground-truth depth, the same shape; ``<= 0`` is invalid.
        K_ref: ``(3, 3)`` or ``(B, 3, 3)`` reference intrinsics in pixels.
        K_src: ``(3, 3)`` or ``(B, 3, 3)`` source intrinsics in pixels.
        src_T_ref: ``(4, 4)`` or ``(B, 4, 4)`` rigid transform from the
            reference camera to the source camera.
        mask: optional bool mask, the shape of the depths.

    Returns:
        The mean end-point error in source pixels.

    Raises:
        InputError: on wrong shapes, non-finite cameras, or no valid pixel.
        InputTypeError: when an argument is neither a tensor nor an array.

    Example:
        >>> K = torch.tensor([[100.0, 0, 2], [0, 100.0, 2], [0, 0, 1]])
        >>> src_T_ref = torch.eye(4); src_T_ref[0, 3] = -0.1     # baseline 0.1
        >>> gt = torch.full((5, 5), 2.0)
        >>> epipolar_epe(gt, gt, K, K, src_T_ref)
        0.0
        >>> round(epipolar_epe(torch.full((5, 5), 2.5), gt, K, K, src_T_ref), 6)  # 10/2 - 10/2.5
        1.0
    """
    pred = _to_tensor(depth_pred, "depth_pred").to(torch.float64)
    gt = _to_tensor(depth_gt, "depth_gt").to(torch.float64)
    if pred.ndim not in (2, 3):
        raise InputError("depth_pred", "shape (H, W) or (B, H, W)", str(tuple(pred.shape)))
    if pred.shape != gt.shape:
        raise InputError(
            "depth_gt", f"the shape of depth_pred {tuple(pred.shape)}", str(tuple(gt.shape))
        )
    mats = []
    for arg, x, n in (("K_ref", K_ref, 3), ("K_src", K_src, 3), ("src_T_ref", src_T_ref, 4)):
        t = _to_tensor(x, arg).to(torch.float64)
        check_shape(t, arg, ("B", n, n) if t.ndim == 3 else (n, n))
        check_finite(t, arg)
        mats.append(t if t.ndim == 3 else t[None])
    Kr, Ks, T = mats
    d_p = pred if pred.ndim == 3 else pred[None]
    d_g = gt if gt.ndim == 3 else gt[None]
    sizes = {t.shape[0] for t in (d_p, Kr, Ks, T)} - {1}
    if len(sizes) > 1:
        raise InputError(
            "inputs", "one batch size B (or 1) shared by every batched argument", str(sorted(sizes))
        )
    b = max(sizes) if sizes else 1
    _, h, w = d_p.shape
    d_p, d_g = d_p.expand(b, h, w), d_g.expand(b, h, w)
    Kr, Ks, T = Kr.expand(b, 3, 3), Ks.expand(b, 3, 3), T.expand(b, 4, 4)

    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij"
    )
    pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(1, -1, 3)
    rays = pix @ torch.linalg.inv(Kr).transpose(-1, -2)  # (B, HW, 3), z = 1
    valid = torch.ones(b, h * w, dtype=torch.bool)
    uv = []
    for d in (d_p, d_g):
        flat = d.reshape(b, -1)
        ok = torch.isfinite(flat) & (flat > 0)
        flat = torch.where(ok, flat, torch.ones_like(flat))
        X = (rays * flat[..., None]) @ T[:, :3, :3].transpose(-1, -2) + T[:, None, :3, 3]
        proj = X @ Ks.transpose(-1, -2)
        z = proj[..., 2]
        ok = ok & (z > 0)
        z = torch.where(ok, z, torch.ones_like(z))
        uv.append(proj[..., :2] / z[..., None])
        valid &= ok
    if mask is not None:
        m = _to_tensor(mask, "mask").to(torch.bool)
        if m.shape != pred.shape:
            raise InputError(
                "mask", f"the shape of depth_pred {tuple(pred.shape)}", str(tuple(m.shape))
            )
        valid &= (m if m.ndim == 3 else m[None]).expand(b, h, w).reshape(b, -1)
    if not bool(valid.any()):
        raise InputError(
            "depth_gt", "at least one valid pixel (both depths > 0, in front of the source)", "none"
        )
    epe = (uv[0] - uv[1]).norm(dim=-1)
    return float(epe[valid].mean())


# --------------------------------------------------------------------------- #
# point-cloud metrics
# --------------------------------------------------------------------------- #


def _as_points(x: object, arg: str) -> np.ndarray:
    a = _to_numpy(x, arg)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(arg, "shape (N, 3)", str(a.shape))
    a = a.astype(np.float64, copy=False)
    if not np.isfinite(a).all():
        raise InputError(arg, "finite coordinates", "NaN or Inf")
    return a


def voxel_downsample(xyz: ArrayLike, voxel_size: float) -> np.ndarray:
    """Thin a point cloud to at most one point per cubic voxel, deterministically.

    The voxel grid is anchored at the cloud's minimum corner; in every
    occupied voxel the first point in input order is kept (points are
    selected, never averaged, so they stay on the surface).

    Args:
        xyz: ``(N, 3)`` points.
        voxel_size: the voxel edge in scene units, ``> 0``.

    Returns:
        ``(M,)`` int64 indices of the kept points, ascending.

    Raises:
        InputError: on a wrong shape, non-finite points or ``voxel_size <= 0``.

    Example:
        >>> xyz = np.array([[0.0, 0, 0], [0.05, 0, 0], [0.15, 0, 0], [0.3, 0.1, 0]])
        >>> voxel_downsample(xyz, 0.1)
        array([0, 2, 3])
    """
    pts = _as_points(xyz, "xyz")
    if isinstance(voxel_size, bool) or not (
        isinstance(voxel_size, (int, float, np.integer, np.floating))
        and np.isfinite(voxel_size)
        and voxel_size > 0
    ):
        raise InputError("voxel_size", "a finite number > 0", repr(voxel_size))
    if len(pts) == 0:
        return np.zeros(0, dtype=np.int64)
    cells = np.floor((pts - pts.min(axis=0)) / voxel_size).astype(np.int64)
    dims = cells.max(axis=0) + 1
    if float(np.prod(dims.astype(np.float64))) < 2.0**62:
        keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        _, first = np.unique(keys, return_index=True)
    else:  # a huge extent at a fine voxel: fall back to row-wise uniqueness
        _, first = np.unique(cells, axis=0, return_index=True)
    return np.sort(first).astype(np.int64)


def _point_mask(
    mask: PointMask | None, xyz: np.ndarray, index: np.ndarray, arg: str, n_orig: int
) -> np.ndarray:
    """Evaluate an optional per-point mask on ``xyz = orig[index]``."""
    if mask is None:
        return np.ones(len(xyz), dtype=bool)
    if callable(mask):
        out = np.asarray(mask(xyz))
        if out.shape != (len(xyz),):
            raise InputError(
                arg, f"a callable returning a bool array ({len(xyz)},)", str(out.shape)
            )
        return out.astype(bool)
    m = _to_numpy(mask, arg)
    if m.shape != (n_orig,):
        raise InputError(
            arg, f"a bool array ({n_orig},), one per point, or a callable", str(m.shape)
        )
    return np.asarray(m.astype(bool)[index])


def _mean_distance(d: np.ndarray, max_dist: float, outliers: str) -> float:
    if outliers == "cap":
        return float(np.minimum(d, max_dist).mean())
    kept = d[d < max_dist]
    # With every point an outlier the mean is undefined; report the worst value.
    return float(kept.mean()) if len(kept) else float(max_dist)


def dtu_observation_mask(path: str | os.PathLike[str]) -> Callable[[np.ndarray], np.ndarray]:
    """The DTU evaluation's observation mask (``ObsMask<scan>_10.mat``) as a point mask.

    The file holds a boolean voxel grid ``ObsMask``, its bounding box ``BB``
    (``2 x 3``, min and max corners) and voxel size ``Res``; a point counts
    for accuracy when it falls in an observed voxel, as in DTU's script.

    Args:
        path: the ``.mat`` file.

    Returns:
        ``f(xyz (N, 3)) -> bool (N,)``, for ``pointcloud_metrics(obs_mask=...)``.
    """
    from scipy.io import loadmat

    m = loadmat(os.fspath(path))
    grid = np.asarray(m["ObsMask"]).astype(bool)
    lo = np.asarray(m["BB"], np.float64).reshape(2, 3)[0]
    res = float(np.asarray(m["Res"]).reshape(-1)[0])

    def inside(xyz: np.ndarray) -> np.ndarray:
        idx = np.floor((np.asarray(xyz, np.float64) - lo) / res).astype(np.int64)
        ok = ((idx >= 0) & (idx < grid.shape)).all(axis=1)
        out = np.zeros(len(idx), bool)
        out[ok] = grid[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
        return out

    return inside


def dtu_ground_plane(path: str | os.PathLike[str]) -> Callable[[np.ndarray], np.ndarray]:
    """The DTU evaluation's ground plane (``Plane<scan>.mat``, ``P`` of 4) as a point mask.

    Ground-truth points count for completeness when ``[x, y, z, 1] . P > 0``
    (above the table), as in DTU's script.

    Args:
        path: the ``.mat`` file.

    Returns:
        ``f(xyz (N, 3)) -> bool (N,)``, for ``pointcloud_metrics(gt_mask=...)``.
    """
    from scipy.io import loadmat

    P = np.asarray(loadmat(os.fspath(path))["P"], np.float64).reshape(4)

    def above(xyz: np.ndarray) -> np.ndarray:
        x = np.asarray(xyz, np.float64)
        return np.asarray(x @ P[:3] + P[3] > 0)

    return above


def pointcloud_metrics(
    pred_xyz: ArrayLike,
    gt_xyz: ArrayLike,
    *,
    downsample: float | None = None,
    max_dist: float = 20.0,
    obs_mask: PointMask | None = None,
    gt_mask: PointMask | None = None,
    outliers: Literal["cap", "discard"] = "cap",
    threshold: float | None = None,
) -> dict[str, float]:
    """Accuracy, completeness and overall distance of a cloud against ground truth.

    As in the DTU protocol: the prediction is thinned (here on a voxel grid,
    :func:`voxel_downsample`, where DTU's script thins by radius in random
    order); accuracy is the mean distance from each prediction point inside
    ``obs_mask`` to its nearest ground-truth point; completeness is the mean
    distance from each ground-truth point inside ``gt_mask`` to its nearest
    prediction point (every thinned prediction point counts, as in DTU);
    overall is their mean. Distances beyond ``max_dist`` are capped at it
    (``outliers="cap"``) or, as the official DTU evaluation does, dropped
    from the mean (``outliers="discard"``; a mean with nothing left is
    ``max_dist``).

    Args:
        pred_xyz: ``(N, 3)`` predicted points.
        gt_xyz: ``(M, 3)`` ground-truth points.
        downsample: voxel edge for thinning the prediction, in scene units
            (DTU: 0.2 mm); ``None`` (the default, as ``gdmvs eval``'s) keeps
            every point.
        max_dist: distance cap (or outlier limit), scene units (DTU: 20 mm).
        obs_mask: which prediction points count for accuracy: a bool array,
            one per point of ``pred_xyz`` (before thinning), or a callable
            ``f(xyz (K, 3)) -> bool (K,)`` applied after thinning.
        gt_mask: which ground-truth points count for completeness, likewise
            (DTU: the points above the ground plane).
        outliers: ``"cap"`` or ``"discard"``, see above.
        threshold: when given, also report ``precision`` (fraction of counted
            prediction points within ``threshold`` of the ground truth),
            ``recall`` (likewise for ground-truth points) and their F-score.

    Returns:
        A dict with ``accuracy``, ``completeness``, ``overall`` and, with a
        threshold, ``precision``, ``recall``, ``fscore``, all plain floats.

    Raises:
        InputError: on wrong shapes, non-finite points, bad parameters, or no
            point left after thinning and masking.
        ImportError: when scipy is missing (``pip install "gdmvs[eval]"``).

    Example:
        >>> gt = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), [0.0]), -1).reshape(-1, 3)
        >>> m = pointcloud_metrics(gt + [0, 0, 0.5], gt, downsample=None, threshold=1.0)
        >>> m["accuracy"], m["completeness"], m["overall"], m["fscore"]
        (0.5, 0.5, 0.5, 1.0)
        >>> pointcloud_metrics(gt + [0, 0, 30], gt, downsample=None)["accuracy"]  # capped
        20.0
    """
    cKDTree = _require_scipy()
    pred = _as_points(pred_xyz, "pred_xyz")
    gt = _as_points(gt_xyz, "gt_xyz")
    for arg, value in (
        ("max_dist", max_dist),
        ("downsample", downsample),
        ("threshold", threshold),
    ):
        if value is None and arg != "max_dist":
            continue
        if isinstance(value, bool) or not (
            isinstance(value, (int, float, np.integer, np.floating))
            and np.isfinite(value)
            and value > 0
        ):
            raise InputError(
                arg, "a finite number > 0" + ("" if arg == "max_dist" else " or None"), repr(value)
            )
    if outliers not in ("cap", "discard"):
        raise InputError("outliers", '"cap" or "discard"', repr(outliers))
    if len(pred) == 0 or len(gt) == 0:
        raise InputError("pred_xyz" if len(pred) == 0 else "gt_xyz", "at least one point", "none")

    index = (
        np.arange(len(pred), dtype=np.int64)
        if downsample is None
        else voxel_downsample(pred, float(downsample))
    )
    pred_down = pred[index]
    pred_in = pred_down[_point_mask(obs_mask, pred_down, index, "obs_mask", len(pred))]
    gt_in = gt[_point_mask(gt_mask, gt, np.arange(len(gt)), "gt_mask", len(gt))]
    if len(pred_in) == 0:
        raise InputError("obs_mask", "at least one prediction point inside the mask", "none")
    if len(gt_in) == 0:
        raise InputError("gt_mask", "at least one ground-truth point inside the mask", "none")

    # Neighbours beyond max_dist (and the threshold) are never needed, so bound the search.
    bound = max(float(max_dist), float(threshold or 0.0)) * (1 + 1e-9)
    d_acc, _ = cKDTree(gt).query(pred_in, k=1, distance_upper_bound=bound)
    d_comp, _ = cKDTree(pred_down).query(gt_in, k=1, distance_upper_bound=bound)
    acc = _mean_distance(d_acc, float(max_dist), outliers)
    comp = _mean_distance(d_comp, float(max_dist), outliers)
    out = {"accuracy": acc, "completeness": comp, "overall": 0.5 * (acc + comp)}
    if threshold is not None:
        precision = float(np.mean(d_acc < threshold))
        recall = float(np.mean(d_comp < threshold))
        denom = precision + recall
        out["precision"] = precision
        out["recall"] = recall
        out["fscore"] = 2 * precision * recall / denom if denom > 0 else 0.0
    return out
