"""Feature and context CNNs (paper Sec. 3.1).

A RAFT-style residual trunk down to 1/16 and a small top-down path gives
outputs at 1/16 (coarse stage) and 1/4 (fine stage). The same class serves
both encoders: instance norm for the matching features, which must be
comparable across views, and group norm for the reference context (the
original design notes suggest batch norm, as DispMVS; group norm keeps every
sample independent of its batch, so DistributedDataParallel on CPU gives the
gradients of one process on the whole batch; SyncBatchNorm exists for CUDA
only). Output pixel ``j`` at stride ``s`` is centred on input pixel ``s j``
(docs/design.md, "Pixel centres of the feature maps").
"""

from __future__ import annotations

from typing import Literal

import torch.nn.functional as F
from torch import Tensor, nn

from gdmvs.sampling import stride_upsample

__all__ = ["Encoder", "ResidualBlock"]

Norm = Literal["instance", "batch", "group", "none"]


def _norm(kind: Norm, ch: int) -> nn.Module:
    if kind == "instance":
        return nn.InstanceNorm2d(ch)
    if kind == "batch":
        return nn.BatchNorm2d(ch)
    if kind == "group":
        return nn.GroupNorm(min(8, ch), ch)
    return nn.Identity()


class ResidualBlock(nn.Module):
    """Two 3x3 convolutions with a skip; ``stride`` 2 halves the resolution."""

    def __init__(self, cin: int, cout: int, norm: Norm, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        self.norm1, self.norm2 = _norm(norm, cout), _norm(norm, cout)
        self.skip: nn.Module = nn.Identity()
        if stride != 1 or cin != cout:
            self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride), _norm(norm, cout))

    def forward(self, x: Tensor) -> Tensor:
        """``(B, cin, H, W) -> (B, cout, H / stride, W / stride)``."""
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        return F.relu(self.skip(x) + y)


class Encoder(nn.Module):
    """Residual CNN with outputs at 1/16 and 1/4 of the input resolution.

    Args:
        dims: trunk channels at 1/2, 1/4, 1/8, 1/16.
        out_coarse: output channels at 1/16.
        out_fine: output channels at 1/4.
        norm: normalisation of the trunk.

    Example:
        >>> import torch
        >>> enc = Encoder((8, 8, 16, 16), 12, 6, "instance")
        >>> c, f = enc(torch.rand(2, 3, 32, 48))
        >>> tuple(c.shape), tuple(f.shape)
        ((2, 12, 2, 3), (2, 6, 8, 12))
    """

    def __init__(
        self, dims: tuple[int, int, int, int], out_coarse: int, out_fine: int, norm: Norm
    ) -> None:
        super().__init__()
        d2, d4, d8, d16 = dims
        self.stem = nn.Sequential(
            nn.Conv2d(3, d2, 7, stride=2, padding=3), _norm(norm, d2), nn.ReLU(inplace=True)
        )
        self.layer2 = ResidualBlock(d2, d2, norm)
        self.layer4 = ResidualBlock(d2, d4, norm, stride=2)
        self.layer8 = ResidualBlock(d4, d8, norm, stride=2)
        self.layer16 = ResidualBlock(d8, d16, norm, stride=2)
        self.head16 = nn.Conv2d(d16, out_coarse, 1)
        self.lateral4 = nn.Conv2d(d4, out_fine, 1)
        self.top_down = nn.Conv2d(d16, out_fine, 1)
        self.head4 = nn.Conv2d(out_fine, out_fine, 3, padding=1)

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor]:
        """Encode images.

        Args:
            image: ``(B, 3, H, W)`` in [0, 1], ``H`` and ``W`` multiples of 16.

        Returns:
            ``(coarse, fine)``: ``(B, out_coarse, H/16, W/16)`` and
            ``(B, out_fine, H/4, W/4)``.
        """
        x = self.stem(2 * image - 1)
        x4 = self.layer4(self.layer2(x))
        x16 = self.layer16(self.layer8(x4))
        # Pixel j at stride s sits on input pixel s j (docs/design.md), so the
        # top-down path resamples with that convention, not align_corners=False's.
        up = stride_upsample(self.top_down(x16), 4, size=x4.shape[-2:])
        fine = self.head4(F.relu(self.lateral4(x4) + up))
        return self.head16(x16), fine
