"""Depth-map filtering and point-cloud fusion by geometric consistency.

The filter is the one of MVSNet, DispMVS and IterMVS: a reference pixel is
back-projected with its depth, projected into a source view, the source depth
is sampled there, and that source point is projected back into the reference.
The pixel is consistent with the source where the round trip lands within
``max_reproj_px`` pixels of where it started and the depth it brings back is
within ``max_rel_depth`` of the reference depth. A pixel survives where it is
consistent with at least ``min_consistent`` sources; its fused depth is the
mean of its own depth and the consistent reprojected depths.

Conventions (see ``docs/conventions.md``): ``K`` in pixels with integer
coordinates at pixel centres; poses world-to-camera ``[R|t; 0 0 0 1]`` with
OpenCV axes; depth is camera ``z``, 0 where invalid. Depth values that are
NaN, Inf or negative are treated as invalid (0), never propagated.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from tqdm.auto import tqdm

from gdmvs.errors import InputError, InputTypeError, check_finite, check_shape, where
from gdmvs.geometry import (
    depth_normals,
    inverse_pose,
    pixel_grid,
    project,
    relative_pose,
    transform_points,
    unproject,
)

__all__ = [
    "Consistency",
    "FilteredDepth",
    "FusedCloud",
    "ViewLoader",
    "check_geometric_consistency",
    "concatenate_clouds",
    "filter_depth",
    "fuse_depth_maps",
    "iter_fused_clouds",
]

ArrayLike = torch.Tensor | np.ndarray
"""A torch tensor or a numpy array."""

ViewLoader = Callable[[int], tuple[ArrayLike, ArrayLike | None, ArrayLike]]
"""``load(view) -> (depth (H, W), confidence (H, W) or None, image)``."""

# A sample of the source depth is valid when the bilinear weight that falls on
# invalid neighbours is below this; an exact zero test would reject points that
# float32 round-off moves a hair off an integer pixel next to an invalid one.
_INVALID_WEIGHT_TOL = 1e-4
# Projections this far (in pixels) outside the outer pixel centres still count
# as inside: an exact round trip lands at -1e-16 as often as at 0.
_BORDER_TOL_PX = 1e-3


class Consistency(NamedTuple):
    """Result of :func:`check_geometric_consistency` (unpacks as a 4-tuple).

    Attributes:
        mask: ``(*, H, W)`` bool, True where the pixel is consistent.
        depth_reprojected: ``(*, H, W)`` the depth the round trip brings back,
            in the reference camera; 0 where the round trip is undefined.
        x_reproj: ``(*, H, W)`` column where the round trip lands in the
            reference image; 0 where ``depth_reprojected`` is 0.
        y_reproj: ``(*, H, W)`` row, likewise.
    """

    mask: torch.Tensor
    depth_reprojected: torch.Tensor
    x_reproj: torch.Tensor
    y_reproj: torch.Tensor


class FilteredDepth(NamedTuple):
    """Result of :func:`filter_depth` (unpacks as a 2-tuple).

    Attributes:
        mask: ``(H, W)`` bool, True where the reference pixel survives.
        depth: ``(H, W)`` the mean of the reference depth and its consistent
            reprojected depths where ``mask``, 0 elsewhere.
    """

    mask: torch.Tensor
    depth: torch.Tensor


@dataclass(frozen=True, eq=False)
class FusedCloud:
    """A fused, coloured point cloud in world coordinates.

    Attributes:
        xyz: ``(N, 3)`` float32 world points.
        rgb: ``(N, 3)`` uint8 colours, from the reference image of each point.
        normals: ``(N, 3)`` float32 unit world normals that face the camera
            which saw the point, or ``None`` when they were not estimated.
        view_index: ``(N,)`` int64, the reference view each point comes from.

    Example:
        >>> cloud = FusedCloud(np.zeros((2, 3), np.float32), np.zeros((2, 3), np.uint8),
        ...                    None, np.array([0, 1]))
        >>> len(cloud)
        2
    """

    xyz: np.ndarray
    rgb: np.ndarray
    normals: np.ndarray | None
    view_index: np.ndarray

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


# --------------------------------------------------------------------------- #
# input conversion
# --------------------------------------------------------------------------- #


def _as_tensor(x: object, arg: str, view: int | None = None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    if isinstance(x, np.ndarray):
        if x.dtype.kind not in "biuf":
            raise InputError(arg, "a real-valued numeric array", str(x.dtype), view)
        if not x.dtype.isnative:  # big-endian PFM data
            x = x.astype(x.dtype.newbyteorder("="))
        if x.dtype.kind == "u" and x.itemsize > 1:  # uint16 PNG depth: torch lacks the type
            x = x.astype(np.int64)
        with warnings.catch_warnings():
            # Read-only arrays (np.load mmap) are fine: inputs are never written to.
            warnings.filterwarnings("ignore", message=".*not writable.*", category=UserWarning)
            return torch.from_numpy(np.ascontiguousarray(x))
    raise InputTypeError(arg, "a torch.Tensor or numpy.ndarray", x, view)


def _float_dtype(x: torch.Tensor) -> torch.dtype:
    return torch.float64 if x.dtype == torch.float64 else torch.float32


def _as_depth(
    x: object,
    arg: str,
    view: int | None = None,
    *,
    ndims: tuple[int, ...] = (2,),
    dtype: torch.dtype | None = None,
    device: torch.device | None = None,
) -> torch.Tensor:
    t = _as_tensor(x, arg, view)
    if t.ndim not in ndims:
        want = " or ".join({2: "(H, W)", 3: "(B, H, W)"}[n] for n in ndims)
        raise InputError(arg, f"shape {want}", str(tuple(t.shape)), view)
    if t.is_complex() or t.dtype == torch.bool:
        raise InputError(arg, "a real-valued depth map", str(t.dtype), view)
    t = t.to(device=device, dtype=dtype or _float_dtype(t))
    # Invalid is 0 by convention; NaN/Inf/negative from foreign files mean the same.
    # Clean maps are passed through without a copy (memory: many views in fusion).
    ok = torch.isfinite(t) & (t >= 0)
    if bool(ok.all()):
        return t
    return torch.where(ok, t, torch.zeros((), dtype=t.dtype, device=t.device))


def _as_matrix(
    x: object, arg: str, size: int, dtype: torch.dtype, device: torch.device
) -> torch.Tensor:
    """Return ``(3, 3)``/``(V, 3, 3)`` intrinsics or ``(4, 4)``/``(V, 4, 4)`` rigid poses."""
    t = _as_tensor(x, arg)
    check_shape(t, arg, ("V", size, size) if t.ndim == 3 else (size, size))
    t = t.to(device=device, dtype=dtype)
    check_finite(t, arg, view_dim=0 if t.ndim == 3 else None)
    m = t.detach().double().reshape(-1, size, size)
    if size == 3:
        # Depth is read off the third row: it must be the pinhole (0, 0, 1).
        row = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64, device=m.device)
        bad = (m[:, 2] - row).abs().amax(dim=-1) > 1e-6
        expected, got = "intrinsics with last row (0, 0, 1)", "last row {}"
    else:
        row = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64, device=m.device)
        R = m[:, :3, :3]
        eye = torch.eye(3, dtype=torch.float64, device=m.device)
        # Poses are inverted as [R^T | -R^T t]; that needs a rotation, not any matrix.
        bad = (
            ((m[:, 3] - row).abs().amax(dim=-1) > 1e-6)
            | ((R @ R.transpose(-1, -2) - eye).abs().amax(dim=(-1, -2)) > 1e-3)
            | (torch.linalg.det(R) < 0)
        )
        expected, got = "a rigid pose [R|t; 0 0 0 1] with R a rotation", "{}"
    if bool(bad.any()):
        i = int(torch.nonzero(bad)[0])
        view = i if t.ndim == 3 else None
        shown = m[i, 2] if size == 3 else m[i]
        raise InputError(arg, expected, got.format(shown.cpu().numpy().round(6).tolist()), view)
    return t


def _check_positive(value: float, arg: str) -> None:
    if isinstance(value, bool) or not (
        isinstance(value, (int, float, np.integer, np.floating))
        and np.isfinite(value)
        and value > 0
    ):
        raise InputError(arg, "a finite number > 0", repr(value))


def _sample_bilinear(
    depth: torch.Tensor, x: torch.Tensor, y: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinearly sample ``(B, H, W)`` depth at pixel-centre coordinates ``(B, N)``.

    Returns the sample and whether it is valid: inside the image (centre to
    centre) and with (practically) no weight on invalid neighbours.
    """
    b, h, w = depth.shape
    tol = _BORDER_TOL_PX
    inside = (x >= -tol) & (x <= w - 1 + tol) & (y >= -tol) & (y <= h - 1 + tol)
    # Park points outside at 0 so that floor/weights stay finite; pull the
    # round-off sliver at the border onto the outer pixel centres.
    x = torch.where(inside, x, torch.zeros_like(x)).clamp(0, w - 1)
    y = torch.where(inside, y, torch.zeros_like(y)).clamp(0, h - 1)
    x0 = x.floor().clamp(0, w - 1)
    y0 = y.floor().clamp(0, h - 1)
    wx, wy = x - x0, y - y0
    x0i, y0i = x0.long(), y0.long()
    x1i, y1i = (x0i + 1).clamp(max=w - 1), (y0i + 1).clamp(max=h - 1)
    flat = depth.reshape(b, h * w)
    total = torch.zeros_like(x)
    weight_valid = torch.zeros_like(x)
    for xi, yi, wgt in (
        (x0i, y0i, (1 - wx) * (1 - wy)),
        (x1i, y0i, wx * (1 - wy)),
        (x0i, y1i, (1 - wx) * wy),
        (x1i, y1i, wx * wy),
    ):
        d = torch.gather(flat, 1, yi * w + xi)
        ok = d > 0
        weight_valid = weight_valid + torch.where(ok, wgt, torch.zeros_like(wgt))
        total = total + torch.where(ok, wgt * d, torch.zeros_like(d))
    valid = inside & (weight_valid > 1 - _INVALID_WEIGHT_TOL)
    # Renormalise over valid neighbours so the tolerated sliver does not bias the depth.
    sample = torch.where(valid, total / torch.where(valid, weight_valid, torch.ones_like(x)), 0.0)
    return sample, valid


