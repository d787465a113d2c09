"""Epipolar cost sampling (paper eq. 5): a parameter-free lookup built once per stage."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["EpipolarCost", "feature_pyramid"]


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
        self.shape = (B, S, C, h, w)
        self.levels, self.radius = levels, radius
        self.ref = ref.reshape(B, 1, C, h * w, 1)
        self.pyramid = feature_pyramid(src.reshape(B * S, C, h, w), levels)
        self.offsets = torch.arange(-radius, radius + 1, dtype=torch.float32, device=src.device)

    def __call__(self, origin: Tensor, direction: Tensor, lam: Tensor) -> Tensor:
        """Look up the cost around the current matches.

        Args:
            origin: ``(B, S, N, 2)`` line origins in stage pixels, ``N = h w``.
            direction: ``(B, S, N, 2)`` unit line directions.
            lam: ``(B, S, N)`` current positions along the lines.

        Returns:
            ``(B, S, L * M, N)`` costs, level-major.
        """
        B, S, C, h, w = self.shape
        N = h * w
        out = []
        for level, feats in enumerate(self.pyramid):
            steps = self.offsets.to(origin.dtype) * (2**level)
            pos = lam.unsqueeze(-1) + steps  # (B, S, N, M)
            pix = origin.unsqueeze(-2) + pos.unsqueeze(-1) * direction.unsqueeze(-2)
            # Pixel centres at integers: stage pixel u is (u + 0.5) / 2^l - 0.5 at level l,
            # whose align_corners=False coordinate is 2 (u + 0.5) / (2^l W_l) - 1.
            hl, wl = feats.shape[-2:]
            size = torch.tensor([wl * 2**level, hl * 2**level], dtype=pix.dtype, device=pix.device)
            grid = 2 * (pix + 0.5) / size - 1
            grid = grid.reshape(B * S, N, -1, 2).to(feats.dtype)
            sampled = F.grid_sample(
                feats, grid, mode="bilinear", padding_mode="zeros", align_corners=False
            )
            sampled = sampled.reshape(B, S, C, N, -1)
            # A broadcast product and sum: as an einsum this is a bmm over N tiny
            # matrices, which is 30x slower on CPU (measured at 64x80 features).
            out.append((sampled * self.ref).sum(2) / C)
        return torch.cat(out, dim=-1).transpose(-1, -2)
