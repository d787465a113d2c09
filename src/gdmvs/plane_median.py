"""An edge-aware weighted median of the neighbours' planes: the refinement's last step.

Each pixel's inverse depth becomes the weighted median of its neighbours'
planes, each continued to the pixel, over a sparse window; a neighbour's
weight is its colour similarity to the pixel (a joint, or guided, weighted
median: Ma, Li, Wang and Yan, "Constant Time Weighted Median Filtering for
Stereo Matching and Beyond", ICCV 2013, filter the disparity this way after
a winner-take-all search). Continuing the planes makes it exact on any
plane, slanted or not, however the weights fall (a median of the depths
themselves is biased wherever the weights are one-sided on a slanted
surface), and a median of inverse depth commutes with the scene's scale, so
the filter keeps the refinement scale-equivariant. docs/design.md
(the PatchMatch refinement, step 9) gives its measured effect.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from . import geometry as G
from .errors import InputError

__all__ = ["median_offsets", "plane_median"]


def median_offsets(radius: int, step: int, device: torch.device | None = None) -> Tensor:
    """The window's samples: a checkerboard of a ``(2 radius + 1)^2`` grid spaced ``step`` px.

    Args:
        radius: half-size of the grid, in samples.
        step: pixels between neighbouring grid samples.
        device: where the offsets live.

    Returns:
        ``(n, 2)`` long ``(du, dv)`` pixel offsets, the grid's samples whose
        ``(du + dv) / step`` is even (the centre among them), so that radius
        3 and step 2 give 25 samples over 13 x 13 pixels.

    Example:
        >>> median_offsets(1, 2).tolist()
        [[-2, -2], [2, -2], [0, 0], [-2, 2], [2, 2]]
        >>> len(median_offsets(3, 2))
        25
    """
    r = torch.arange(-radius, radius + 1, device=device)
    dv, du = torch.meshgrid(r, r, indexing="ij")
    keep = (du + dv) % 2 == 0
    return torch.stack([du[keep], dv[keep]], dim=-1) * step


def plane_median(
    inv_depth: Tensor,
    normals: Tensor,
    K: Tensor,
    image: Tensor,
    radius: int = 3,
    step: int = 2,
    sigma: float = 0.1,
    chunk: int = 1 << 21,
    vote_weight: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Replace each pixel's plane by the colour-weighted median of its neighbours' planes.

    The plane of neighbour ``j``, continued to pixel ``i``, gives the inverse
    depth ``1/d_j + g_j . (p_i - p_j)``, ``g_j`` the image gradient of that
    plane's inverse depth (exact: the inverse depth of a plane is affine in
    the pixel). A continuation that more than doubles or halves the
    neighbour's own inverse depth (a plane seen almost edge-on) counts as
    the neighbour's inverse depth instead. Weights are ``exp(-|I_j - I_i|^2
    / (2 sigma^2))`` over the image's channels, 0 for samples outside the
    image or whose inverse depth is negative or not finite; the median is
    the smallest value whose cumulative weight reaches half the total, and
    the pixel takes that neighbour's normal with it.

    Args:
        inv_depth: ``(H, W)`` inverse depth (0: a point at infinity); any
            unit, the filter is scale-equivariant. A pixel whose value is
            negative or not finite is left as it is and has no say in its
            neighbours' medians.
        normals: ``(H, W, 3)`` unit plane normals in the camera frame.
        K: ``(3, 3)`` intrinsics in pixels.
        image: ``(C, H, W)`` the guide, e.g. the reference image in [0, 1].
        radius: the window's half-size in samples (:func:`median_offsets`).
        step: pixels between the window's samples.
        sigma: colour scale of the weights, in the image's units.
        chunk: pixels times samples processed at once (rows at a time): bounds
            the memory, not the result.
        vote_weight: ``(H, W)`` non-negative factor on each pixel's vote in
            its neighbours' medians (e.g. falling with its match cost);
            ``None``: 1 everywhere.

    Returns:
        ``(inv_depth, normals)``: ``(H, W)`` and ``(H, W, 3)``, new tensors.

    Raises:
        InputError: bad shapes or values, naming the argument.

    Example:
        >>> K = torch.tensor([[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]])
        >>> inv = torch.full((24, 32), 0.5)
        >>> inv[10, 10] = 5.0  # an outlier on a fronto-parallel plane
        >>> n = torch.tensor([0.0, 0.0, -1.0]).expand(24, 32, 3)
        >>> out, _ = plane_median(inv, n, K, torch.full((3, 24, 32), 0.5))
        >>> float(out[10, 10])
        0.5
    """
    _check(inv_depth, normals, K, image, radius, step, sigma, vote_weight)
    inv_in, normals_in = inv_depth, normals
    H, W = inv_depth.shape
    dt, dev = inv_depth.dtype, inv_depth.device
    K_inv = torch.linalg.inv(K.double()).to(dt)
    pix = G.pixel_grid(H, W, dt, dev).reshape(H, W, 2)
    rays = torch.cat([pix, torch.ones_like(pix[..., :1])], dim=-1) @ K_inv.T
    valid = torch.isfinite(inv_depth) & (inv_depth >= 0) & torch.isfinite(normals).all(-1)
    inv_depth = torch.where(valid, inv_depth, 0)
    normals = torch.where(valid[..., None], normals, 0)
    # inv = n.r / c along the plane n.X = c, so its gradient over the pixel is
    # inv (n . K^-1 e_u) / (n . r); an edge-on plane (n.r = 0) gets none.
    facing = (normals * rays).sum(-1)
    safe = facing.abs() > 1e-6
    scale = torch.where(safe, inv_depth / torch.where(safe, facing, torch.ones_like(facing)), 0)
    grad_u, grad_v = scale * (normals @ K_inv[:, 0]), scale * (normals @ K_inv[:, 1])
    offsets = median_offsets(radius, step, dev)
    p = radius * step
    pad = (p, p, p, p)
    planes = F.pad(torch.stack([inv_depth, grad_u, grad_v])[None], pad, mode="replicate")[0]
    guide = F.pad(image.to(dt)[None], pad, mode="replicate")[0]
    votes = valid.to(dt) if vote_weight is None else valid * vote_weight.to(dt)
    inside = F.pad(votes[None, None], pad)[0, 0]
    out_inv = torch.empty_like(inv_depth)
    out_n = torch.empty_like(normals)
    voted = torch.empty_like(valid)
    rows = max(1, chunk // (W * len(offsets)))
    for r0 in range(0, H, rows):
        r1 = min(H, r0 + rows)
        values, weights = [], []
        centre = guide[:, p + r0 : p + r1, p : p + W]
        for du, dv in offsets.tolist():
            ys, xs = slice(p + r0 + dv, p + r1 + dv), slice(p + du, p + du + W)
            nb = planes[:, ys, xs]
            cont = nb[0] - du * nb[1] - dv * nb[2]
            values.append(torch.where((cont > 0.5 * nb[0]) & (cont < 2 * nb[0]), cont, nb[0]))
            dist = (guide[:, ys, xs] - centre).square().sum(0)
            weights.append(torch.exp(dist * (-0.5 / sigma**2)) * inside[ys, xs])
        vals, order = torch.stack(values, dim=-1).sort(dim=-1)
        cum = torch.stack(weights, dim=-1).gather(-1, order).cumsum(-1)
        # The first sample whose cumulative weight reaches half has a positive weight
        # (the sum only grows there), so it is inside the image; a pixel without
        # votes (all of them weighted 0) keeps its own plane below.
        pick = (cum < 0.5 * cum[..., -1:]).sum(-1, keepdim=True).clamp(max=len(offsets) - 1)
        voted[r0:r1] = cum[..., -1] > 0
        out_inv[r0:r1] = vals.gather(-1, pick)[..., 0]
        chosen = offsets[order.gather(-1, pick)[..., 0]]
        row = torch.arange(r0, r1, device=dev)[:, None] + chosen[..., 1]
        col = torch.arange(W, device=dev)[None, :] + chosen[..., 0]
        out_n[r0:r1] = normals[row.clamp(0, H - 1), col.clamp(0, W - 1)]
    valid = valid & voted
    out_n = torch.where(valid[..., None], out_n, normals_in)
    return torch.where(valid, out_inv, inv_in), out_n


def _check(
    inv_depth: Tensor,
    normals: Tensor,
    K: Tensor,
    image: Tensor,
    radius: int,
    step: int,
    sigma: float,
    vote_weight: Tensor | None = None,
) -> None:
    if inv_depth.ndim != 2 or not inv_depth.is_floating_point():
        raise InputError("inv_depth", "a float (H, W) tensor", str(tuple(inv_depth.shape)))
    H, W = inv_depth.shape
    if tuple(normals.shape) != (H, W, 3):
        raise InputError("normals", f"shape ({H}, {W}, 3)", str(tuple(normals.shape)))
    if tuple(K.shape) != (3, 3):
        raise InputError("K", "shape (3, 3)", str(tuple(K.shape)))
    if image.ndim != 3 or tuple(image.shape[1:]) != (H, W):
        raise InputError("image", f"shape (C, {H}, {W})", str(tuple(image.shape)))
    for name, val in (("radius", radius), ("step", step)):
        if isinstance(val, bool) or not isinstance(val, int) or val < 1:
            raise InputError(name, "an int >= 1", repr(val))
    if not sigma > 0:
        raise InputError("sigma", "a float > 0", repr(sigma))
    if vote_weight is not None:
        if tuple(vote_weight.shape) != (H, W):
            raise InputError("vote_weight", f"shape ({H}, {W})", str(tuple(vote_weight.shape)))
        if not bool((vote_weight >= 0).all()):  # negative or NaN
            raise InputError("vote_weight", "values >= 0", f"min {float(vote_weight.min())}")