# --------------------------------------------------------------------------- #
# geometric consistency
# --------------------------------------------------------------------------- #


def _consistency(
    depth_ref: torch.Tensor,
    K_ref: torch.Tensor,
    pose_ref: torch.Tensor,
    depth_src: torch.Tensor,
    K_src: torch.Tensor,
    pose_src: torch.Tensor,
    max_reproj_px: float,
    max_rel_depth: float,
) -> Consistency:
    """Batched core on ``(B, H, W)`` depths and ``(B, 3, 3)``/``(B, 4, 4)`` cameras."""
    b, h, w = depth_ref.shape
    dtype, device = depth_ref.dtype, depth_ref.device
    zero = torch.zeros((), dtype=dtype, device=device)
    one = torch.ones((), dtype=dtype, device=device)
    # A point must be this far in front of a camera to be projected (in t units,
    # relative to the reference depth, so it scales with the scene).
    eps = torch.finfo(dtype).eps

    pix = pixel_grid(h, w, dtype, device).expand(b, h * w, 2)
    d_ref = depth_ref.reshape(b, h * w)
    valid = d_ref > 0
    src_T_ref = relative_pose(pose_ref, pose_src)
    X_src = transform_points(src_T_ref, unproject(pix, d_ref, K_ref))
    valid = valid & (X_src[..., 2] > eps * d_ref)
    z_safe = torch.where(valid, X_src[..., 2], one)
    uv = project(torch.cat([X_src[..., :2], z_safe[..., None]], dim=-1), K_src)
    x_src = torch.where(valid, uv[..., 0], -one)
    y_src = torch.where(valid, uv[..., 1], -one)

    d_src, sampled = _sample_bilinear(depth_src, x_src, y_src)
    valid = valid & sampled

    X_src2 = unproject(torch.stack([x_src, y_src], dim=-1), d_src, K_src)
    X_ref2 = transform_points(inverse_pose(src_T_ref), X_src2)
    z_ref2 = X_ref2[..., 2]
    valid = valid & (z_ref2 > eps * d_ref)
    z2 = torch.where(valid, z_ref2, one)
    uv2 = project(torch.cat([X_ref2[..., :2], z2[..., None]], dim=-1), K_ref)
    x_re = torch.where(valid, uv2[..., 0], zero)
    y_re = torch.where(valid, uv2[..., 1], zero)
    d_re = torch.where(valid, z_ref2, zero)

    dist = torch.hypot(x_re - pix[..., 0], y_re - pix[..., 1])
    rel = (d_re - d_ref).abs() / torch.where(valid, d_ref, one)
    mask = valid & (dist < max_reproj_px) & (rel < max_rel_depth)
    shape = (b, h, w)
    return Consistency(
        mask.reshape(shape), d_re.reshape(shape), x_re.reshape(shape), y_re.reshape(shape)
    )


