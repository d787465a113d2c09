"""The public entry point: :func:`estimate_depth` and :class:`DepthPredictor`.

Inputs follow docs/conventions.md and are checked before anything runs;
every mistake raises :class:`~gdmvs.errors.InputError` (a ``ValueError``) or
:class:`~gdmvs.errors.InputTypeError` (a ``TypeError``) naming the argument,
the view and what was expected.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from gdmvs.errors import InputError, InputTypeError, check_finite
from gdmvs.geometry import camera_centers, inverse_pose, pixel_grid, transform_points, unproject
from gdmvs.model import GDPoseMVS
from gdmvs.patchmatch import PatchMatchConfig, PatchMatchResult, patchmatch_refine
from gdmvs.sampling import stride_upsample
from gdmvs.weights import load_model

__all__ = [
    "MIN_IMAGE_SIZE",
    "REFINEMENTS",
    "WEAK_BASELINE",
    "ZERO_BASELINE",
    "DepthPredictor",
    "DepthResult",
    "estimate_depth",
    "prepare_inputs",
    "world_points",
]

MIN_IMAGE_SIZE = 32
"""Smallest image side the network accepts (the coarse stage runs at 1/16)."""

ArrayLike = Any  # torch.Tensor or numpy.ndarray; checked at run time

REFINEMENTS = ("patchmatch", None)
"""What ``refine=`` accepts: the PatchMatch refinement, or ``None`` (the network's output)."""


@dataclass(frozen=True)
class DepthResult:
    """Depth of the reference view, at the input resolution.

    Shapes are ``(H, W)`` for single inputs and ``(B, H, W)`` for batches.

    Attributes:
        depth: metric z-depth in the reference camera, in the unit of the
            poses' translations; positive and finite everywhere.
        confidence: in [0, 1]. Without refinement, the network's estimate
            that the depth is within 5% (in inverse depth); refined,
            ``1 - cost`` (the photometric cost, ``1 - NCC``) where the
            refinement matched the pixel, the network's confidence where the
            window had no texture (the network's depth is kept there) and 0
            where no source sees the pixel's point (its depth was filled in).
        iterations: when asked for, the network's depth after every
            iteration, coarse then fine, each upsampled to the input
            resolution (the last is what the refinement starts from); else
            empty.
        scale: the scene scale (mean reference-source baseline) the network
            ran in, ``()`` or ``(B,)``.
        seen: bool, ``True`` where some source sees the pixel's match; elsewhere
            the depth is a fill-in that no source supports.
        normals: with ``refine="patchmatch"``, ``(H, W, 3)`` / ``(B, H, W, 3)``
            unit surface normals in the reference camera's frame (OpenCV axes),
            facing the camera; else ``None``.
    """

    depth: Tensor
    confidence: Tensor
    iterations: tuple[Tensor, ...]
    scale: Tensor
    seen: Tensor | None = None
    normals: Tensor | None = None

    def to_numpy(self) -> dict[str, np.ndarray]:
        """The result as float32 numpy arrays (on the CPU).

        Returns:
            ``depth`` and ``confidence`` ``(H, W)`` / ``(B, H, W)``, ``scale``,
            ``seen`` (bool), ``normals`` when refined, and, when iterations
            were asked for, ``iterations`` stacked as ``(T, H, W)`` /
            ``(T, B, H, W)``.
        """
        out = {
            "depth": self.depth.detach().float().cpu().numpy(),
            "confidence": self.confidence.detach().float().cpu().numpy(),
            "scale": self.scale.detach().float().cpu().numpy(),
        }
        if self.seen is not None:
            out["seen"] = self.seen.detach().cpu().numpy()
        if self.normals is not None:
            out["normals"] = self.normals.detach().float().cpu().numpy()
        if self.iterations:
            out["iterations"] = torch.stack(self.iterations).detach().float().cpu().numpy()
        return out


def world_points(
    depth: ArrayLike,
    K: ArrayLike,
    pose: ArrayLike,
    image: ArrayLike | None = None,
    mask: ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """The 3D points of a depth map in world coordinates, and their colours.

    Args:
        depth: ``(H, W)`` z-depth of the reference view (e.g. ``result.depth``).
        K: ``(3, 3)`` its intrinsics.
        pose: its ``(4, 4)`` or ``(3, 4)`` world-to-camera pose.
        image: optional ``(H, W, 3)`` uint8 or ``(3, H, W)`` float image for colours.
        mask: optional ``(H, W)`` bool, the pixels to keep (default: all with
            finite positive depth).

    Returns:
        ``(points (N, 3) float64, colours (N, 3) uint8 or None)``, row-major over
        the kept pixels.

    Example:
        >>> K = np.array([[10.0, 0, 1.5], [0, 10.0, 1.5], [0, 0, 1]])
        >>> pts, _ = world_points(np.full((4, 4), 2.0), K, np.eye(4))
        >>> pts.shape, float(pts[:, 2].max())
        ((16, 3), 2.0)
    """
    d = _to_tensor(depth, "depth").detach().double().cpu()
    if d.ndim != 2:
        raise InputError("depth", "a depth map (H, W)", f"shape {tuple(d.shape)}")
    H, W = d.shape
    Km = _matrices(K, "K", 3, 1, 1)[0, 0]
    pt = _to_tensor(pose, "pose")
    Pm = _matrices(pt[None] if pt.ndim == 2 else pt, "pose", 4, 1, 1)
    keep = torch.isfinite(d) & (d > 0)
    if mask is not None:
        m = _to_tensor(mask, "mask").cpu()
        if tuple(m.shape) != (H, W):
            raise InputError("mask", f"shape ({H}, {W})", f"shape {tuple(m.shape)}")
        keep &= m.bool()
    pix = pixel_grid(H, W, torch.float64)[keep.reshape(-1)]
    cam = unproject(pix, d.reshape(-1)[keep.reshape(-1)], Km)
    world = transform_points(inverse_pose(Pm[0, 0]), cam)
    colours = None
    if image is not None:
        img = _image(image, "image", None, batched=False)[0]  # (3, H, W) float
        if tuple(img.shape[1:]) != (H, W):
            raise InputError("image", f"the depth map's size {H}x{W}", f"{tuple(img.shape[1:])}")
        rgb = img.permute(1, 2, 0).reshape(-1, 3)[keep.reshape(-1).to(img.device)]
        colours = (rgb * 255).round().clamp(0, 255).to(torch.uint8).cpu().numpy()
    return world.numpy(), colours


def _pil_to_array(x: object, arg: str, view: int | None) -> np.ndarray | None:
    """A PIL image as ``(H, W, 3)`` uint8, by the rule in docs/api.md; None if not PIL."""
    mod = type(x).__module__
    if not mod.startswith("PIL."):
        return None
    mode = getattr(x, "mode", "")
    if mode in ("RGB", "RGBA", "RGBX", "L", "LA", "P", "PA", "CMYK", "YCbCr", "1"):
        # Alpha is dropped, greyscale and palette images are replicated to RGB.
        return np.asarray(x.convert("RGB"))  # type: ignore[attr-defined]
    raise InputError(
        arg,
        "a colour or greyscale 8-bit image (PIL modes RGB, RGBA, L, LA, P, ...)",
        f"PIL mode {mode!r}; convert it first, e.g. to 8-bit RGB",
        view,
    )


def _to_tensor(x: object, arg: str, view: int | None = None) -> Tensor:
    if isinstance(x, Tensor):
        return x
    if isinstance(x, np.ndarray):
        if x.dtype == object or not (np.issubdtype(x.dtype, np.number) or x.dtype == bool):
            raise InputTypeError(arg, "a numeric array", x, view)
        # A copy when read-only (torch warns on non-writable arrays) or strided.
        return torch.from_numpy(np.array(x) if not x.flags.writeable else np.ascontiguousarray(x))
    if isinstance(x, str | os.PathLike):
        raise InputTypeError(
            arg,
            "an image array (torch or numpy), not a path: load it first with gdmvs.io.load_image",
            x,
            view,
        )
    raise InputTypeError(arg, "a torch.Tensor or numpy.ndarray", x, view)


def _image(x: object, arg: str, view: int | None, batched: bool) -> Tensor:
    """One image (or a batch of images) as float ``(B, 3, H, W)`` in [0, 1]."""
    pil = _pil_to_array(x, arg, view)
    if pil is not None:
        x = pil
    is_numpy = isinstance(x, np.ndarray)
    t = _to_tensor(x, arg, view)
    want = 4 if batched else 3
    layout = (
        ("(B, H, W, 3)" if batched else "(H, W, 3)")
        if is_numpy
        else ("(B, 3, H, W)" if batched else "(3, H, W)")
    )
    if t.ndim != want:
        raise InputError(arg, f"an image of shape {layout}", f"shape {tuple(t.shape)}", view)
    if not batched:
        t = t[None]
    if is_numpy:
        t = t.permute(0, 3, 1, 2)
    channels = t.shape[1]
    if channels != 3:
        raise InputError(arg, f"3 colour channels in layout {layout}", f"{channels}", view)
    if t.dtype == torch.uint8:
        return t.float() / 255.0
    if not t.is_floating_point():
        raise InputError(arg, "uint8 or floating values", f"dtype {t.dtype}", view)
    t = t.float()
    check_finite(t, arg if view is None else f"{arg}[{view}]")
    lo, hi = float(t.min()), float(t.max())
    if lo < -1e-3 or hi > 1 + 1e-3:
        raise InputError(
            arg,
            "floating values in [0, 1] (or uint8 0..255)",
            f"values in [{lo:.3g}, {hi:.3g}]",
            view,
        )
    return t.clamp(0, 1)


def _sources(srcs: object, batched: bool) -> list[Tensor]:
    if isinstance(srcs, Tensor | np.ndarray):
        t = srcs
        want = 5 if batched else 4
        if t.ndim != want:
            layout = "(B, S, 3, H, W)" if batched else "(S, 3, H, W)"
            if isinstance(srcs, np.ndarray):
                layout = "(B, S, H, W, 3)" if batched else "(S, H, W, 3)"
            raise InputError(
                "srcs", f"a stack of source images {layout} or a list", f"shape {tuple(t.shape)}"
            )
        items: list[object] = [t[:, i] for i in range(t.shape[1])] if batched else list(t)
    elif isinstance(srcs, Sequence) and not isinstance(srcs, str | bytes):
        items = list(srcs)
    else:
        raise InputTypeError("srcs", "a list of source images or a stacked array", srcs)
    if not items:
        raise InputError("srcs", "at least one source image", "none")
    return [_image(x, "srcs", i, batched) for i, x in enumerate(items)]


def _matrices(x: object, arg: str, n: int, views: int, batch: int, batched: bool = False) -> Tensor:
    """K or poses as float64 ``(B, V, n, n)`` on the CPU (checks never touch a GPU).

    ``K`` may be ``(3, 3)`` (shared by every view), ``(V, 3, 3)`` (unbatched
    calls) or ``(B, V, 3, 3)``; a batched call never takes a 3-D ``K``, since
    ``(V, 3, 3)`` and a kornia-style ``(B, 3, 3)`` look alike. Poses may be
    ``(V, 4, 4)`` (shared by the batch) or ``(B, V, 4, 4)``, and any of them
    ``3 x 4`` ``[R | t]`` instead of ``4 x 4``.
    """
    t = _to_tensor(x, arg)
    if not t.is_floating_point() and t.dtype not in (torch.int32, torch.int64):
        raise InputError(arg, "floating values", f"dtype {t.dtype}")
    t = t.detach().to("cpu", torch.float64)
    shape = tuple(t.shape)
    if n == 4 and t.ndim >= 2 and shape[-2:] == (3, 4):
        bottom = t.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(*shape[:-2], 1, 4)
        t = torch.cat([t, bottom], dim=-2)
    if t.ndim < 2 or tuple(t.shape[-2:]) != (n, n):
        extra = " or (..., 3, 4)" if n == 4 else ""
        raise InputError(arg, f"matrices of shape (..., {n}, {n}){extra}", f"shape {shape}")
    if arg == "K" and batched and t.ndim == 3:
        raise InputError(
            arg,
            f"for a batch, (3, 3) shared or (B, V, 3, 3) per view (B={batch}, V={views}); "
            "(V, 3, 3) and kornia's (B, 3, 3) are ambiguous: expand one of them",
            f"shape {shape}",
        )
    if t.ndim == 2 and arg == "K":
        t = t.expand(views, n, n)
    if t.ndim == 3:
        t = t.expand(batch, *t.shape)
    if t.ndim != 4:
        raise InputError(
            arg, f"shape ({n}, {n}), (V, {n}, {n}) or (B, V, {n}, {n})", f"shape {shape}"
        )
    if t.shape[1] != views:
        raise InputError(
            arg,
            f"one matrix per view ({views} = 1 reference + {views - 1} sources)",
            f"{t.shape[1]}",
        )
    if t.shape[0] != batch:
        raise InputError(arg, f"batch size {batch} as the images", f"{t.shape[0]}")
    check_finite(t.transpose(0, 1), arg, view_dim=0)
    return t


def _check_intrinsics(K: Tensor) -> None:
    for v in range(K.shape[1]):
        k = K[:, v]
        if not torch.allclose(k[:, 2], k.new_tensor([0.0, 0.0, 1.0]).expand(k.shape[0], 3)):
            raise InputError("K", "a last row of 0 0 1", str(k[0, 2].tolist()), v)
        if bool((k[:, 0, 0] <= 0).any() or (k[:, 1, 1] <= 0).any()):
            raise InputError(
                "K",
                "an invertible intrinsic matrix with fx > 0 and fy > 0",
                f"fx, fy = {k[0, 0, 0].item():g}, {k[0, 1, 1].item():g}",
                v,
            )


def _check_poses(P: Tensor) -> None:
    bottom = P.new_tensor([0.0, 0.0, 0.0, 1.0])
    eye = torch.eye(3, dtype=P.dtype, device=P.device)
    for v in range(P.shape[1]):
        p = P[:, v]
        if not torch.allclose(p[:, 3], bottom.expand(p.shape[0], 4), atol=1e-6):
            raise InputError(
                "poses",
                "4x4 world-to-camera matrices with bottom row 0 0 0 1",
                str(p[0, 3].tolist()),
                v,
            )
        R = p[:, :3, :3]
        err = float((R @ R.transpose(-1, -2) - eye).abs().max())
        if err > 1e-3:
            raise InputError(
                "poses", "a rotation block R with R R^T = I", f"max |R R^T - I| = {err:.3g}", v
            )
        det = torch.linalg.det(R)
        if bool((det < 0).any()):
            raise InputError(
                "poses",
                "a rotation with det(R) = +1",
                f"det(R) = {float(det.min()):.3g} (a reflection)",
                v,
            )


WEAK_BASELINE = 0.05
"""A source whose baseline is below this fraction of the largest is dropped.

Measured on 3 held-out scenes with source 4 rendered beside the reference
at a fraction ``r`` of the longest baseline (issue 18): the network's AbsRel
was 0.40 (r = 1e-3), 0.57 (2e-3), 0.39 (5e-3), 0.21 (1e-2), 0.123 (2e-2),
0.108 (5e-2) and 0.101 (0.1) against 0.108 without that source; refined
0.35, 0.37, 0.24, 0.15, 0.105, 0.099, 0.101. Below 5% such a source costs
more than it brings (docs/api.md)."""

ZERO_BASELINE = WEAK_BASELINE
"""The former name of :data:`WEAK_BASELINE` (1e-3 until this release), kept for old imports."""


def _useful_sources(P: Tensor) -> list[int]:
    """Indices (1-based views) of the sources that add depth information.

    Baselines are judged relative to the rig, never by an exact zero: a
    source whose baseline is below :data:`WEAK_BASELINE` times the largest in
    its batch item is dropped with a warning (its matches carry a twentieth of
    the depth resolution or less, and the network's depth was measured worse
    with such a source than without it). Poses are float64 and
    already expressed in the reference camera's frame (see ``prepare_inputs``),
    so a large world offset does not swamp a small baseline.

    Raises:
        InputError: when every source of a batch item sits at the reference's centre.
    """
    C = camera_centers(P)
    baselines = (C[:, 1:] - C[:, :1]).norm(dim=-1)  # (B, S)
    longest = baselines.amax(dim=1, keepdim=True)
    span = C.norm(dim=-1).amax(dim=1, keepdim=True)  # centres' extent, for an absolute floor
    dead = (longest <= 1e-12 * span.clamp_min(1.0)).squeeze(1)
    if bool(dead.any()):
        raise InputError(
            "poses",
            "at least one source camera centre away from the reference's "
            "(pure rotation has no depth)",
            "every source at zero baseline"
            + (f" in batch item {int(dead.nonzero()[0])}" if P.shape[0] > 1 else ""),
        )
    weak = baselines < WEAK_BASELINE * longest  # (B, S)
    keep = [v + 1 for v in range(P.shape[1] - 1) if not bool(weak[:, v].all())]
    weak_kept = weak[:, [k - 1 for k in keep]]  # weak in some batch items only
    if bool(weak_kept.any()):
        v = int(weak_kept.any(0).nonzero()[0])
        raise InputError(
            "poses",
            "each source away from the reference in every batch item, or in none",
            f"a near-zero baseline in some batch items only (source {keep[v] - 1})",
        )
    dropped = [v for v in range(1, P.shape[1]) if v not in keep]
    if dropped:
        warnings.warn(
            f"gdmvs: dropping source(s) {[v - 1 for v in dropped]}: baseline below "
            f"{WEAK_BASELINE:g} x the longest, where a source costs more depth than it adds",
            stacklevel=4,
        )
    return keep


def _in_reference_frame(P: Tensor) -> Tensor:
    """Poses re-expressed with the reference camera as the world (float64).

    The reference depth does not depend on the world frame, and the network
    computes relative poses in float32: moving the origin to the reference
    camera first keeps a small baseline exact under a large world offset.
    """
    return P @ inverse_pose(P[:, :1])


def prepare_inputs(
    ref: ArrayLike, srcs: ArrayLike, K: ArrayLike, poses: ArrayLike
) -> tuple[Tensor, Tensor, Tensor, bool]:
    """Check and convert user inputs to the network's batched float tensors.

    Args:
        ref: reference image: torch ``(3, H, W)`` / ``(B, 3, H, W)``, float in
            [0, 1] or ``uint8``; numpy ``(H, W, 3)`` / ``(B, H, W, 3)``,
            ``uint8`` or float in [0, 1]; or a PIL image (docs/api.md says
            which modes).
        srcs: a list of source images like ``ref``, or one stacked array.
        K: ``(3, 3)`` shared, ``(V, 3, 3)`` or ``(B, V, 3, 3)`` intrinsics in pixels.
        poses: ``(V, 4, 4)`` or ``(B, V, 4, 4)`` world-to-camera poses, or
            ``3 x 4`` ``[R | t]`` matrices in the same layouts.

    Returns:
        ``(images (B, V, 3, H, W), K (B, V, 3, 3), poses (B, V, 4, 4), batched)``,
        float32 on the CPU (or the inputs' device).

    Raises:
        InputError: a bad value, shape or camera, naming the argument and view.
        InputTypeError: a path, list or other non-array where an array belongs.

    Example:
        >>> import numpy as np
        >>> ref = np.zeros((48, 64, 3), np.uint8)
        >>> K = np.array([[50.0, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])
        >>> poses = np.stack([np.eye(4), np.eye(4)]); poses[1, 0, 3] = -0.1
        >>> images, K_b, P_b, batched = prepare_inputs(ref, [ref], K, poses)
        >>> tuple(images.shape), tuple(K_b.shape), batched
        ((1, 2, 3, 48, 64), (1, 2, 3, 3), False)
        >>> prepare_inputs(ref, [ref[:, :, :1]], K, poses)
        Traceback (most recent call last):
        ...
        gdmvs.errors.InputError: srcs[0]: expected 3 colour channels in layout (H, W, 3), got 1
    """
    batched = (isinstance(ref, Tensor) and ref.ndim == 4) or (
        isinstance(ref, np.ndarray) and ref.ndim == 4
    )
    r = _image(ref, "ref", None, batched)
    s = _sources(srcs, batched)
    B, _, H, W = r.shape
    for i, x in enumerate(s):
        if x.shape != r.shape:
            raise InputError(
                "srcs",
                f"the reference's shape (B={B}, H={H}, W={W})",
                f"(B={x.shape[0]}, H={x.shape[2]}, W={x.shape[3]})",
                i,
            )
    if min(H, W) < MIN_IMAGE_SIZE:
        raise InputError(
            "ref", f"images of at least {MIN_IMAGE_SIZE}x{MIN_IMAGE_SIZE} pixels", f"{H}x{W}"
        )
    V = 1 + len(s)
    Kt = _matrices(K, "K", 3, V, B, batched)
    Pt = _matrices(poses, "poses", 4, V, B, batched)
    _check_intrinsics(Kt)
    _check_poses(Pt)
    Pt = _in_reference_frame(Pt)
    keep = _useful_sources(Pt)
    if len(keep) < V - 1:
        s = [s[v - 1] for v in keep]
        Kt, Pt = Kt[:, [0, *keep]], Pt[:, [0, *keep]]
    images = torch.stack([r, *s], dim=1)
    return images, Kt.float().to(images.device), Pt.float().to(images.device), batched


class DepthPredictor:
    """Load a model once and estimate depth for many scenes.

    Args:
        weights: a gdmvs ``.safetensors`` file; ``None`` uses the bundled weights.
        model: an already built :class:`GDPoseMVS` (instead of ``weights``).
        device: ``"cpu"``, ``"cuda"``, ``"cuda:1"``...; default: the model's
            device, else CPU.

    Example:
        >>> from gdmvs.config import preset
        >>> pred = DepthPredictor(model=GDPoseMVS(preset("small")))
        >>> pred.device
        device(type='cpu')
    """

    def __init__(
        self,
        weights: str | os.PathLike[str] | None = None,
        model: GDPoseMVS | None = None,
        device: str | torch.device | None = None,
    ) -> None:
        if model is not None and weights is not None:
            raise InputError("weights", "either weights or model, not both", "both")
        if model is not None and not isinstance(model, GDPoseMVS):
            raise InputTypeError("model", "a gdmvs.GDPoseMVS", model)
        if weights is not None and not isinstance(weights, str | os.PathLike):
            raise InputTypeError("weights", "a path to a .safetensors file", weights)
        if model is None:
            model = load_model(weights)
        if device is None:
            device = next(model.parameters()).device
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise InputError("device", "an available device", "cuda, but torch sees no CUDA device")
        self.model = model.to(self.device)

    def __call__(
        self,
        ref: ArrayLike,
        srcs: ArrayLike,
        K: ArrayLike,
        poses: ArrayLike,
        *,
        iters: tuple[int, int] | None = None,
        return_iterations: bool = False,
        dtype: torch.dtype = torch.float32,
        refine: str | None = "patchmatch",
        patchmatch: PatchMatchConfig | None = None,
    ) -> DepthResult:
        """Estimate the reference depth; see :func:`estimate_depth`."""
        _check_refine(refine, patchmatch)
        images, Kt, Pt, batched = prepare_inputs(ref, srcs, K, poses)
        if iters is not None and (len(iters) != 2 or min(iters) < 0):
            raise InputError("iters", "(coarse, fine) iteration counts, each >= 0", str(iters))
        _check_dtype(dtype, self.device)
        was_training = self.model.training
        self.model.eval()
        try:
            with (
                torch.inference_mode(),
                torch.autocast(self.device.type, dtype=dtype, enabled=dtype != torch.float32),
            ):
                out = self.model(
                    images.to(self.device),
                    Kt.to(self.device),
                    Pt.to(self.device),
                    iters=iters,
                    return_all=return_iterations,
                )
        finally:
            self.model.train(was_training)
        H, W = images.shape[-2:]
        its: tuple[Tensor, ...] = ()
        if return_iterations:
            ups = [
                1.0 / stride_upsample(1.0 / d[:, None], 4, size=(H, W))[:, 0]
                for d in out.coarse_depths
            ]
            its = tuple(ups + list(out.fine_depths))
        depth, conf, scale, seen = out.depth.float(), out.confidence.float(), out.scale, out.seen
        its = tuple(d.float() for d in its)
        assert seen is not None
        normals = None
        if refine == "patchmatch":
            depth, conf, seen, normals = _refine(
                images.to(self.device),
                Kt.to(self.device),
                Pt.to(self.device),
                depth,
                conf,
                patchmatch,
            )
        if not batched:
            depth, conf, scale, seen = depth[0], conf[0], scale[0], seen[0]
            normals = None if normals is None else normals[0]
            its = tuple(d[0] for d in its)
        return DepthResult(
            depth=depth, confidence=conf, iterations=its, scale=scale, seen=seen, normals=normals
        )


def _check_refine(refine: object, patchmatch: object) -> None:
    if refine not in REFINEMENTS:
        raise InputError("refine", "'patchmatch' or None", repr(refine))
    if patchmatch is not None and not isinstance(patchmatch, PatchMatchConfig):
        raise InputTypeError(
            "patchmatch", "a gdmvs.patchmatch.PatchMatchConfig or None", patchmatch
        )
    if patchmatch is not None and refine is None:
        raise InputError("patchmatch", "no settings when refine=None", "a PatchMatchConfig")


def _refined_confidence(result: PatchMatchResult, network_confidence: Tensor) -> Tensor:
    """A refined result's ``(H, W)`` confidence (docs/api.md, ``DepthResult``).

    ``1 - cost`` where the refinement matched, the network's where the window
    had no texture, 0 where no source sees the pixel or its match was a
    speckle (both filled from their neighbours).
    """
    filled = result.hidden | result.speckle
    unmatched = torch.where(filled, torch.zeros_like(network_confidence), network_confidence)
    return torch.where(result.matched, (1.0 - result.cost).clamp(0.0, 1.0), unmatched)


def _refine(
    images: Tensor,
    K: Tensor,
    poses: Tensor,
    depth: Tensor,
    confidence: Tensor,
    config: PatchMatchConfig | None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The PatchMatch refinement of each batch item (docs/design.md); float32 throughout.

    Returns the refined ``depth``, ``confidence`` and ``seen`` ``(B, H, W)``
    and ``normals`` ``(B, H, W, 3)`` (see :class:`DepthResult`).
    """
    with torch.autocast(images.device.type, enabled=False):
        outs = [
            patchmatch_refine(images[b], K[b], poses[b], depth[b], confidence[b], config)
            for b in range(images.shape[0])
        ]
        conf = torch.stack(
            [_refined_confidence(r, c) for r, c in zip(outs, confidence, strict=True)]
        )
        seen = torch.stack([~r.hidden for r in outs])
    return torch.stack([r.depth for r in outs]), conf, seen, torch.stack([r.normals for r in outs])


def _check_dtype(dtype: object, device: torch.device) -> None:
    allowed = [torch.float32, torch.bfloat16] + ([torch.float16] if device.type == "cuda" else [])
    if dtype not in allowed:
        names = ", ".join(str(d).removeprefix("torch.") for d in allowed)
        raise InputError("dtype", f"one of {names} on {device.type}", str(dtype))


def estimate_depth(
    ref: ArrayLike,
    srcs: ArrayLike,
    K: ArrayLike,
    poses: ArrayLike,
    *,
    weights: str | os.PathLike[str] | None = None,
    model: GDPoseMVS | None = None,
    iters: tuple[int, int] | None = None,
    device: str | torch.device | None = None,
    return_iterations: bool = False,
    dtype: torch.dtype = torch.float32,
    refine: str | None = "patchmatch",
    patchmatch: PatchMatchConfig | None = None,
) -> DepthResult:
    """Estimate the metric depth of a reference view from calibrated source views.

    No depth range, near/far plane or scene bound is needed or accepted: the
    search range along each epipolar line comes from the cameras alone, and
    translations are normalised by the mean baseline, so multiplying every
    translation by ``s`` multiplies the depth by ``s``.

    Args:
        ref: reference image: torch ``(3, H, W)`` / ``(B, 3, H, W)``, float in
            [0, 1] or ``uint8``; numpy ``(H, W, 3)`` / ``(B, H, W, 3)``,
            ``uint8`` or float in [0, 1]; or a PIL image (RGB; RGBA loses its
            alpha, greyscale and palette images become RGB; docs/api.md).
        srcs: source images like ``ref``: a list, or one stacked array
            (``(S, 3, H, W)`` torch, ``(S, H, W, 3)`` numpy; with a leading ``B``
            when batched).
        K: intrinsics in pixels, ``(3, 3)`` shared or ``(V, 3, 3)`` / ``(B, V, 3, 3)``
            per view (reference first); pixel centres at integer coordinates.
        poses: world-to-camera ``(V, 4, 4)`` / ``(B, V, 4, 4)``, or ``3 x 4``
            ``[R | t]`` in the same layouts (COLMAP's ``cam_from_world``),
            OpenCV axes; :func:`gdmvs.geometry.world_to_camera` converts
            camera-to-world or OpenGL poses.
        weights: a gdmvs ``.safetensors`` file; ``None`` uses the bundled weights.
        model: a :class:`GDPoseMVS` to use instead of loading weights.
        iters: ``(coarse, fine)`` iterations; default the model's (8, 2).
        device: where to run (``"cuda"`` if asked, else the model's device or CPU).
        return_iterations: also return every iteration's depth.
        dtype: the networks' precision: ``torch.float32``, ``torch.bfloat16``
            (CPU or CUDA) or ``torch.float16`` (CUDA only), by autocast. The
            geometry, the sampling positions, the cost sampling and the
            fusion of the sources stay float32, and so do the results
            (docs/performance.md has the accuracy and speed of each).
        refine: ``"patchmatch"`` (default): the network's depth seeds a
            range-free, full-resolution PatchMatch refinement
            (:mod:`gdmvs.patchmatch`, docs/design.md), which also gives
            ``normals``; ``None``: the network's output as it is (the paper's).
        patchmatch: the refinement's settings; default ``PatchMatchConfig()``.

    Returns:
        :class:`DepthResult` (float32), on ``device``; inputs are never modified.

    Raises:
        InputError: bad shapes, values or cameras (the message names the
            argument, the view and what was expected).
        InputTypeError: a path or other non-array where an array belongs.
        WeightsError: the weights file cannot be used.

    Example:
        >>> import torch
        >>> from gdmvs.config import preset
        >>> from gdmvs.data.synthetic import render_scene
        >>> s = render_scene(0, 48, 64, num_views=3)
        >>> net = GDPoseMVS(preset("small"))
        >>> res = estimate_depth(s.images[0], s.images[1:], s.K, s.poses, model=net)
        >>> tuple(res.depth.shape), bool((res.depth > 0).all())
        ((48, 64), True)

    For repeated calls, load the model once with :class:`DepthPredictor`.
    """
    predictor = DepthPredictor(weights=weights, model=model, device=device)
    return predictor(
        ref,
        srcs,
        K,
        poses,
        iters=iters,
        return_iterations=return_iterations,
        dtype=dtype,
        refine=refine,
        patchmatch=patchmatch,
    )
