"""Iterative refinement: uncertainty, disparity encoding, ConvGRU update, fusion, upsampling.

Paper Sec. 3.3 and 3.5. Sources are stacked into the batch dimension
(``B S``) so every module runs once per iteration for all of them.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gdmvs.config import StageConfig

__all__ = [
    "DisparityEncoder",
    "SepConvGRU",
    "UpdateBlock",
    "convex_upsample",
    "masked_softmax",
    "uncertainty",
]

# RAFT's scale of the convex-upsampling mask logits (Teed and Deng, ECCV 2020).
UPSAMPLE_MASK_SCALE = 0.25


def uncertainty(cost: Tensor, levels: int) -> Tensor:
    """Variance-based uncertainty ``U = 1 - sigmoid(sum_m (V_m - mean V)^2)`` (eq. 6), per level.

    Args:
        cost: ``(*, L * M, N)`` costs, level-major.
        levels: L.

    Returns:
        ``(*, L, N)`` in (0, 0.5]: 0.5 for a flat cost, towards 0 for a peaked one.

    Example:
        >>> uncertainty(torch.zeros(1, 6, 3), 2)
        tensor([[[0.5000, 0.5000, 0.5000],
                 [0.5000, 0.5000, 0.5000]]])
    """
    v = cost.reshape(*cost.shape[:-2], levels, -1, cost.shape[-1])
    var = (v - v.mean(dim=-2, keepdim=True)).square().sum(dim=-2)
    return 1 - torch.sigmoid(var)


def masked_softmax(logits: Tensor, mask: Tensor, dim: int) -> Tensor:
    """Softmax over ``dim`` restricted to ``mask``; all-zero where the mask is empty.

    Args:
        logits: any shape.
        mask: bool, broadcastable to ``logits``.
        dim: the dimension to normalise over.

    Returns:
        Weights of ``logits``' shape, summing to 1 (or 0) over ``dim``.

    Example:
        >>> masked_softmax(torch.zeros(3), torch.tensor([True, True, False]), 0)
        tensor([0.5000, 0.5000, 0.0000])
    """
    neg = torch.finfo(logits.dtype).min
    x = torch.where(mask, logits, torch.full_like(logits, neg))
    w = torch.softmax(x, dim=dim) * mask
    return w / w.sum(dim=dim, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny)


def convex_upsample(x: Tensor, mask: Tensor, factor: int) -> Tensor:
    """Upsample by a convex combination of each pixel's 3x3 neighbours (RAFT).

    Args:
        x: ``(B, C, h, w)``.
        mask: ``(B, 9 factor^2, h, w)`` logits.
        factor: upsampling factor f.

    Returns:
        ``(B, C, f h, f w)``; every output is a convex combination of inputs,
        so positive inputs give positive outputs.

    Example:
        >>> up = convex_upsample(torch.ones(1, 1, 2, 3), torch.rand(1, 9 * 16, 2, 3), 4)
        >>> tuple(up.shape), bool(torch.allclose(up, torch.ones_like(up)))
        ((1, 1, 8, 12), True)
    """
    B, C, h, w = x.shape
    m = torch.softmax(mask.reshape(B, 1, 9, factor, factor, h, w), dim=2)
    # Replicate padding keeps border outputs convex combinations of real pixels.
    patches = F.unfold(F.pad(x, (1, 1, 1, 1), mode="replicate"), 3).reshape(B, C, 9, 1, 1, h, w)
    up = (m * patches).sum(dim=2)  # (B, C, f, f, h, w)
    return up.permute(0, 1, 4, 2, 5, 3).reshape(B, C, factor * h, factor * w)


class DisparityEncoder(nn.Module):
    """Encode cost, uncertainty and flow into the disparity feature F^d; update H^d (Sec. 3.3).

    Args:
        stage: the stage's sizes.
        use_uncertainty: include U_i.
        use_hidden: keep and update the disparity hidden state H_i^d.
    """

    def __init__(self, stage: StageConfig, use_uncertainty: bool, use_hidden: bool) -> None:
        super().__init__()
        self.use_uncertainty, self.use_hidden = use_uncertainty, use_hidden
        cin = stage.cost_dim + (stage.levels if use_uncertainty else 0)
        mid = 2 * stage.disp_dim
        self.cost = nn.Conv2d(cin, mid, 1)
        self.flow = nn.Conv2d(2, 16, 3, padding=1)
        feat_in = mid + 16
        d = stage.disp_dim
        self.hidden = nn.Conv2d(feat_in + d, d, 3, padding=1) if use_hidden else None
        self.out = nn.Conv2d(feat_in + (d if use_hidden else 0), d, 3, padding=1)

    def forward(
        self, cost: Tensor, unc: Tensor | None, flow: Tensor, hidden: Tensor | None
    ) -> tuple[Tensor, Tensor | None]:
        """Encode.

        Args:
            cost: ``(BS, L M, h, w)``.
            unc: ``(BS, L, h, w)`` or ``None``.
            flow: ``(BS, 2, h, w)`` flow features.
            hidden: ``(BS, D, h, w)`` H^d or ``None``.

        Returns:
            ``(F^d, H^d)``: ``(BS, D, h, w)`` and the new hidden state (or ``None``).
        """
        c = torch.cat([cost, unc], dim=1) if unc is not None else cost
        x = torch.cat([F.relu(self.cost(c)), F.relu(self.flow(flow))], dim=1)
        if self.hidden is not None and hidden is not None:
            hidden = torch.tanh(self.hidden(torch.cat([x, hidden], dim=1)))
            x = torch.cat([x, hidden], dim=1)
        return F.relu(self.out(x)), hidden


class SepConvGRU(nn.Module):
    """Separable ConvGRU: a 1x5 then a 5x1 GRU step (RAFT)."""

    def __init__(self, hidden: int, inp: int) -> None:
        super().__init__()
        c = hidden + inp
        self.zr1 = nn.Conv2d(c, 2 * hidden, (1, 5), padding=(0, 2))
        self.q1 = nn.Conv2d(c, hidden, (1, 5), padding=(0, 2))
        self.zr2 = nn.Conv2d(c, 2 * hidden, (5, 1), padding=(2, 0))
        self.q2 = nn.Conv2d(c, hidden, (5, 1), padding=(2, 0))

    @staticmethod
    def _step(h: Tensor, x: Tensor, zr_conv: nn.Module, q_conv: nn.Module) -> Tensor:
        z, r = torch.sigmoid(zr_conv(torch.cat([h, x], dim=1))).chunk(2, dim=1)
        q = torch.tanh(q_conv(torch.cat([r * h, x], dim=1)))
        return (1 - z) * h + z * q

    def forward(self, h: Tensor, x: Tensor) -> Tensor:
        """``h (BS, hidden, h, w)``, ``x (BS, inp, h, w)`` -> new ``h``."""
        h = self._step(h, x, self.zr1, self.q1)
        return self._step(h, x, self.zr2, self.q2)


class UpdateBlock(nn.Module):
    """ConvGRU update of every source: flow, fusion-weight, mask, confidence heads (Sec. 3.5).

    Args:
        stage: the stage's sizes.
        with_confidence: add the confidence head (the last stage only).
    """

    def __init__(self, stage: StageConfig, with_confidence: bool = False) -> None:
        super().__init__()
        hd = stage.hidden_dim
        self.flow_enc = nn.Conv2d(2, 16, 3, padding=1)
        self.gru = SepConvGRU(hd, stage.disp_dim + stage.context_dim + 16)
        self.head = nn.Sequential(
            nn.Conv2d(hd, hd, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(hd, 2, 3, padding=1)
        )
        # Zero-initialised: the first updates move nothing and fuse the sources
        # evenly, so training starts from the initialisation rather than from noise.
        last = self.head[-1]
        assert isinstance(last, nn.Conv2d) and last.bias is not None
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.mask = nn.Sequential(
            nn.Conv2d(hd, 2 * hd, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(2 * hd, 9 * 16, 1)
        )
        self.conf = (
            nn.Sequential(
                nn.Conv2d(hd, hd // 2, 3, padding=1),
                nn.ReLU(inplace=True),
                nn.Conv2d(hd // 2, 1, 1),
            )
            if with_confidence
            else None
        )

    def forward(
        self, h: Tensor, disp: Tensor, context: Tensor, flow: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """One GRU step for all sources.

        Args:
            h: ``(BS, hidden, h, w)`` hidden states.
            disp: ``(BS, D, h, w)`` attended disparity features.
            context: ``(BS, context, h, w)`` reference context (repeated per source).
            flow: ``(BS, 2, h, w)`` flow features.

        Returns:
            ``(h, delta_flow, logit)``: the new hidden state, ``(BS, 1, h, w)``
            flow increments in pixels and ``(BS, 1, h, w)`` fusion logits.
        """
        x = torch.cat([disp, context, F.relu(self.flow_enc(flow))], dim=1)
        h = self.gru(h, x)
        delta, logit = self.head(h).chunk(2, dim=1)
        return h, delta, logit

    def upsample_mask(self, h: Tensor) -> Tensor:
        """``(B, hidden, h, w) -> (B, 9 16, h, w)`` convex-upsampling logits.

        Scaled by :data:`UPSAMPLE_MASK_SCALE` (RAFT's 0.25, which keeps the
        initial softmax over the 3x3 neighbours nearly uniform).
        """
        out: Tensor = self.mask(h)
        return UPSAMPLE_MASK_SCALE * out

    def confidence(self, h: Tensor) -> Tensor:
        """``(B, hidden, h, w) -> (B, 1, h, w)`` confidence logits."""
        if self.conf is None:
            raise RuntimeError(
                "UpdateBlock.confidence: this block was built without a confidence head"
            )
        out: Tensor = self.conf(h)
        return out