def check_geometric_consistency(
    depth_ref: ArrayLike,
    K_ref: ArrayLike,
    pose_ref: ArrayLike,
    depth_src: ArrayLike,
    K_src: ArrayLike,
    pose_src: ArrayLike,
    *,
    max_reproj_px: float = 1.0,
    max_rel_depth: float = 0.01,
) -> Consistency:
    """Check the reference depth against one source depth by a projection round trip.

    Every valid reference pixel is back-projected with its depth, projected
    into the source, the source depth is sampled there bilinearly, and that
    source point is projected back into the reference. The pixel is
    consistent where the round trip lands less than ``max_reproj_px`` pixels
    from where it started and ``|d_reproj - d_ref| / d_ref < max_rel_depth``.
    Points behind the source camera, projections outside the source image
    (beyond the outer pixel centres) and samples touching invalid source
    pixels are not consistent; nothing is ever NaN.

    A leading batch dimension ``B`` is optional on every argument and
    broadcasts; the source depth may have another size than the reference.
    Computation is in float64 when ``depth_ref`` is float64, else float32.

    Args:
        depth_ref: ``(H, W)`` or ``(B, H, W)`` reference depth, 0 where invalid.
        K_ref: ``(3, 3)`` or ``(B, 3, 3)`` reference intrinsics in pixels.
        pose_ref: ``(4, 4)`` or ``(B, 4, 4)`` reference world-to-camera pose.
        depth_src: ``(Hs, Ws)`` or ``(B, Hs, Ws)`` source depth, 0 where invalid.
        K_src: ``(3, 3)`` or ``(B, 3, 3)`` source intrinsics in pixels.
        pose_src: ``(4, 4)`` or ``(B, 4, 4)`` source world-to-camera pose.
        max_reproj_px: largest round-trip distance in reference pixels (exclusive).
        max_rel_depth: largest relative depth difference (exclusive).

    Returns:
        :class:`Consistency` ``(mask, depth_reprojected, x_reproj, y_reproj)``,
        each ``(H, W)``, or ``(B, H, W)`` when any input is batched.

    Raises:
        InputError: on a wrong shape, non-finite cameras or a threshold <= 0.
        InputTypeError: when an argument is neither a tensor nor an array.

    Example:
        >>> K = torch.tensor([[10.0, 0, 3], [0, 10.0, 2], [0, 0, 1]])
        >>> pose_ref = torch.eye(4)
        >>> pose_src = torch.eye(4); pose_src[0, 3] = -0.1  # camera 0.1 to the right
        >>> depth = torch.full((5, 7), 2.0)                 # a fronto-parallel plane
        >>> res = check_geometric_consistency(depth, K, pose_ref, depth, K, pose_src)
        >>> res.mask.int()[2]              # the source misses the left half pixel
        tensor([0, 1, 1, 1, 1, 1, 1], dtype=torch.int32)
        >>> res.depth_reprojected[2, 3].item()
        2.0
        >>> check_geometric_consistency(depth * 1.02, K, pose_ref, depth, K, pose_src).mask.any()
        tensor(False)
    """
    _check_positive(max_reproj_px, "max_reproj_px")
    _check_positive(max_rel_depth, "max_rel_depth")
    d_ref = _as_depth(depth_ref, "depth_ref", ndims=(2, 3))
    dtype, device = d_ref.dtype, d_ref.device
    d_src = _as_depth(depth_src, "depth_src", ndims=(2, 3), dtype=dtype, device=device)
    mats = [
        _as_matrix(K_ref, "K_ref", 3, dtype, device),
        _as_matrix(pose_ref, "pose_ref", 4, dtype, device),
        _as_matrix(K_src, "K_src", 3, dtype, device),
        _as_matrix(pose_src, "pose_src", 4, dtype, device),
    ]
    names = ["depth_ref", "depth_src", "K_ref", "pose_ref", "K_src", "pose_src"]
    inputs = [d_ref, d_src, *mats]
    batched = any(t.ndim == 3 for t in inputs)
    sizes = {t.shape[0] for t in inputs if t.ndim == 3}
    if len(sizes - {1}) > 1:
        got = ", ".join(
            f"{n}: {t.shape[0]}" for n, t in zip(names, inputs, strict=True) if t.ndim == 3
        )
        raise InputError("inputs", "one batch size B (or 1) shared by every batched argument", got)
    bsz = max(sizes) if sizes else 1
    a, s, kr, pr, ks, ps = (t.unsqueeze(0) if t.ndim == 2 else t for t in inputs)
    a, s, kr, pr, ks, ps = (t.expand(bsz, *t.shape[1:]) for t in (a, s, kr, pr, ks, ps))
    res = _consistency(a, kr, pr, s, ks, ps, max_reproj_px, max_rel_depth)
    if batched:
        return res
    return Consistency(*(t[0] for t in res))


