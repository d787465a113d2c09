"""Epipolar geometry for depth-range-free multi-view stereo.

Pure, batched, differentiable functions. Conventions (docs/conventions.md):

* intrinsics ``K`` in pixels; pixel ``(u, v)`` is the centre of column ``u``,
  row ``v`` (integer coordinates at pixel centres);
* poses are world-to-camera ``[R | t; 0 0 0 1]`` with OpenCV axes (x right,
  y down, z forward); ``src_T_ref`` maps reference-camera points to a source
  camera;
* ``*`` in a shape is any number of broadcastable batch dimensions, ``N`` a
  number of reference pixels.

The epipolar line of a reference pixel in a source image is parametrised by
``p(lam) = origin + lam * direction``: ``origin`` is the point of the line
closest to the source image's centre and ``direction`` the unit vector along
which the match moves as the reference depth grows. The paper's epipolar
disparity flow (eq. 1) is then ``e = lam - lam_0``. Every reference depth in
``(0, inf)`` with a positive source depth maps to one ``lam`` in the open
interval ``(lam_min, lam_max)``, which is how the initialisation of Sec. 3.2
finds its search range without any depth range.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "EpipolarLines",
    "InitialDepth",
    "camera_centers",
    "clip_line_to_image",
    "depth_from_lam",
    "depth_from_match",
    "depth_normals",
    "epipolar_lines",
    "epipoles",
    "fuse_inverse_depth",
    "initial_depth",
    "inverse_pose",
    "lam_from_depth",
    "match_from_depth",
    "match_from_lam",
    "pixel_grid",
    "plane_fit_normals",
    "point_rays",
    "project",
    "relative_pose",
    "relative_pose_distance",
    "scale_intrinsics",
    "scene_scale",
    "stride_intrinsics",
    "transform_points",
    "unproject",
    "vanishing_points",
    "world_to_camera",
]


def _eps(x: Tensor) -> float:
    return float(torch.finfo(x.dtype).eps)


def inverse_pose(T: Tensor) -> Tensor:
    """Invert rigid transforms in closed form, without a matrix inverse.

    Args:
        T: ``(*, 4, 4)`` rigid transforms ``[R | t; 0 0 0 1]``.

    Returns:
        ``(*, 4, 4)`` ``[R^T | -R^T t; 0 0 0 1]``.

    Example:
        >>> T = torch.eye(4); T[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
        >>> inverse_pose(T)[:3, 3]
        tensor([-1., -2., -3.])
    """
    R_t = T[..., :3, :3].transpose(-1, -2)
    t = T[..., :3, 3:]
    out = torch.zeros_like(T)
    out[..., :3, :3] = R_t
    out[..., :3, 3:] = -R_t @ t
    out[..., 3, 3] = 1
    return out


def relative_pose(ref_T_world: Tensor, src_T_world: Tensor) -> Tensor:
    """Transform from the reference camera to each source camera.

    Args:
        ref_T_world: ``(*, 4, 4)`` world-to-reference-camera poses.
        src_T_world: ``(*, 4, 4)`` world-to-source-camera poses (broadcast
            against ``ref_T_world``).

    Returns:
        ``(*, 4, 4)`` ``src_T_ref = src_T_world @ inverse(ref_T_world)``.

    Example:
        >>> ref = torch.eye(4); src = torch.eye(4); src[0, 3] = -1.0
        >>> relative_pose(ref, src)[:3, 3]
        tensor([-1., 0., 0.])
    """
    return src_T_world @ inverse_pose(ref_T_world)


def camera_centers(cam_T_world: Tensor) -> Tensor:
    """Camera centres in world coordinates, ``C = -R^T t``.

    Args:
        cam_T_world: ``(*, 4, 4)`` world-to-camera poses.

    Returns:
        ``(*, 3)`` centres.

    Example:
        >>> T = torch.eye(4); T[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
        >>> camera_centers(T)
        tensor([-1., -2., -3.])
    """
    R = cam_T_world[..., :3, :3]
    t = cam_T_world[..., :3, 3]
    return -(R.transpose(-1, -2) @ t.unsqueeze(-1)).squeeze(-1)


def scene_scale(cam_T_world: Tensor) -> Tensor:
    """Scene scale from the poses alone: the mean reference-source baseline.

    Dividing every translation by this scale makes the geometry (and the
    network's input) independent of the unit of the poses (docs/design.md).

    Args:
        cam_T_world: ``(*, V, 4, 4)`` poses, view 0 the reference, ``V >= 2``.

    Returns:
        ``(*)`` mean distance between the reference centre and the source
        centres; 0 when every source shares the reference centre.

    Example:
        >>> T = torch.eye(4).repeat(3, 1, 1); T[1, 0, 3] = 2.0; T[2, 1, 3] = 4.0
        >>> scene_scale(T)
        tensor(3.)
    """
    C = camera_centers(cam_T_world)
    baselines: Tensor = (C[..., 1:, :] - C[..., :1, :]).norm(dim=-1)
    return baselines.mean(dim=-1)


def relative_pose_distance(src_T_ref: Tensor) -> Tensor:
    """The relative pose distance of eq. 8, ``sqrt(||t|| + 2/3 tr(I - R))``.

    Args:
        src_T_ref: ``(*, 4, 4)`` relative poses.

    Returns:
        ``(*)`` distances, 0 for the identity.

    Example:
        >>> T = torch.eye(4); T[0, 3] = 4.0
        >>> relative_pose_distance(T)
        tensor(2.)
    """
    R = src_T_ref[..., :3, :3]
    t = src_T_ref[..., :3, 3]
    trace = R.diagonal(dim1=-2, dim2=-1).sum(-1)
    # tr(I - R) = 3 - tr(R) >= 0 for a rotation; clamp against round-off.
    dist: Tensor = t.norm(dim=-1) + (2.0 / 3.0) * (3.0 - trace).clamp_min(0)
    return dist.clamp_min(0).sqrt()


def pixel_grid(
    height: int, width: int, dtype: torch.dtype = torch.float32, device: torch.device | None = None
) -> Tensor:
    """Pixel-centre coordinates of an image, row-major.

    Args:
        height: image height H.
        width: image width W.
        dtype: floating dtype of the result.
        device: device of the result.

    Returns:
        ``(H * W, 2)`` ``(u, v)`` with ``u`` the column, integers at pixel centres.

    Example:
        >>> pixel_grid(2, 3)[:4]
        tensor([[0., 0.],
                [1., 0.],
                [2., 0.],
                [0., 1.]])
    """
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1).reshape(-1, 2)


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    """Apply rigid transforms to points.

    Args:
        T: ``(*, 4, 4)``.
        points: ``(*, N, 3)``.

    Returns:
        ``(*, N, 3)``: ``R x + t``.

    Example:
        >>> T = torch.eye(4); T[0, 3] = 1.0
        >>> transform_points(T, torch.zeros(1, 3))
        tensor([[1., 0., 0.]])
    """
    return _apply(T[..., :3, :3], points) + T[..., None, :3, 3]


def world_to_camera(camera_to_world: Tensor, axes: str = "opencv") -> Tensor:
    """World-to-camera poses in gdmvs's convention from camera-to-world ones.

    gdmvs wants world-to-camera matrices with OpenCV camera axes (x right, y
    down, z forward). Many tools store the inverse, camera-to-world, and
    OpenGL, Blender and NeRF-style data also use OpenGL camera axes (x right,
    y up, z backward). The two cannot be told apart from the matrices
    (docs/faq.md), so say which you have.

    Args:
        camera_to_world: ``(*, 4, 4)`` or ``(*, 3, 4)``, a tensor or anything
            ``torch.as_tensor`` takes (a numpy array, nested lists); integers
            become float32.
        axes: ``"opencv"`` or ``"opengl"`` (also Blender's camera axes).

    Returns:
        ``(*, 4, 4)`` world-to-camera poses with OpenCV axes, a tensor (of
        the input's floating dtype, on its device).

    Raises:
        InputError: a shape other than ``(*, 4, 4)`` or ``(*, 3, 4)``, or
            another ``axes``.
        InputTypeError: something that is not a numeric array.

    Example:
        >>> c2w = torch.eye(4); c2w[2, 3] = -3.0  # OpenGL camera at z = -3, looking down -z
        >>> world_to_camera(c2w, "opengl")[:3, 3]
        tensor([ 0.,  0., -3.])
    """
    from gdmvs.errors import InputError, InputTypeError

    if axes not in ("opencv", "opengl"):
        raise InputError("axes", "'opencv' or 'opengl'", repr(axes))
    T = camera_to_world
    if not isinstance(T, Tensor):
        try:
            T = torch.as_tensor(T)
        except (TypeError, ValueError, RuntimeError):
            raise InputTypeError(
                "camera_to_world", "a tensor or numeric array", camera_to_world
            ) from None
    if not T.is_floating_point():
        T = T.float()
    if T.dim() < 2 or T.shape[-2:] not in ((4, 4), (3, 4)):
        raise InputError("camera_to_world", "shape (*, 4, 4) or (*, 3, 4)", str(tuple(T.shape)))
    if T.shape[-2:] == (3, 4):
        bottom = torch.zeros(*T.shape[:-2], 1, 4, dtype=T.dtype, device=T.device)
        bottom[..., 0, 3] = 1.0
        T = torch.cat([T, bottom], dim=-2)
    if axes == "opengl":
        flip = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=T.dtype, device=T.device))
        T = T @ flip
    return inverse_pose(T)


def scale_intrinsics(K: Tensor, sx: float, sy: float | None = None) -> Tensor:
    """Intrinsics of an image resampled by ``sx`` (``sy``) under the pixel-centre convention.

    The one place gdmvs rescales intrinsics for a resized image (resampling
    by area: pixel ``u`` becomes ``(u + 0.5) s - 0.5``, so ``fx' = sx fx``,
    ``skew' = sx skew``, ``cx' = (cx + 0.5) sx - 0.5``, likewise in y). For a
    feature map of a strided convolution see :func:`stride_intrinsics`.

    Args:
        K: ``(*, 3, 3)``.
        sx: new width / old width, e.g. 1/4.
        sy: new height / old height; default ``sx``.

    Returns:
        ``(*, 3, 3)``.

    Example:
        >>> scale_intrinsics(torch.tensor([[8.0, 0, 7.5], [0, 8, 3.5], [0, 0, 1]]), 0.25)
        tensor([[2.0000, 0.0000, 1.5000],
                [0.0000, 2.0000, 0.5000],
                [0.0000, 0.0000, 1.0000]])
    """
    sy = sx if sy is None else sy
    S = torch.tensor(
        [[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]],
        dtype=K.dtype,
        device=K.device,
    )
    return S @ K


def stride_intrinsics(K: Tensor, stride: int) -> Tensor:
    """Intrinsics of a feature map whose pixel ``j`` sits on input pixel ``stride * j``.

    This is where a stack of odd-kernel convolutions with stride 2 and "same"
    padding (``k = 2p + 1``) puts its outputs: each halving centres output
    ``j`` on input ``2 j``, so after ``log2(stride)`` of them output ``j`` is
    centred on input ``stride * j`` (docs/design.md, "Pixel centres of the
    feature maps"). The matching transform is ``u' = u / stride``.

    Args:
        K: ``(*, 3, 3)`` intrinsics of the input image.
        stride: the feature map's stride (4 or 16 in the network).

    Returns:
        ``(*, 3, 3)``.

    Example:
        >>> stride_intrinsics(torch.tensor([[8.0, 0, 8.0], [0, 8, 4.0], [0, 0, 1]]), 4)
        tensor([[2., 0., 2.],
                [0., 2., 1.],
                [0., 0., 1.]])
    """
    S = torch.diag(torch.tensor([1.0 / stride, 1.0 / stride, 1.0], dtype=K.dtype, device=K.device))
    return S @ K


def _homogeneous(pix: Tensor) -> Tensor:
    return torch.cat([pix, torch.ones_like(pix[..., :1])], dim=-1)


def _apply(M: Tensor, x: Tensor) -> Tensor:
    """``(*, 3, 3) x (*, N, 3) -> (*, N, 3)``."""
    return torch.einsum("...ij,...nj->...ni", M, x)


def project(points: Tensor, K: Tensor) -> Tensor:
    """Project camera-frame points to pixels.

    Args:
        points: ``(*, N, 3)`` points in the camera frame, ``z > 0``.
        K: ``(*, 3, 3)`` intrinsics.

    Returns:
        ``(*, N, 2)`` pixel coordinates.

    Example:
        >>> K = torch.tensor([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
        >>> project(torch.tensor([[0.1, 0.2, 2.0]]), K)
        tensor([[55., 50.]])
    """
    p = _apply(K, points)
    return p[..., :2] / p[..., 2:]


def unproject(pix: Tensor, depth: Tensor, K: Tensor) -> Tensor:
    """Back-project pixels with their z-depth to camera-frame points.

    Args:
        pix: ``(*, N, 2)`` pixel coordinates.
        depth: ``(*, N)`` z-depth.
        K: ``(*, 3, 3)`` intrinsics.

    Returns:
        ``(*, N, 3)`` points with ``z = depth``.

    Example:
        >>> K = torch.tensor([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
        >>> unproject(torch.tensor([[55.0, 50.0]]), torch.tensor([2.0]), K)
        tensor([[0.1000, 0.2000, 2.0000]])
    """
    return _apply(torch.linalg.inv(K), _homogeneous(pix)) * depth.unsqueeze(-1)


def epipoles(K_src: Tensor, src_T_ref: Tensor) -> Tensor:
    """Epipoles in the source images, in homogeneous pixel coordinates.

    The epipole is the image of the reference camera's centre. Its last
    coordinate is 0 when the baseline is parallel to the source image plane
    (the epipole lies at infinity), and the whole vector is 0 for a zero
    baseline (no epipolar geometry).

    Args:
        K_src: ``(*, 3, 3)`` source intrinsics.
        src_T_ref: ``(*, 4, 4)`` reference-to-source transforms.

    Returns:
        ``(*, 3)`` ``K_src @ t``.

    Example:
        >>> K = torch.tensor([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
        >>> T = torch.eye(4); T[:3, 3] = torch.tensor([0.1, 0.0, 1.0])
        >>> epipoles(K, T)
        tensor([60., 40.,  1.])
    """
    return (K_src @ src_T_ref[..., :3, 3:]).squeeze(-1)


def vanishing_points(pix_ref: Tensor, K_ref: Tensor, K_src: Tensor, src_T_ref: Tensor) -> Tensor:
    """Images of the reference rays' points at infinity, homogeneous.

    Args:
        pix_ref: ``(*, N, 2)`` reference pixels.
        K_ref: ``(*, 3, 3)`` reference intrinsics.
        K_src: ``(*, 3, 3)`` source intrinsics.
        src_T_ref: ``(*, 4, 4)`` reference-to-source transforms.

    Returns:
        ``(*, N, 3)`` ``K_src R K_ref^-1 [u, v, 1]``; the last coordinate is
        the rate at which source depth grows with reference depth (<= 0: the
        ray's far end is not in front of the source camera).

    Example:
        >>> K = torch.tensor([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
        >>> T = torch.eye(4); T[:3, 3] = torch.tensor([0.1, 0.0, 0.0])
        >>> vanishing_points(torch.tensor([[50.0, 40.0]]), K, K, T)
        tensor([[50., 40.,  1.]])
    """
    M = K_src @ src_T_ref[..., :3, :3] @ torch.linalg.inv(K_ref)
    return _apply(M, _homogeneous(pix_ref))


class EpipolarLines(NamedTuple):
    """Epipolar lines of reference pixels in a source image.

    All fields broadcast to ``(*, N, ...)``; ``lam`` values are pixels along
    ``direction`` from ``origin``.

    Attributes:
        ray: ``(*, N, 3)`` the paper's ``R K_0^-1 p_r``: the reference ray in
            source-camera axes, scaled so that the point at reference depth
            ``d`` is ``ray * d + t``.
        t: ``(*, 1, 3)`` the reference-to-source translation.
        origin: ``(*, N, 2)`` the line's point closest to the source image centre.
        direction: ``(*, N, 2)`` unit direction of growing reference depth.
        lam_min: ``(*, N)`` start of the positive-depth part (``-inf`` if unbounded).
        lam_max: ``(*, N)`` end of the positive-depth part (``+inf`` if unbounded).
        valid: ``(*, N)`` the line exists and has a positive-depth part.
    """

    ray: Tensor
    t: Tensor
    origin: Tensor
    direction: Tensor
    lam_min: Tensor
    lam_max: Tensor
    valid: Tensor


def epipolar_lines(
    pix_ref: Tensor, K_ref: Tensor, K_src: Tensor, src_T_ref: Tensor, height: int, width: int
) -> EpipolarLines:
    """Epipolar lines, directions and positive-depth segments (Sec. 3.2).

    With ``a = K_src R K_ref^-1 p`` (the vanishing point) and ``b = K_src t``
    (the epipole), both homogeneous, the match at reference depth ``d`` is the
    dehomogenised ``a d + b`` and its source depth is ``a_z d + b_z``. The line
    is ``a x b``; the match moves along ``a_xy b_z - b_xy a_z`` as ``d`` grows,
    from the epipole (if ``b_z > 0``; else from infinity) to the vanishing
    point (if ``a_z > 0``; else to infinity). Lines are degenerate (invalid)
    for a zero baseline or a reference pixel at the epipole of the reference
    image, where the whole ray projects to one point.

    Args:
        pix_ref: ``(*, N, 2)`` reference pixels.
        K_ref: ``(*, 3, 3)`` reference intrinsics.
        K_src: ``(*, 3, 3)`` source intrinsics.
        src_T_ref: ``(*, 4, 4)`` reference-to-source transforms.
        height: source image height (the origin is taken nearest its centre).
        width: source image width.

    Returns:
        :class:`EpipolarLines`.

    Example:
        >>> K = torch.tensor([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
        >>> T = torch.eye(4); T[:3, 3] = torch.tensor([-0.1, 0.0, 0.0])
        >>> lines = epipolar_lines(torch.tensor([[50.0, 40.0]]), K, K, T, 80, 100)
        >>> lines.direction, lines.lam_max, bool(lines.valid[0])
        (tensor([[1., 0.]]), tensor([0.5000]), True)
    """
    R = src_T_ref[..., :3, :3]
    t = src_T_ref[..., :3, 3].unsqueeze(-2)  # (*, 1, 3)
    ray = _apply(R @ torch.linalg.inv(K_ref), _homogeneous(pix_ref))  # (*, N, 3)
    a = _apply(K_src, ray)  # vanishing points
    b = _apply(K_src, t)  # epipole, (*, 1, 3)
    b = b.expand_as(a)
    line = torch.linalg.cross(a, b, dim=-1)
    normal = line[..., :2]
    nrm = normal.norm(dim=-1)
    # A line exists when a and b are not parallel (and b != 0).
    scale = a.norm(dim=-1) * b.norm(dim=-1)
    has_line = nrm > 1e3 * _eps(a) * scale
    nrm_safe = torch.where(has_line, nrm, torch.ones_like(nrm))
    direction = torch.stack([-normal[..., 1], normal[..., 0]], dim=-1) / nrm_safe.unsqueeze(-1)
    centre = torch.tensor([(width - 1) / 2, (height - 1) / 2], dtype=a.dtype, device=a.device)
    # Closest point to the centre: c - (l . [c, 1]) / |n|^2 * n.
    offset = (normal * centre).sum(-1) + line[..., 2]
    origin = centre - (offset / nrm_safe**2).unsqueeze(-1) * normal
    origin = torch.where(has_line.unsqueeze(-1), origin, centre.expand_as(origin))

    inf = torch.full_like(nrm, float("inf"))
    a_z, b_z = a[..., 2], b[..., 2]
    safe_bz = torch.where(b_z > 0, b_z, torch.ones_like(b_z))
    safe_az = torch.where(a_z > 0, a_z, torch.ones_like(a_z))
    lam_e = ((b[..., :2] / safe_bz.unsqueeze(-1) - origin) * direction).sum(-1)
    lam_v = ((a[..., :2] / safe_az.unsqueeze(-1) - origin) * direction).sum(-1)
    lam_min = torch.where(b_z > 0, lam_e, -inf)
    lam_max = torch.where(a_z > 0, lam_v, inf)
    valid = has_line & ((a_z > 0) | (b_z > 0)) & (lam_min < lam_max)
    return EpipolarLines(ray, t, origin, direction, lam_min, lam_max, valid)


def clip_line_to_image(
    origin: Tensor, direction: Tensor, height: int, width: int, margin: float = 0.0
) -> tuple[Tensor, Tensor]:
    """Parameter interval of a line inside the image rectangle (Liang-Barsky).

    The rectangle is the hull of the pixel centres, ``[0, W-1] x [0, H-1]``,
    grown by ``margin`` pixels on every side.

    Args:
        origin: ``(*, 2)`` a point of each line.
        direction: ``(*, 2)`` unit directions.
        height: image height H.
        width: image width W.
        margin: pixels added on each side.

    Returns:
        ``(lam_in, lam_out)``, each ``(*)``; ``lam_in > lam_out`` where the
        line misses the rectangle.

    Example:
        >>> clip_line_to_image(torch.tensor([[5.0, 2.0]]), torch.tensor([[1.0, 0.0]]), 5, 10)
        (tensor([-5.]), tensor([4.]))
    """
    lo = torch.tensor([-margin, -margin], dtype=origin.dtype, device=origin.device)
    hi = torch.tensor(
        [width - 1 + margin, height - 1 + margin], dtype=origin.dtype, device=origin.device
    )
    inf = float("inf")
    moving = direction.abs() > 1e-12
    d_safe = torch.where(moving, direction, torch.ones_like(direction))
    t0 = (lo - origin) / d_safe
    t1 = (hi - origin) / d_safe
    enter = torch.minimum(t0, t1)
    leave = torch.maximum(t0, t1)
    inside = (origin >= lo) & (origin <= hi)
    enter = torch.where(moving, enter, torch.where(inside, -inf, inf))
    leave = torch.where(moving, leave, torch.where(inside, inf, -inf))
    return enter.amax(dim=-1), leave.amin(dim=-1)


def depth_from_match(
    pix_src: Tensor, ray: Tensor, t: Tensor, K_src: Tensor
) -> tuple[Tensor, Tensor]:
    """Reference and source depth of a match on the epipolar line (eq. 3-4).

    With ``p_s = K_src^-1 [u, v, 1]`` and ``p_r = R K_0^-1 p_ref`` (``ray``),
    the x form is used where ``|p_sx p_rz - p_sz p_rx| >= |p_sy p_rz - p_sz
    p_ry|``, i.e. where the epipolar direction (in normalised coordinates) has
    the larger x component, and the y form elsewhere: each is the better
    conditioned one there.

    Args:
        pix_src: ``(*, N, 2)`` matches in the source image.
        ray: ``(*, N, 3)`` ``R K_0^-1 [u, v, 1]`` of the reference pixels.
        t: ``(*, 1, 3)`` or ``(*, N, 3)`` reference-to-source translations.
        K_src: ``(*, 3, 3)`` source intrinsics.

    Returns:
        ``(depth_ref, depth_src)``, each ``(*, N)``. Matches off the line give
        the depth of the line point with the same x (or y) coordinate.

    Example:
        >>> K = torch.tensor([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
        >>> ray = torch.tensor([[0.0, 0.0, 1.0]]); t = torch.tensor([[-0.1, 0.0, 0.0]])
        >>> depth_from_match(torch.tensor([[45.0, 40.0]]), ray, t, K)
        (tensor([2.]), tensor([2.]))
    """
    p_s = _apply(torch.linalg.inv(K_src), _homogeneous(pix_src))
    t = t.expand_as(ray)
    den_x = p_s[..., 0] * ray[..., 2] - p_s[..., 2] * ray[..., 0]
    den_y = p_s[..., 1] * ray[..., 2] - p_s[..., 2] * ray[..., 1]
    use_x = den_x.abs() >= den_y.abs()
    den = torch.where(use_x, den_x, den_y)
    num_r = torch.where(
        use_x,
        t[..., 0] * p_s[..., 2] - t[..., 2] * p_s[..., 0],
        t[..., 1] * p_s[..., 2] - t[..., 2] * p_s[..., 1],
    )
    num_s = torch.where(
        use_x,
        t[..., 0] * ray[..., 2] - t[..., 2] * ray[..., 0],
        t[..., 1] * ray[..., 2] - t[..., 2] * ray[..., 1],
    )
    den = torch.where(den == 0, torch.full_like(den, _eps(den)), den)
    return num_r / den, num_s / den


def match_from_depth(
    depth_ref: Tensor, ray: Tensor, t: Tensor, K_src: Tensor
) -> tuple[Tensor, Tensor]:
    """Project reference points at a given depth into the source image.

    Args:
        depth_ref: ``(*, N)`` reference depths.
        ray: ``(*, N, 3)`` ``R K_0^-1 [u, v, 1]``.
        t: ``(*, 1, 3)`` reference-to-source translations.
        K_src: ``(*, 3, 3)`` source intrinsics.

    Returns:
        ``(pix_src, depth_src)``: ``(*, N, 2)`` matches and ``(*, N)`` source
        depths (the match is meaningful only where ``depth_src > 0``).

    Example:
        >>> K = torch.tensor([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
        >>> ray = torch.tensor([[0.0, 0.0, 1.0]]); t = torch.tensor([[-0.1, 0.0, 0.0]])
        >>> match_from_depth(torch.tensor([2.0]), ray, t, K)
        (tensor([[45., 40.]]), tensor([2.]))
    """
    X = ray * depth_ref.unsqueeze(-1) + t
    z = X[..., 2]
    z_safe = torch.where(z.abs() > 0, z, torch.full_like(z, _eps(z)))
    p = _apply(K_src, X)
    return p[..., :2] / z_safe.unsqueeze(-1), z


def match_from_lam(lam: Tensor, lines: EpipolarLines) -> Tensor:
    """The source pixel ``origin + lam * direction`` of each position along the lines.

    Args:
        lam: ``(*, N)`` positions along the lines, in pixels.
        lines: the :class:`EpipolarLines` (``origin``, ``direction`` ``(*, N, 2)``).

    Returns:
        ``(*, N, 2)`` source pixels.

    Example:
        >>> K = torch.tensor([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
        >>> T = torch.eye(4); T[:3, 3] = torch.tensor([-0.1, 0.0, 0.0])
        >>> lines = epipolar_lines(torch.tensor([[50.0, 40.0]]), K, K, T, 80, 100)
        >>> lines.origin, lines.direction
        (tensor([[49.5000, 40.0000]]), tensor([[1., 0.]]))
        >>> match_from_lam(torch.tensor([-4.5]), lines)
        tensor([[45., 40.]])
    """
    return lines.origin + lam.unsqueeze(-1) * lines.direction


def depth_from_lam(lam: Tensor, lines: EpipolarLines, K_src: Tensor) -> tuple[Tensor, Tensor]:
    """Depths of the match ``origin + lam * direction`` (eq. 3-4).

    Args:
        lam: ``(*, N)`` positions along the lines, in pixels.
        lines: the :class:`EpipolarLines`.
        K_src: ``(*, 3, 3)`` source intrinsics.

    Returns:
        ``(depth_ref, depth_src)``, each ``(*, N)``; both positive for
        ``lam_min < lam < lam_max``.

    Example:
        >>> K = torch.tensor([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
        >>> T = torch.eye(4); T[:3, 3] = torch.tensor([-0.1, 0.0, 0.0])
        >>> lines = epipolar_lines(torch.tensor([[50.0, 40.0]]), K, K, T, 80, 100)
        >>> depth_from_lam(torch.tensor([-4.5]), lines, K)[0]
        tensor([2.])
    """
    return depth_from_match(match_from_lam(lam, lines), lines.ray, lines.t, K_src)


def lam_from_depth(
    depth_ref: Tensor, lines: EpipolarLines, K_src: Tensor, lam_lo: Tensor, lam_hi: Tensor
) -> Tensor:
    """Position along the epipolar line of a reference depth, kept in ``[lam_lo, lam_hi]``.

    The inverse of :func:`depth_from_lam` inside the positive-depth segment.
    A depth whose point lies behind the source camera maps to the end of the
    segment it passed (``lam_hi`` when it is too far, ``lam_lo`` when too
    near), so the result is always finite.

    Args:
        depth_ref: ``(*, N)`` positive reference depths.
        lines: the :class:`EpipolarLines`.
        K_src: ``(*, 3, 3)`` source intrinsics.
        lam_lo: ``(*, N)`` finite lower bound, inside ``(lam_min, lam_max)``.
        lam_hi: ``(*, N)`` finite upper bound, inside ``(lam_min, lam_max)``.

    Returns:
        ``(*, N)`` ``lam``.

    Example:
        >>> K = torch.tensor([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
        >>> T = torch.eye(4); T[:3, 3] = torch.tensor([-0.1, 0.0, 0.0])
        >>> lines = epipolar_lines(torch.tensor([[50.0, 40.0]]), K, K, T, 80, 100)
        >>> lo, hi = torch.tensor([-50.0]), torch.tensor([0.49])
        >>> lam_from_depth(torch.tensor([2.0]), lines, K, lo, hi)
        tensor([-4.5000])
    """
    pix, z = match_from_depth(depth_ref, lines.ray, lines.t, K_src)
    lam = ((pix - lines.origin) * lines.direction).sum(-1)
    behind = torch.where(lines.ray[..., 2] < 0, lam_hi, lam_lo)
    lam = torch.where(z > 0, lam, behind)
    return torch.minimum(torch.maximum(lam, lam_lo), lam_hi)


def fuse_inverse_depth(depths: Tensor, weights: Tensor, dim: int = -2) -> Tensor:
    """Fuse per-source depths as a weighted mean of inverse depth.

    Args:
        depths: ``(*, S, N)`` positive per-source depths (any value where the
            weight is 0).
        weights: ``(*, S, N)`` non-negative weights (e.g. a validity mask or a
            masked softmax).
        dim: the source dimension.

    Returns:
        ``(*, N)`` fused depth; where every weight is 0, the plain mean of
        inverse depth over the sources.

    Example:
        >>> fuse_inverse_depth(torch.tensor([[1.0], [4.0]]), torch.tensor([[1.0], [0.0]]))
        tensor([1.])
    """
    inv = 1.0 / depths.clamp_min(torch.finfo(depths.dtype).tiny)
    wsum = weights.sum(dim)
    fused = (inv * weights).sum(dim) / wsum.clamp_min(torch.finfo(depths.dtype).tiny)
    fused = torch.where(wsum > 0, fused, inv.mean(dim))
    return 1.0 / fused


class InitialDepth(NamedTuple):
    """The range-free initialisation of Sec. 3.2.

    Attributes:
        lines: the :class:`EpipolarLines`, fields ``(*, S, N, ...)``.
        lam_lo: ``(*, S, N)`` start of the visible positive-depth segment.
        lam_hi: ``(*, S, N)`` end of the visible positive-depth segment.
        lam_mid: ``(*, S, N)`` its midpoint, the initial match.
        depth_src: ``(*, S, N)`` reference depth of each source's initial match.
        valid: ``(*, S, N)`` the reference ray is visible in that source.
        depth: ``(*, N)`` fused initial depth ``D_0``.
    """

    lines: EpipolarLines
    lam_lo: Tensor
    lam_hi: Tensor
    lam_mid: Tensor
    depth_src: Tensor
    valid: Tensor
    depth: Tensor


def initial_depth(
    pix_ref: Tensor, K_ref: Tensor, K_src: Tensor, src_T_ref: Tensor, height: int, width: int
) -> InitialDepth:
    """Depth-range-free initial depth (Sec. 3.2, docs/design.md).

    For each reference pixel and source, the segment of the epipolar line
    where ``d_ref > 0`` and ``d_src > 0`` is intersected with the source
    image rectangle; its midpoint is the initial match. Sources where that
    segment is empty are masked out. The per-source depths are fused into
    ``D_0`` by the mean inverse depth over valid sources; a pixel seen by no
    source takes the median of ``D_0`` over the pixels seen (1 if none is).

    Args:
        pix_ref: ``(*, 1, N, 2)`` or ``(N, 2)`` reference pixels.
        K_ref: ``(*, 1, 3, 3)`` reference intrinsics.
        K_src: ``(*, S, 3, 3)`` source intrinsics.
        src_T_ref: ``(*, S, 4, 4)`` reference-to-source transforms.
        height: source image height H.
        width: source image width W.

    Returns:
        :class:`InitialDepth`.

    Example:
        >>> K = torch.tensor([[100.0, 0, 49.5], [0, 100, 39.5], [0, 0, 1]])
        >>> T = torch.eye(4); T[:3, 3] = torch.tensor([-0.1, 0.0, 0.0])
        >>> init = initial_depth(pixel_grid(80, 100), K[None], K[None], T[None], 80, 100)
        >>> init.depth.shape, bool((init.depth > 0).all())
        (torch.Size([8000]), True)

        Column 0 sees its ray in the source only at infinity, so it is masked:

        >>> valid = init.valid.reshape(80, 100)
        >>> valid[:, 0].any().item(), valid[:, 1:].all().item()
        (False, True)
    """
    lines = epipolar_lines(pix_ref, K_ref, K_src, src_T_ref, height, width)
    lam_in, lam_out = clip_line_to_image(lines.origin, lines.direction, height, width)
    lo = torch.maximum(lines.lam_min, lam_in)
    hi = torch.minimum(lines.lam_max, lam_out)
    valid = lines.valid & (hi - lo > 1e-3)
    zero = torch.zeros_like(lo)
    lo = torch.where(valid, lo, zero)
    hi = torch.where(valid, hi, zero)
    mid = 0.5 * (lo + hi)
    d_ref, d_src = depth_from_lam(mid, lines, K_src)
    valid = valid & (d_ref > 0) & (d_src > 0) & torch.isfinite(d_ref) & torch.isfinite(d_src)
    d_ref = torch.where(valid, d_ref, torch.ones_like(d_ref))
    fused = fuse_inverse_depth(d_ref, valid.to(d_ref.dtype), dim=-2)
    seen = valid.any(dim=-2)
    fill = _masked_median(fused, seen)
    fused = torch.where(seen, fused, fill.unsqueeze(-1))
    return InitialDepth(lines, lo, hi, mid, d_ref, valid, fused)


def _masked_median(x: Tensor, mask: Tensor) -> Tensor:
    """Median of ``x (*, N)`` over ``mask``; 1 where the mask is empty."""
    nan = torch.full_like(x, float("nan"))
    med = torch.nanmedian(torch.where(mask, x, nan), dim=-1).values
    return torch.where(torch.isnan(med), torch.ones_like(med), med)


def point_rays(
    pix_ref: Tensor, depth_ref: Tensor, K_ref: Tensor, ref_T_src: Tensor
) -> tuple[Tensor, Tensor]:
    """Unit rays from the reference and a source camera to 3D points, in reference axes.

    Args:
        pix_ref: ``(*, N, 2)`` reference pixels.
        depth_ref: ``(*, N)`` their depths.
        K_ref: ``(*, 3, 3)`` reference intrinsics.
        ref_T_src: ``(*, 4, 4)`` source-to-reference transforms.

    Returns:
        ``(r_0, r_i)``, each ``(*, N, 3)`` unit vectors.

    Example:
        >>> K = torch.eye(3); T = torch.eye(4); T[0, 3] = 1.0
        >>> point_rays(torch.zeros(1, 2), torch.ones(1), K, T)[1]
        tensor([[-0.7071,  0.0000,  0.7071]])
    """
    X = unproject(pix_ref, depth_ref, K_ref)
    centre = ref_T_src[..., :3, 3].unsqueeze(-2)
    r0 = torch.nn.functional.normalize(X, dim=-1)
    ri = torch.nn.functional.normalize(X - centre, dim=-1)
    return r0, ri


def depth_normals(depth: Tensor, K: Tensor) -> Tensor:
    """Unit surface normals of a depth map in its camera's frame, facing the camera.

    Tangents are central differences of the back-projected points where both
    neighbours along a row (column) are valid (depth > 0), one-sided where only
    one is; the normal is their cross product. Where that is undefined (an
    isolated pixel, a degenerate patch) the normal is the unit vector back to
    the camera, so every entry is a unit vector; grazing or noisy patches whose
    cross product points away are flipped to face the camera.

    Args:
        depth: ``(H, W)`` z-depth, ``<= 0`` where unknown.
        K: ``(3, 3)`` intrinsics.

    Returns:
        ``(H, W, 3)`` normals (OpenCV axes: a wall facing the camera is ``(0, 0, -1)``).

    Example:
        >>> K = torch.tensor([[50.0, 0, 15.5], [0, 50, 11.5], [0, 0, 1]])
        >>> depth_normals(torch.full((24, 32), 3.0), K)[5, 7].tolist()
        [0.0, 0.0, -1.0]
    """
    h, w = depth.shape
    rays = unproject(
        pixel_grid(h, w, depth.dtype, depth.device), torch.ones_like(depth).reshape(-1), K
    )
    rays = rays.reshape(h, w, 3)
    X = rays * depth[..., None]
    valid = depth > 0

    def tangent(dim: int) -> tuple[Tensor, Tensor]:
        n = X.shape[dim]
        nxt_X, prv_X = torch.zeros_like(X), torch.zeros_like(X)
        nxt_v, prv_v = torch.zeros_like(valid), torch.zeros_like(valid)
        nxt_X.narrow(dim, 0, n - 1).copy_(X.narrow(dim, 1, n - 1))
        prv_X.narrow(dim, 1, n - 1).copy_(X.narrow(dim, 0, n - 1))
        nxt_v.narrow(dim, 0, n - 1).copy_(valid.narrow(dim, 1, n - 1))
        prv_v.narrow(dim, 1, n - 1).copy_(valid.narrow(dim, 0, n - 1))
        fwd_ok, bwd_ok = (valid & nxt_v)[..., None], (valid & prv_v)[..., None]
        fwd, bwd = nxt_X - X, X - prv_X
        zero = torch.zeros_like(fwd)
        tan = torch.where(
            fwd_ok & bwd_ok,
            0.5 * (fwd + bwd),
            torch.where(fwd_ok, fwd, torch.where(bwd_ok, bwd, zero)),
        )
        return tan, (fwd_ok | bwd_ok)[..., 0]

    du, ok_u = tangent(1)
    dv, ok_v = tangent(0)
    # x right, y down: dv x du points towards the camera for a visible surface.
    n = torch.linalg.cross(dv, du, dim=-1)
    norm = n.norm(dim=-1, keepdim=True)
    ok = ok_u & ok_v & (norm[..., 0] > 0)
    n = n / torch.where(ok[..., None], norm, torch.ones_like(norm))
    to_cam = -rays / rays.norm(dim=-1, keepdim=True)
    n = torch.where(ok[..., None], n, to_cam)
    flip = (n * to_cam).sum(-1, keepdim=True) < 0
    return torch.where(flip, -n, n) + 0.0  # + 0.0: no negative zeros


def _smallest_eigenvector_sym3(c: Tensor) -> tuple[Tensor, Tensor]:
    """Eigenvalues and the smallest eigenvalue's unit eigenvector of symmetric 3x3 matrices.

    Closed form (the trigonometric solution of the characteristic cubic, then
    the largest cross product of two rows of ``C - lambda_min I``): about 30x
    faster than ``torch.linalg.eigh`` on millions of matrices on a CPU.

    Args:
        c: ``(6, *)`` upper triangles ``c00, c01, c02, c11, c12, c22``.

    Returns:
        ``(3, *)`` eigenvalues, ascending, and ``(*, 3)`` eigenvectors (any
        unit vector where the smallest eigenvalue is not simple).
    """
    a00, a01, a02, a11, a12, a22 = c
    q = (a00 + a11 + a22) / 3
    p1 = a01**2 + a02**2 + a12**2
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2 * p1
    p = torch.sqrt(p2 / 6).clamp_min(torch.finfo(c.dtype).tiny)
    b00, b11, b22 = (a00 - q) / p, (a11 - q) / p, (a22 - q) / p
    b01, b02, b12 = a01 / p, a02 / p, a12 / p
    det = b00 * (b11 * b22 - b12**2) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    phi = torch.acos((det / 2).clamp(-1, 1)) / 3
    big = q + 2 * p * torch.cos(phi)
    small = q + 2 * p * torch.cos(phi + 2 * torch.pi / 3)
    mid = 3 * q - big - small
    r0 = torch.stack([a00 - small, a01, a02], -1)
    r1 = torch.stack([a01, a11 - small, a12], -1)
    r2 = torch.stack([a02, a12, a22 - small], -1)
    cands = torch.stack(
        [torch.linalg.cross(r0, r1), torch.linalg.cross(r0, r2), torch.linalg.cross(r1, r2)]
    )
    norms = cands.norm(dim=-1)
    best = norms.argmax(0)
    vec = cands.gather(0, best[None, ..., None].expand(1, *best.shape, 3))[0]
    norm = norms.gather(0, best[None])[0]
    unit = torch.zeros_like(vec)
    unit[..., 2] = 1.0
    vec = torch.where(
        norm[..., None] > 0, vec / norm.clamp_min(torch.finfo(c.dtype).tiny)[..., None], unit
    )
    return torch.stack([small, mid, big]), vec


def plane_fit_normals(
    depth: Tensor,
    K: Tensor,
    window: int = 15,
    step: int = 2,
    max_rel_depth: float = 0.05,
    rows: int = 256,
) -> Tensor:
    """Unit surface normals of a depth map by a plane fit over a window, facing the camera.

    Each pixel's normal is the least-variance direction (the eigenvector of the
    smallest eigenvalue of the scatter matrix) of the back-projected points in
    the ``window x window`` patch around it, taken every ``step`` pixels, whose
    depth agrees with the centre's within ``max_rel_depth``, so that a patch
    across a depth edge fits only its own side. Unlike :func:`depth_normals`'
    central differences, the fit averages out the noise and the blocks of a
    network's depth, which ``colmap stereo_fusion``'s 10 degree normal check
    needs (docs/design.md#normals-for-colmap). Where fewer than three points
    agree, or they lie on a line, the normal is :func:`depth_normals`'; every
    normal is flipped to face the camera.

    Args:
        depth: ``(H, W)`` z-depth, ``<= 0`` where unknown.
        K: ``(3, 3)`` intrinsics.
        window: odd side of the patch in pixels, >= 3.
        step: spacing of the patch's samples in pixels, >= 1 (the samples are
            the offsets ``-r, -r + step, ...`` up to ``r = window // 2``).
        max_rel_depth: relative depth agreement with the centre that a
            sample needs to join the fit, > 0.
        rows: image rows fitted at a time (memory: about ``rows * W * 200``
            bytes); the result does not depend on it.

    Returns:
        ``(H, W, 3)`` normals (OpenCV axes: a wall facing the camera is
        ``(0, 0, -1)``), in ``depth``'s dtype.

    Raises:
        InputError: for other shapes, a window that is even or below 3, a
            step, ``rows`` or ``max_rel_depth`` that is not positive.

    Example:
        >>> K = torch.tensor([[50.0, 0, 15.5], [0, 50, 11.5], [0, 0, 1]])
        >>> plane_fit_normals(torch.full((24, 32), 3.0), K)[5, 7].tolist()
        [0.0, 0.0, -1.0]
    """
    from gdmvs.errors import InputError

    if depth.ndim != 2 or K.shape != (3, 3):
        raise InputError(
            "depth, K", "shapes (H, W) and (3, 3)", f"{tuple(depth.shape)}, {tuple(K.shape)}"
        )
    if window < 3 or window % 2 == 0:
        raise InputError("window", "an odd integer >= 3", repr(window))
    for name, value in (("step", step), ("rows", rows)):
        if value < 1:
            raise InputError(name, "an integer >= 1", repr(value))
    if not max_rel_depth > 0:
        raise InputError("max_rel_depth", "a number > 0", repr(max_rel_depth))
    h, w = depth.shape
    f64 = torch.float64
    d64 = depth.to(f64)
    K64 = K.to(f64)
    rays = unproject(
        pixel_grid(h, w, f64, depth.device), torch.ones(h * w, dtype=f64, device=depth.device), K64
    ).reshape(h, w, 3)
    valid = d64 > 0
    X = (rays * torch.where(valid, d64, 0.0)[..., None]).permute(2, 0, 1)  # (3, H, W)
    r = window // 2
    offsets = range(-r, r + 1, step)
    Xp = torch.nn.functional.pad(X, (r, r, r, r))  # zero depth outside: never joins a fit
    dp = torch.nn.functional.pad(torch.where(valid, d64, 0.0), (r, r, r, r))
    pairs = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]  # the scatter's upper triangle
    out = depth_normals(d64, K64)  # the fallback, overwritten where a plane fits
    for top in range(0, h, rows):
        bot = min(top + rows, h)
        dc, Xc = d64[top:bot], X[:, top:bot]
        sw = torch.zeros_like(dc)
        s1 = torch.zeros_like(Xc)
        s2 = torch.zeros(6, *dc.shape, dtype=f64, device=depth.device)
        for dy in offsets:
            for dx in offsets:
                dn = dp[top + r + dy : bot + r + dy, r + dx : r + dx + w]
                Xn = Xp[:, top + r + dy : bot + r + dy, r + dx : r + dx + w] - Xc  # centred
                wgt = ((dn > 0) & ((dn - dc).abs() <= max_rel_depth * dc)).to(f64)
                sw += wgt
                wX = wgt * Xn
                s1 += wX
                for k, (i, j) in enumerate(pairs):
                    s2[k] += wX[i] * Xn[j]
        n = sw.clamp_min(1)
        mean = s1 / n
        cov = torch.stack([s2[k] / n - mean[i] * mean[j] for k, (i, j) in enumerate(pairs)])
        evals, normal = _smallest_eigenvector_sym3(cov)
        # A plane needs three points off one line: the middle eigenvalue must not vanish.
        ok = valid[top:bot] & (sw >= 3) & (evals[1] > 1e-6 * evals[2])
        out[top:bot] = torch.where(ok[..., None], normal, out[top:bot])
    to_cam = -rays / rays.norm(dim=-1, keepdim=True)
    flip = (out * to_cam).sum(-1, keepdim=True) < 0
    return (torch.where(flip, -out, out) + 0.0).to(depth.dtype)  # + 0.0: no negative zeros
