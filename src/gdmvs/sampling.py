"""Epipolar cost sampling (paper eq. 5): a parameter-free lookup built once per stage."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "CHUNK_BYTES",
    "EpipolarCost",
    "correlate_along",
    "epipolar_search",
    "feature_pyramid",
    "stride_nearest",
    "stride_upsample",
]


def feature_pyramid(features: Tensor, levels: int) -> list[Tensor]:
    """Average-pooled pyramid, level ``l`` at ``1 / 2^l`` of the input.

    Args:
        features: ``(B, C, H, W)``.
        levels: number of levels L (level 0 is the input).

    Returns:
        ``L`` tensors ``(B, C, H / 2^l, W / 2^l)`` (sizes floored).

    Example:
        >>> [tuple(f.shape) for f in feature_pyramid(torch.rand(1, 2, 8, 12), 3)]
        [(1, 2, 8, 12), (1, 2, 4, 6), (1, 2, 2, 3)]
    """
    out = [features]
    for _ in range(levels - 1):
        out.append(F.avg_pool2d(out[-1], 2, stride=2, ceil_mode=True))
    return out


def _sample_at(feats: Tensor, pix: Tensor, stride: int) -> Tensor:
    """Bilinear samples of a feature map at stage-pixel positions, zeros outside.

    Pixel centres at integers: stage pixel ``u`` is ``(u + 0.5) / s - 0.5`` on
    a map at ``1 / s`` of the stage (a pyramid level), whose
    ``align_corners=False`` coordinate is ``2 (u + 0.5) / (s W_l) - 1``.
    Positions stay float32 (bf16 would move them by up to a pixel), so the
    features are sampled in float32 too.

    Args:
        feats: ``(B, C, h_l, w_l)``.
        pix: ``(B, N, M, 2)`` positions in stage pixels.
        stride: the map's stride relative to the stage, ``s``.

    Returns:
        ``(B, C, N, M)`` float32.
    """
    hl, wl = feats.shape[-2:]
    size = torch.tensor([wl * stride, hl * stride], dtype=torch.float32, device=feats.device)
    grid = 2 * (pix.float() + 0.5) / size - 1
    return F.grid_sample(
        feats.float(), grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )


CHUNK_BYTES = 1 << 24
"""At inference, the most bytes of sampled features one step of :func:`correlate_along` holds."""


def correlate_along(ref: Tensor, src: Tensor, pix: Tensor, stride: int) -> Tensor:
    """Dot products of reference features with source features sampled at positions.

    ``out[b, s, n, m] = sum_c ref[b, c, n] src_s(pix[b, s, n, m])[c] / C``,
    with bilinear samples in float32 (:func:`_sample_at`). Without autograd
    (inference) the pixels go in chunks, so the ``(B S, C, n, M)`` samples
    stay within :data:`CHUNK_BYTES`; with it, all at once.

    Args:
        ref: ``(B, C, N)`` reference features.
        src: ``(B S, C, h_l, w_l)`` source feature maps.
        pix: ``(B, S, N, M, 2)`` positions in stage pixels.
        stride: the maps' stride relative to the stage.

    Returns:
        ``(B, S, N, M)`` float32.
    """
    B, S, N, M, _ = pix.shape
    C = src.shape[1]
    ref_f = ref.float().reshape(B, 1, C, N, 1)
    step = N if torch.is_grad_enabled() else max(1, CHUNK_BYTES // (4 * B * S * C * M))
    if step >= N:
        sampled = _sample_at(src, pix.reshape(B * S, N, M, 2), stride).reshape(B, S, C, N, M)
        # A broadcast product and sum: as an einsum this is a bmm over N tiny
        # matrices, which is 30x slower on CPU (measured at 64x80 features).
        return (sampled * ref_f).sum(2) / C
    out = pix.new_empty(B, S, N, M, dtype=torch.float32)
    for a in range(0, N, step):
        n = min(step, N - a)
        sampled = _sample_at(src, pix[:, :, a : a + n].reshape(B * S, n, M, 2), stride)
        sampled = sampled.reshape(B, S, C, n, M).mul_(ref_f[:, :, :, a : a + n])
        out[:, :, a : a + n] = sampled.sum(2).div_(C)
    return out


class EpipolarCost:
    """Correlation of reference features with source features sampled along epipolar lines.

    At level ``l`` the ``M = 2r + 1`` samples are 1 pixel of that level apart,
    i.e. ``2^l`` pixels of the stage resolution, centred on the current match
    ``origin + lam * direction``. The cost is the dot product with the
    reference feature divided by ``C`` (eq. 5); samples outside the source
    image read zeros.

    Built once per stage inside ``forward`` (never stored on a module) and
    called once per iteration.

    Args:
        ref: ``(B, C, h, w)`` reference features.
        src: ``(B, S, C, h, w)`` source features.
        levels: pyramid levels L.
        radius: samples r on each side.

    Example:
        >>> ref = torch.rand(1, 4, 8, 8); src = ref[:, None].repeat(1, 2, 1, 1, 1)
        >>> cost = EpipolarCost(ref, src, levels=2, radius=1)
        >>> origin = torch.zeros(1, 2, 64, 2)
        >>> direction = torch.tensor([1.0, 0.0]).expand(1, 2, 64, 2)
        >>> tuple(cost(origin, direction, torch.zeros(1, 2, 64)).shape)
        (1, 2, 6, 64)
    """

    def __init__(self, ref: Tensor, src: Tensor, levels: int, radius: int) -> None:
        B, S, C, h, w = src.shape
        self.ref = ref.reshape(B, C, h * w)
        self.pyramid = feature_pyramid(src.reshape(B * S, C, h, w), levels)
        self.offsets = torch.arange(-radius, radius + 1, dtype=torch.float32, device=src.device)

    def __call__(self, origin: Tensor, direction: Tensor, lam: Tensor) -> Tensor:
        """Look up the cost around the current matches.

        Args:
            origin: ``(B, S, N, 2)`` line origins in stage pixels, ``N = h w``.
            direction: ``(B, S, N, 2)`` unit line directions.
            lam: ``(B, S, N)`` current positions along the lines.

        Returns:
            ``(B, S, L * M, N)`` float32 costs, level-major.
        """
        out = []
        for level, feats in enumerate(self.pyramid):
            steps = self.offsets.to(origin.dtype) * (2**level)
            pos = lam.unsqueeze(-1) + steps  # (B, S, N, M)
            pix = origin.unsqueeze(-2) + pos.unsqueeze(-1) * direction.unsqueeze(-2)
            out.append(correlate_along(self.ref, feats, pix, 2**level))
        return torch.cat(out, dim=-1).transpose(-1, -2)


def stride_upsample(x: Tensor, factor: int, size: tuple[int, int] | None = None) -> Tensor:
    """Bilinear upsampling for maps whose pixel ``j`` sits on output pixel ``factor * j``.

    The convention of the network's feature maps (docs/design.md, "Pixel
    centres of the feature maps"): output pixel ``p`` reads input coordinate
    ``p / factor``; outputs past the last input pixel read the border.
    ``F.interpolate(align_corners=False)`` instead assumes pixel ``j`` covers
    ``[f j, f (j + 1))`` and would shift the result by ``(f - 1) / 2`` pixels.

    Args:
        x: ``(B, C, h, w)``.
        factor: integer upsampling factor f.
        size: output ``(H, W)``; default ``(f h, f w)``.

    Returns:
        ``(B, C, H, W)``.

    Example:
        >>> stride_upsample(torch.tensor([[[[0.0, 4.0]]]]), 4)[0, 0, 0]
        tensor([0., 1., 2., 3., 4., 4., 4., 4.])
    """
    B, _, h, w = x.shape
    H, W = size if size is not None else (factor * h, factor * w)
    ys = torch.arange(H, dtype=torch.float32, device=x.device) / factor
    xs = torch.arange(W, dtype=torch.float32, device=x.device) / factor
    gy = (2 * ys + 1) / h - 1
    gx = (2 * xs + 1) / w - 1
    grid = torch.stack(torch.meshgrid(gy, gx, indexing="ij")[::-1], dim=-1)
    grid = grid[None].expand(B, H, W, 2)
    out = F.grid_sample(
        x.float(), grid, mode="bilinear", padding_mode="border", align_corners=False
    )
    return out.to(x.dtype)


def stride_nearest(x: Tensor, factor: int, size: tuple[int, int]) -> Tensor:
    """Nearest-pixel upsampling for maps whose pixel ``j`` sits on output pixel ``factor * j``.

    The convention of :func:`stride_upsample`, without interpolation (for
    masks, or to read a stage's own values): output pixel ``p`` takes input
    pixel ``floor((p + factor / 2) / factor)``, the one nearest ``p / factor``,
    clamped to the grid.

    Args:
        x: ``(..., h, w)``, any dtype.
        factor: integer upsampling factor f.
        size: output ``(H, W)``.

    Returns:
        ``(..., H, W)``, the dtype of ``x``.

    Example:
        >>> stride_nearest(torch.tensor([[0, 4]]), 4, (1, 8))[0]
        tensor([0, 0, 4, 4, 4, 4, 4, 4])
    """
    H, W = size
    rows = ((torch.arange(H, device=x.device) + factor // 2) // factor).clamp_max(x.shape[-2] - 1)
    cols = ((torch.arange(W, device=x.device) + factor // 2) // factor).clamp_max(x.shape[-1] - 1)
    return x[..., rows, :][..., cols]


def epipolar_search(
    ref: Tensor,
    src: Tensor,
    origin: Tensor,
    direction: Tensor,
    lam_lo: Tensor,
    lam_hi: Tensor,
    samples: int,
    fractions: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Correlate each reference feature with samples spread over its whole epipolar segment.

    The range-free global search of ``ModelConfig(init="search")``
    (docs/design.md): the segment ``[lam_lo, lam_hi]`` comes from the cameras
    alone, so no depth range is involved, and positions are in pixels, so the
    result is unchanged when every translation is scaled.

    Args:
        ref: ``(B, C, h, w)`` reference features.
        src: ``(B, S, C, h, w)`` source features.
        origin: ``(B, S, N, 2)`` line origins in feature pixels, ``N = h w``.
        direction: ``(B, S, N, 2)`` unit directions.
        lam_lo: ``(B, S, N)`` start of each segment.
        lam_hi: ``(B, S, N)`` end of each segment (``>= lam_lo``).
        samples: ``M >= 2`` positions per segment, ends included.
        fractions: ``(B, M)`` where along the segment (0 at ``lam_lo``, 1 at
            ``lam_hi``) each sample of each batch item lies; default ``M``
            evenly spaced, ends included. Lets each item of a batch have its
            own spacing (the model pads shorter items with repeats of 1).

    Returns:
        ``(corr, lam)``: ``(B, S, N, M)`` correlations (dot product over ``C``)
        and the ``(B, S, N, M)`` positions they were taken at.

    Example:
        >>> ref = torch.rand(1, 4, 2, 8); src = ref[:, None]
        >>> o = torch.zeros(1, 1, 16, 2); d = torch.tensor([1.0, 0.0]).expand(1, 1, 16, 2)
        >>> lo, hi = torch.zeros(1, 1, 16), torch.full((1, 1, 16), 7.0)
        >>> corr, lam = epipolar_search(ref, src, o, d, lo, hi, 8)
        >>> tuple(corr.shape), lam[0, 0, 0].tolist()
        ((1, 1, 16, 8), [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0])
    """
    B, S, C, h, w = src.shape
    N = h * w
    if fractions is None:
        t = torch.linspace(0.0, 1.0, samples, dtype=torch.float32, device=src.device)
    else:
        if fractions.shape != (B, samples):
            raise ValueError(f"fractions must be ({B}, {samples}), got {tuple(fractions.shape)}")
        t = fractions.to(src.device, torch.float32)[:, None, None, :]
    lam = lam_lo.float().unsqueeze(-1) + (lam_hi - lam_lo).float().unsqueeze(-1) * t  # (B,S,N,M)
    pix = origin.float().unsqueeze(-2) + lam.unsqueeze(-1) * direction.float().unsqueeze(-2)
    corr = correlate_along(ref.reshape(B, C, N), src.reshape(B * S, C, h, w), pix, 1)
    return corr, lam