# --------------------------------------------------------------------------- #
# filtering one reference view
# --------------------------------------------------------------------------- #


def _filter(
    depth_ref: torch.Tensor,
    K_ref: torch.Tensor,
    pose_ref: torch.Tensor,
    srcs: Iterable[tuple[torch.Tensor, torch.Tensor, torch.Tensor]],
    min_consistent: int,
    max_reproj_px: float,
    max_rel_depth: float,
    confidence: torch.Tensor | None,
    min_confidence: float | None,
) -> FilteredDepth:
    count = torch.zeros(depth_ref.shape, dtype=torch.int64, device=depth_ref.device)
    depth_sum = depth_ref.clone()
    for d_src, K_src, pose_src in srcs:
        res = _consistency(
            depth_ref[None],
            K_ref[None],
            pose_ref[None],
            d_src[None],
            K_src[None],
            pose_src[None],
            max_reproj_px,
            max_rel_depth,
        )
        mask, d_re = res.mask[0], res.depth_reprojected[0]
        count += mask
        depth_sum += torch.where(mask, d_re, torch.zeros_like(d_re))
    keep = (depth_ref > 0) & (count >= min_consistent)
    if confidence is not None and min_confidence is not None:
        keep = keep & (confidence > min_confidence)
    averaged = torch.where(keep, depth_sum / (count + 1).to(depth_sum.dtype), 0.0)
    return FilteredDepth(keep, averaged)


def _check_thresholds(
    min_consistent: int, max_reproj_px: float, max_rel_depth: float, min_confidence: float | None
) -> None:
    if isinstance(min_consistent, bool) or not isinstance(min_consistent, (int, np.integer)):
        raise InputTypeError("min_consistent", "an int", min_consistent)
    if min_consistent < 0:
        raise InputError("min_consistent", "an int >= 0", repr(min_consistent))
    _check_positive(max_reproj_px, "max_reproj_px")
    _check_positive(max_rel_depth, "max_rel_depth")
    if min_confidence is not None and not (
        isinstance(min_confidence, (int, float)) and np.isfinite(min_confidence)
    ):
        raise InputError("min_confidence", "a finite number or None", repr(min_confidence))


def _as_confidence(
    x: object,
    arg: str,
    shape: torch.Size,
    dtype: torch.dtype,
    device: torch.device,
    view: int | None,
) -> torch.Tensor:
    t = _as_tensor(x, arg, view)
    if tuple(t.shape) != tuple(shape):
        raise InputError(arg, f"shape {tuple(shape)} like the depth map", str(tuple(t.shape)), view)
    t = t.to(device=device, dtype=dtype)
    check_finite(t, where(arg, view))
    return t


def _view_indices(sources: Sequence[int], ref_index: int, num_views: int, arg: str) -> list[int]:
    out = []
    for s in sources:
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)):
            raise InputTypeError(arg, "view indices (int)", s, ref_index)
        if not 0 <= s < num_views:
            raise InputError(arg, f"view indices in [0, {num_views})", repr(int(s)), ref_index)
        if s == ref_index:
            raise InputError(
                arg, "source views other than the reference", f"the reference {s}", ref_index
            )
        out.append(int(s))
    return out


def _cameras(
    Ks: ArrayLike, poses: ArrayLike, dtype: torch.dtype, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """Return ``(V, 3, 3)`` intrinsics (a shared ``(3, 3)`` is expanded) and ``(V, 4, 4)`` poses."""
    sizes = check_shape(_as_tensor(poses, "poses"), "poses", ("V", 4, 4))
    P = _as_matrix(poses, "poses", 4, dtype, device)
    K = _as_matrix(Ks, "Ks", 3, dtype, device)
    if K.ndim == 2:
        K = K.expand(sizes["V"], 3, 3)
    elif K.shape[0] != sizes["V"]:
        raise InputError("Ks", f"(3, 3) or ({sizes['V']}, 3, 3), one per pose", str(tuple(K.shape)))
    return K, P


def filter_depth(
    ref_index: int,
    depths: Sequence[ArrayLike] | ArrayLike,
    Ks: ArrayLike,
    poses: ArrayLike,
    sources: Sequence[int],
    *,
    min_consistent: int = 3,
    max_reproj_px: float = 1.0,
    max_rel_depth: float = 0.01,
    confidence: ArrayLike | None = None,
    min_confidence: float | None = None,
) -> FilteredDepth:
    """Filter one reference depth map by geometric consistency with its sources.

    A pixel survives where its depth is valid, it is consistent (see
    :func:`check_geometric_consistency`) with at least ``min_consistent``
    source views and, when both ``confidence`` and ``min_confidence`` are
    given, ``confidence > min_confidence``. Its depth is then the mean of the
    reference depth and the consistent reprojected depths, as in MVSNet's
    fusion. The defaults (3 views, 1 px, 1 %) are those of MVSNet, DispMVS and
    IterMVS. With fewer than ``min_consistent`` sources nothing survives.

    Args:
        ref_index: the reference view.
        depths: ``V`` depth maps ``(H_i, W_i)``, a sequence or a ``(V, H, W)``
            array; only the reference and its sources are read.
        Ks: ``(V, 3, 3)`` intrinsics, or one ``(3, 3)`` shared by all views.
        poses: ``(V, 4, 4)`` world-to-camera poses.
        sources: the source view indices for this reference.
        min_consistent: least number of consistent sources, ``>= 0``.
        max_reproj_px: largest round-trip distance in pixels (exclusive).
        max_rel_depth: largest relative depth difference (exclusive).
        confidence: ``(H, W)`` confidence of the reference depth, optional.
        min_confidence: keep only ``confidence > min_confidence``; ignored
            without ``confidence``.

    Returns:
        :class:`FilteredDepth` ``(mask (H, W) bool, depth (H, W))``, in the
        reference depth's dtype (float64 stays float64, else float32).

    Raises:
        InputError: on wrong shapes, bad indices or thresholds.
        InputTypeError: on arguments of the wrong type.

    Example:
        >>> K = torch.tensor([[10.0, 0, 3], [0, 10.0, 2], [0, 0, 1]])
        >>> poses = torch.eye(4).repeat(3, 1, 1); poses[1, 0, 3] = 0.1; poses[2, 1, 3] = 0.1
        >>> depths = torch.full((3, 5, 7), 2.0)
        >>> mask, depth = filter_depth(0, depths, K, poses, [1, 2], min_consistent=2)
        >>> mask.int()                     # kept where both sources see the plane
        tensor([[1, 1, 1, 1, 1, 1, 0],
                [1, 1, 1, 1, 1, 1, 0],
                [1, 1, 1, 1, 1, 1, 0],
                [1, 1, 1, 1, 1, 1, 0],
                [0, 0, 0, 0, 0, 0, 0]], dtype=torch.int32)
        >>> depth[2, 3].item()
        2.0
    """
    _check_thresholds(min_consistent, max_reproj_px, max_rel_depth, min_confidence)
    num_views = len(depths)
    if isinstance(ref_index, bool) or not isinstance(ref_index, (int, np.integer)):
        raise InputTypeError("ref_index", "an int", ref_index)
    if not 0 <= ref_index < num_views:
        raise InputError("ref_index", f"a view index in [0, {num_views})", repr(ref_index))
    srcs = _view_indices(sources, int(ref_index), num_views, "sources")
    d_ref = _as_depth(depths[ref_index], "depths", int(ref_index))
    dtype, device = d_ref.dtype, d_ref.device
    K, P = _cameras(Ks, poses, dtype, device)
    if K.shape[0] != num_views:
        raise InputError("poses", f"one pose per depth map ({num_views})", str(K.shape[0]))
    conf = None
    if confidence is not None:
        conf = _as_confidence(confidence, "confidence", d_ref.shape, dtype, device, None)
    src_data = (
        (_as_depth(depths[s], "depths", s, dtype=dtype, device=device), K[s], P[s]) for s in srcs
    )
    return _filter(
        d_ref,
        K[ref_index],
        P[ref_index],
        src_data,
        int(min_consistent),
        max_reproj_px,
        max_rel_depth,
        conf,
        min_confidence,
    )


# --------------------------------------------------------------------------- #
# fusion over many views
# --------------------------------------------------------------------------- #


def _as_rgb(x: object, arg: str, view: int, shape: tuple[int, int]) -> np.ndarray:
    """Return an image as numpy uint8 ``(H, W, 3)``."""
    if isinstance(x, torch.Tensor):
        t = x.detach().cpu()
        if t.is_floating_point():
            if t.ndim != 3 or t.shape[0] != 3:
                raise InputError(
                    arg, "a float tensor (3, H, W) in [0, 1]", str(tuple(t.shape)), view
                )
            t = (t.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0)
        arr = t.numpy()
    elif isinstance(x, np.ndarray):
        arr = x
    else:
        raise InputTypeError(arg, "a numpy uint8 (H, W, 3) or torch (3, H, W) image", x, view)
    if arr.dtype != np.uint8:
        raise InputError(arg, "uint8 (H, W, 3), or a float tensor (3, H, W)", str(arr.dtype), view)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise InputError(arg, "shape (H, W, 3)", str(arr.shape), view)
    if arr.shape[:2] != shape:
        raise InputError(arg, f"the depth map's size {shape}", str(arr.shape[:2]), view)
    return arr


def _points_of_view(
    filtered: FilteredDepth,
    K: torch.Tensor,
    pose: torch.Tensor,
    rgb: np.ndarray,
    normals: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Back-project the kept pixels of one view: world xyz, colours and normals."""
    keep, depth = filtered
    h, w = depth.shape
    flat_keep = keep.reshape(-1)
    pix = pixel_grid(h, w, depth.dtype, depth.device)[flat_keep]
    X_cam = unproject(pix, depth.reshape(-1)[flat_keep], K)
    world_T_cam = inverse_pose(pose)
    R = world_T_cam[:3, :3]
    xyz = transform_points(world_T_cam, X_cam).cpu().numpy().astype(np.float32)
    colours = np.ascontiguousarray(rgb[keep.cpu().numpy()])
    if not normals:
        return xyz, colours, None
    n_cam = depth_normals(depth, K).reshape(-1, 3)[flat_keep]
    return xyz, colours, (n_cam @ R.T).cpu().numpy().astype(np.float32)


def _references(
    sources: Sequence[Sequence[int]] | Mapping[int, Sequence[int]] | None, num_views: int
) -> list[tuple[int, list[int]]]:
    if sources is None:
        return [(r, [s for s in range(num_views) if s != r]) for r in range(num_views)]
    if isinstance(sources, Mapping):
        items = list(sources.items())
    elif isinstance(sources, Sequence) and not isinstance(sources, (str, bytes)):
        if len(sources) != num_views:
            raise InputError(
                "sources", f"one source list per view ({num_views})", str(len(sources))
            )
        items = list(enumerate(sources))
    else:
        raise InputTypeError("sources", "a sequence of source lists, a mapping or None", sources)
    out = []
    for ref, srcs in items:
        if (
            isinstance(ref, bool)
            or not isinstance(ref, (int, np.integer))
            or not 0 <= ref < num_views
        ):
            raise InputError("sources", f"reference indices in [0, {num_views})", repr(ref))
        if not isinstance(srcs, Sequence) and not isinstance(srcs, np.ndarray):
            raise InputTypeError("sources", "a sequence of view indices", srcs, int(ref))
        out.append((int(ref), _view_indices(list(srcs), int(ref), num_views, "sources")))
    return out


def _as_loader(
    depths: Sequence[ArrayLike] | ViewLoader,
    images: Sequence[ArrayLike] | None,
    confidences: Sequence[ArrayLike | None] | None,
    num_views: int,
) -> ViewLoader:
    """The views as a loader ``view -> (depth, confidence or None, image)``."""
    if callable(depths):
        for arg, value in (("images", images), ("confidences", confidences)):
            if value is not None:
                raise InputError(arg, "None with a loader (the loader returns it)", "a value")
        return depths
    if not isinstance(depths, Sequence) and not isinstance(depths, (np.ndarray, torch.Tensor)):
        raise InputTypeError("depths", "a sequence of depth maps or a loader callable", depths)
    if images is None:
        raise InputError("images", "one image per depth map", "None")
    for arg, seq in (("depths", depths), ("images", images), ("confidences", confidences)):
        if seq is not None and len(seq) != num_views:
            raise InputError(arg, f"one entry per pose ({num_views})", str(len(seq)))
    return functools.partial(_from_sequences, depths, images, confidences)


def _from_sequences(
    depths: Sequence[ArrayLike],
    images: Sequence[ArrayLike],
    confidences: Sequence[ArrayLike | None] | None,
    view: int,
) -> tuple[ArrayLike, ArrayLike | None, ArrayLike]:
    return depths[view], None if confidences is None else confidences[view], images[view]


class _ViewCache:
    """The loaded, checked views of the current reference and its sources (loaded once each)."""

    def __init__(self, loader: ViewLoader) -> None:
        self.loader = loader
        self.views: dict[int, tuple[torch.Tensor, torch.Tensor | None, ArrayLike]] = {}

    def get(self, view: int) -> tuple[torch.Tensor, torch.Tensor | None, ArrayLike]:
        if view not in self.views:
            depth, conf, image = self.loader(view)
            d = _as_depth(depth, "depths", view)
            c = (
                None
                if conf is None
                else _as_confidence(conf, "confidences", d.shape, d.dtype, d.device, view)
            )
            self.views[view] = (d, c, image)
        return self.views[view]

    def keep_only(self, needed: set[int]) -> None:
        for view in [v for v in self.views if v not in needed]:
            del self.views[view]


def _fuse_reference(
    cache: _ViewCache,
    ref: int,
    srcs: Sequence[int],
    K64: torch.Tensor,
    P64: torch.Tensor,
    min_consistent: int,
    max_reproj_px: float,
    max_rel_depth: float,
    min_confidence: float | None,
    normals: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Filter one reference view against its sources; its kept points, colours and normals."""
    d_ref, conf, image = cache.get(ref)
    K_all = K64.to(dtype=d_ref.dtype, device=d_ref.device)
    P_all = P64.to(dtype=d_ref.dtype, device=d_ref.device)
    if min_confidence is not None and conf is None:
        raise InputError(
            "confidences",
            "a confidence map for every reference view when min_confidence is set",
            "None",
            ref,
        )
    src_data = [
        (cache.get(s)[0].to(dtype=d_ref.dtype, device=d_ref.device), K_all[s], P_all[s])
        for s in srcs
    ]
    filtered = _filter(
        d_ref,
        K_all[ref],
        P_all[ref],
        src_data,
        min_consistent,
        max_reproj_px,
        max_rel_depth,
        conf,
        min_confidence,
    )
    rgb = _as_rgb(image, "images", ref, (d_ref.shape[0], d_ref.shape[1]))
    return _points_of_view(filtered, K_all[ref], P_all[ref], rgb, normals)


def fuse_depth_maps(
    depths: Sequence[ArrayLike] | ViewLoader,
    images: Sequence[ArrayLike] | None,
    Ks: ArrayLike,
    poses: ArrayLike,
    sources: Sequence[Sequence[int]] | Mapping[int, Sequence[int]] | None = None,
    *,
    confidences: Sequence[ArrayLike | None] | None = None,
    min_consistent: int = 3,
    max_reproj_px: float = 1.0,
    max_rel_depth: float = 0.01,
    min_confidence: float | None = None,
    normals: bool = False,
    progress: bool = True,
) -> FusedCloud:
    """Filter every reference depth map and fuse the survivors into one point cloud.

    Each reference view is filtered by :func:`filter_depth`; its surviving
    pixels are back-projected with the averaged depth into world coordinates
    and coloured from the reference image.

    The cloud is held whole; :func:`iter_fused_clouds` yields it one reference
    view at a time instead. Input memory stays bounded: pass a loader
    ``load(view) -> (depth, confidence or None, image)`` instead of sequences,
    and only the views of the current reference and its sources are held
    (views shared with the previous reference are kept, not reloaded).

    Args:
        depths: ``V`` depth maps ``(H, W)`` (tensors or arrays), or a loader
            callable as above.
        images: ``V`` images, numpy uint8 ``(H, W, 3)`` or torch float
            ``(3, H, W)`` in [0, 1], the size of their depth map; ``None``
            with a loader.
        Ks: ``(V, 3, 3)`` intrinsics, or one ``(3, 3)`` shared by all views.
        poses: ``(V, 4, 4)`` world-to-camera poses; ``V`` is the view count.
        sources: per reference view its source views: a sequence of ``V``
            lists (``pair.txt`` order), a mapping ``{ref: sources}`` that
            fuses only its keys, or ``None`` for every other view.
        confidences: ``V`` confidence maps ``(H, W)`` (or ``None`` entries),
            only with sequences; a loader returns them itself.
        min_consistent: least number of consistent sources, ``>= 0``.
        max_reproj_px: largest round-trip distance in pixels (exclusive).
        max_rel_depth: largest relative depth difference (exclusive).
        min_confidence: keep only ``confidence > min_confidence``; then every
            reference view needs a confidence map.
        normals: also estimate normals from each filtered depth map (cross
            product of its local tangents), facing the camera that saw them.
        progress: show a tqdm bar over reference views.

    Returns:
        :class:`FusedCloud` in world coordinates, points ordered by reference
        view then row-major pixel.

    Raises:
        InputError: on wrong shapes, sizes, indices or thresholds, or a
            missing confidence map while ``min_confidence`` is set.
        InputTypeError: on arguments of the wrong type.

    Example:
        >>> K = torch.tensor([[10.0, 0, 3], [0, 10.0, 2], [0, 0, 1]])
        >>> poses = torch.eye(4).repeat(3, 1, 1); poses[1, 0, 3] = 0.1; poses[2, 1, 3] = 0.1
        >>> depths = [torch.full((5, 7), 2.0)] * 3
        >>> images = [np.full((5, 7, 3), 200, np.uint8)] * 3
        >>> cloud = fuse_depth_maps(depths, images, K, poses, min_consistent=2, progress=False)
        >>> cloud.xyz.shape, cloud.rgb.dtype, cloud.view_index.dtype
        ((72, 3), dtype('uint8'), dtype('int64'))
        >>> bool(np.allclose(cloud.xyz[:, 2], 2.0)), np.bincount(cloud.view_index).tolist()
        (True, [24, 24, 24])
    """
    parts = list(
        iter_fused_clouds(
            depths,
            images,
            Ks,
            poses,
            sources,
            confidences=confidences,
            min_consistent=min_consistent,
            max_reproj_px=max_reproj_px,
            max_rel_depth=max_rel_depth,
            min_confidence=min_confidence,
            normals=normals,
            progress=progress,
        )
    )
    return concatenate_clouds(parts, normals=normals)


class _FusionPlan(NamedTuple):
    loader: ViewLoader
    refs: list[tuple[int, list[int]]]
    K64: torch.Tensor
    P64: torch.Tensor
    min_consistent: int
    max_reproj_px: float
    max_rel_depth: float
    min_confidence: float | None


def _fusion_plan(
    depths: Sequence[ArrayLike] | ViewLoader,
    images: Sequence[ArrayLike] | None,
    Ks: ArrayLike,
    poses: ArrayLike,
    sources: Sequence[Sequence[int]] | Mapping[int, Sequence[int]] | None,
    confidences: Sequence[ArrayLike | None] | None,
    min_consistent: int,
    max_reproj_px: float,
    max_rel_depth: float,
    min_confidence: float | None,
) -> _FusionPlan:
    """Check every argument once, up front; the cameras in float64 on the CPU."""
    _check_thresholds(min_consistent, max_reproj_px, max_rel_depth, min_confidence)
    P_in = _as_tensor(poses, "poses")
    num_views = check_shape(P_in, "poses", ("V", 4, 4))["V"]
    loader = _as_loader(depths, images, confidences, num_views)
    refs = _references(sources, num_views)
    K64, P64 = _cameras(Ks, P_in, torch.float64, torch.device("cpu"))
    return _FusionPlan(
        loader, refs, K64, P64, int(min_consistent), max_reproj_px, max_rel_depth, min_confidence
    )


def _fused_views(plan: _FusionPlan, normals: bool, progress: bool) -> Iterator[FusedCloud]:
    cache = _ViewCache(plan.loader)
    try:
        for ref, srcs in tqdm(plan.refs, desc="fusion", unit="view", disable=not progress):
            cache.keep_only({ref, *srcs})
            xyz, rgb, nrm = _fuse_reference(
                cache,
                ref,
                srcs,
                plan.K64,
                plan.P64,
                plan.min_consistent,
                plan.max_reproj_px,
                plan.max_rel_depth,
                plan.min_confidence,
                normals,
            )
            yield FusedCloud(xyz, rgb, nrm, np.full(len(xyz), ref, dtype=np.int64))
    finally:
        cache.keep_only(set())


def concatenate_clouds(clouds: Sequence[FusedCloud], *, normals: bool) -> FusedCloud:
    """One :class:`FusedCloud` from several, in order (an empty one from none).

    Args:
        clouds: the parts; each has normals exactly when ``normals`` is set.
        normals: whether the result has normals.

    Example:
        >>> a = FusedCloud(np.zeros((2, 3), np.float32), np.zeros((2, 3), np.uint8),
        ...                None, np.array([0, 0]))
        >>> len(concatenate_clouds([a, a], normals=False))
        4
        >>> concatenate_clouds([], normals=True).normals.shape
        (0, 3)
    """

    def cat(parts: list[np.ndarray], shape: tuple[int, ...], dtype: type) -> np.ndarray:
        return np.concatenate(parts, axis=0) if parts else np.zeros(shape, dtype)

    return FusedCloud(
        xyz=cat([c.xyz for c in clouds], (0, 3), np.float32),
        rgb=cat([c.rgb for c in clouds], (0, 3), np.uint8),
        normals=(
            cat([c.normals for c in clouds if c.normals is not None], (0, 3), np.float32)
            if normals
            else None
        ),
        view_index=cat([c.view_index for c in clouds], (0,), np.int64),
    )


def iter_fused_clouds(
    depths: Sequence[ArrayLike] | ViewLoader,
    images: Sequence[ArrayLike] | None,
    Ks: ArrayLike,
    poses: ArrayLike,
    sources: Sequence[Sequence[int]] | Mapping[int, Sequence[int]] | None = None,
    *,
    confidences: Sequence[ArrayLike | None] | None = None,
    min_consistent: int = 3,
    max_reproj_px: float = 1.0,
    max_rel_depth: float = 0.01,
    min_confidence: float | None = None,
    normals: bool = False,
    progress: bool = True,
) -> Iterator[FusedCloud]:
    """Filter each reference depth map and yield its surviving points, one view at a time.

    The streaming form of :func:`fuse_depth_maps` (same arguments, same
    points in the same order): one :class:`FusedCloud` per reference view, so
    a caller can write a cloud of any size with bounded memory, e.g. into a
    :class:`gdmvs.io.PlyWriter`. Arguments are checked before the first
    view is yielded.

    Args:
        depths: as for :func:`fuse_depth_maps`, and likewise every other argument.
        images: see :func:`fuse_depth_maps`.
        Ks: see :func:`fuse_depth_maps`.
        poses: see :func:`fuse_depth_maps`.
        sources: see :func:`fuse_depth_maps`.
        confidences: see :func:`fuse_depth_maps`.
        min_consistent: see :func:`fuse_depth_maps`.
        max_reproj_px: see :func:`fuse_depth_maps`.
        max_rel_depth: see :func:`fuse_depth_maps`.
        min_confidence: see :func:`fuse_depth_maps`.
        normals: see :func:`fuse_depth_maps`.
        progress: see :func:`fuse_depth_maps`.

    Yields:
        :class:`FusedCloud` of one reference view (``view_index`` all equal to
        it; possibly empty), in the order of ``sources``.

    Example:
        >>> K = torch.tensor([[10.0, 0, 3], [0, 10.0, 2], [0, 0, 1]])
        >>> poses = torch.eye(4).repeat(3, 1, 1); poses[1, 0, 3] = 0.1; poses[2, 1, 3] = 0.1
        >>> depths = [torch.full((5, 7), 2.0)] * 3
        >>> images = [np.full((5, 7, 3), 200, np.uint8)] * 3
        >>> chunks = iter_fused_clouds(depths, images, K, poses, min_consistent=2, progress=False)
        >>> [len(c) for c in chunks]
        [24, 24, 24]
    """
    checked = _fusion_plan(
        depths,
        images,
        Ks,
        poses,
        sources,
        confidences,
        min_consistent,
        max_reproj_px,
        max_rel_depth,
        min_confidence,
    )
    return _fused_views(checked, normals, progress)
