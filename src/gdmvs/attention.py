"""Multi-view Disparity Attention with 3D pose embedding (paper Sec. 3.4, Fig. 3).

Linear attention (eq. 7, feature map ``elu + 1``) runs over the pixels of
each source; softmax attention runs across the few sources at each pixel.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

__all__ = [
    "INFERENCE_CHUNK",
    "AttentionLayer",
    "MultiViewDisparityAttention",
    "full_attention",
    "linear_attention",
    "positional_encoding_2d",
]


INFERENCE_CHUNK = 16384
"""Tokens per token-wise step of the attention at inference (see AttentionLayer.forward)."""


def linear_attention(q: Tensor, k: Tensor, v: Tensor, eps: float = 1e-6) -> Tensor:
    """Linear attention ``phi(Q) (phi(K)^T V)`` with ``phi = elu + 1`` (eq. 7).

    Cost and memory grow linearly with the sequence lengths.

    Args:
        q: ``(N, L, H, D)`` queries.
        k: ``(N, S, H, D)`` keys.
        v: ``(N, S, H, Dv)`` values.
        eps: keeps the normaliser away from 0.

    Returns:
        ``(N, L, H, Dv)``: each query's mean of the values weighted by
        ``phi(q) . phi(k)``.

    Example:
        >>> q, k, v = torch.rand(2, 5, 1, 4), torch.rand(2, 3, 1, 4), torch.rand(2, 3, 1, 2)
        >>> tuple(linear_attention(q, k, v).shape)
        (2, 5, 1, 2)
    """
    q, k = F.elu(q) + 1, F.elu(k) + 1
    length = v.shape[1]
    # Dividing V by S before the sums and multiplying back after keeps half-precision
    # accumulators from overflowing on long sequences.
    kv = torch.einsum("nshd,nshv->nhdv", k, v / length)
    return _linear_attention_from_sums(q, kv, k.sum(dim=1), length, eps)


def full_attention(q: Tensor, k: Tensor, v: Tensor) -> Tensor:
    """Softmax attention, for short sequences (the sources at one pixel).

    Args:
        q: ``(N, L, H, D)``.
        k: ``(N, S, H, D)``.
        v: ``(N, S, H, Dv)``.

    Returns:
        ``(N, L, H, Dv)``.

    Example:
        >>> q = torch.rand(3, 4, 2, 8)
        >>> tuple(full_attention(q, q, q).shape)
        (3, 4, 2, 8)
    """
    out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2))
    return out.transpose(1, 2)


class AttentionLayer(nn.Module):
    """A LoFTR-style transformer layer: attention, merge, norm, MLP on ``[x, message]``.

    Args:
        dim: token width.
        heads: attention heads.
        linear: linear attention (long sequences) or softmax attention (short ones).
    """

    def __init__(self, dim: int, heads: int, linear: bool) -> None:
        super().__init__()
        self.heads, self.linear = heads, linear
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.merge = nn.Linear(dim, dim, bias=False)
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(2 * dim, 2 * dim, bias=False), nn.ReLU(), nn.Linear(2 * dim, dim, bias=False)
        )

    def forward(self, x: Tensor, chunk: int | None = None) -> Tensor:
        """Self-attention over the sequence: ``(N, L, dim) -> (N, L, dim)``.

        Args:
            x: ``(N, L, dim)`` tokens.
            chunk: at most this many tokens (``N x`` a slice of ``L``) pass each
                token-wise step at a time, so the temporaries of the
                projections and the MLP stay small; ``None`` does all at once
                (training). Linear attention first sums ``phi(K)^T V`` over
                every chunk, then answers the queries chunk by chunk; the
                result equals the unchunked one up to float rounding.
        """
        N, L, dim = x.shape
        step = L if chunk is None else max(1, chunk // max(N, 1))
        if step >= L:
            q, k, v = rearrange(
                self.qkv(x), "n l (three h d) -> three n l h d", three=3, h=self.heads
            )
            msg = linear_attention(q, k, v) if self.linear else full_attention(q, k, v)
            return self._tail(x, msg)
        if not self.linear:  # softmax attention is per row of N: chunk over N instead
            assert chunk is not None  # step < L only with a chunk
            rows = max(1, chunk // L)
            out = torch.empty_like(x)
            for a in range(0, N, rows):
                out[a : a + rows] = self.forward(x[a : a + rows])
            return out
        w_q, w_kv = self.qkv.weight[:dim], self.qkv.weight[dim:]
        kv = x.new_zeros(N, self.heads, dim // self.heads, dim // self.heads)
        k_sum = x.new_zeros(N, self.heads, dim // self.heads)
        for a in range(0, L, step):
            k, v = rearrange(
                F.linear(x[:, a : a + step], w_kv),
                "n l (two h d) -> two n l h d",
                two=2,
                h=self.heads,
            )
            k = F.elu(k) + 1
            kv += torch.einsum("nshd,nshv->nhdv", k, v / L)
            k_sum += k.sum(dim=1)
        out = torch.empty_like(x)
        for a in range(0, L, step):
            xc = x[:, a : a + step]
            q = F.elu(rearrange(F.linear(xc, w_q), "n l (h d) -> n l h d", h=self.heads)) + 1
            out[:, a : a + step] = self._tail(xc, _linear_attention_from_sums(q, kv, k_sum, L))
        return out

    def _tail(self, x: Tensor, msg: Tensor) -> Tensor:
        """Merge the heads, norm, MLP on ``[x, message]``, residual (token-wise)."""
        msg = self.norm1(self.merge(rearrange(msg, "n l h d -> n l (h d)")))
        out: Tensor = x + self.norm2(self.mlp(torch.cat([x, msg], dim=-1)))
        return out


def _linear_attention_from_sums(
    q: Tensor, kv: Tensor, k_sum: Tensor, length: int, eps: float = 1e-6
) -> Tensor:
    """:func:`linear_attention` from ``phi(q)`` and the key sums.

    ``kv = sum_s phi(k_s) v_s^T / S`` and ``k_sum = sum_s phi(k_s)``.
    """
    z = 1.0 / (torch.einsum("nlhd,nhd->nlh", q, k_sum) + eps)
    return torch.einsum("nlhd,nhdv,nlh->nlhv", q, kv, z) * length


def positional_encoding_2d(
    height: int, width: int, num_freqs: int, dtype: torch.dtype, device: torch.device
) -> Tensor:
    """Sinusoidal encoding of normalised pixel coordinates in [-1, 1].

    Args:
        height: h.
        width: w.
        num_freqs: frequencies per axis.
        dtype: result dtype.
        device: result device.

    Returns:
        ``(h w, 2 + 4 num_freqs)``: ``(x, y, sin, cos ...)``.

    Example:
        >>> tuple(positional_encoding_2d(4, 6, 2, torch.float32, torch.device("cpu")).shape)
        (24, 10)
    """
    ys = torch.linspace(-1, 1, height, dtype=dtype, device=device)
    xs = torch.linspace(-1, 1, width, dtype=dtype, device=device)
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    xy = torch.stack([xx, yy], dim=-1).reshape(-1, 2)
    freqs = math.pi * 2.0 ** torch.arange(num_freqs, dtype=dtype, device=device)
    ang = (xy.unsqueeze(-1) * freqs).reshape(xy.shape[0], -1)
    return torch.cat([xy, ang.sin(), ang.cos()], dim=-1)


POSE_FEATURES = 12
"""Per pixel and source: P^{0,i}, theta^{0,i}, p_s (2), 1/d_ref, 1/d_src, r_0 (3), r_i (3)."""


class MultiViewDisparityAttention(nn.Module):
    """Self-attention over each source's pixels, then attention across sources (Fig. 3).

    The disparity features are concatenated with the 2D positional encoding
    and (optionally) the encoded 3D pose features, projected to ``attn_dim``,
    attended, and projected back as a residual update of the features.

    Args:
        feat_dim: channels of the disparity feature.
        attn_dim: token width.
        heads: attention heads.
        embed_dim: width of each encoding.
        use_pose: include the 3D pose embedding.
    """

    def __init__(
        self, feat_dim: int, attn_dim: int, heads: int, embed_dim: int, use_pose: bool
    ) -> None:
        super().__init__()
        self.use_pose, self.num_freqs = use_pose, 2
        self.pos_proj = nn.Linear(2 + 4 * self.num_freqs, embed_dim)
        self.pose_proj = (
            nn.Sequential(
                nn.Linear(POSE_FEATURES, embed_dim), nn.ReLU(), nn.Linear(embed_dim, embed_dim)
            )
            if use_pose
            else None
        )
        cin = feat_dim + embed_dim * (2 if use_pose else 1)
        self.proj_in = nn.Linear(cin, attn_dim)
        self.self_attn = AttentionLayer(attn_dim, heads, linear=True)
        self.cross_attn = AttentionLayer(attn_dim, heads, linear=False)
        self.proj_out = nn.Linear(attn_dim, feat_dim)

    def forward(
        self, feat: Tensor, size: tuple[int, int], pose: Tensor | None, chunk: int | None = None
    ) -> Tensor:
        """Attend.

        Args:
            feat: ``(B, S, N, C)`` disparity features, ``N = h w``.
            size: ``(h, w)``.
            pose: ``(B, S, N, 12)`` raw pose features, or ``None`` without pose embedding.
            chunk: tokens per token-wise step of the attention layers
                (:meth:`AttentionLayer.forward`); ``None``: all at once.

        Returns:
            ``(B, S, N, C)`` updated features.
        """
        B, S, N, _ = feat.shape
        pos = positional_encoding_2d(*size, self.num_freqs, feat.dtype, feat.device)
        parts = [feat, self.pos_proj(pos).expand(B, S, N, -1)]
        if self.pose_proj is not None:
            if pose is None:
                raise ValueError(
                    "pose: expected pose features when the pose embedding is on, got None"
                )
            parts.append(self.pose_proj(pose.to(feat.dtype)))
        x = self.proj_in(torch.cat(parts, dim=-1))
        x = self.self_attn(x.reshape(B * S, N, -1), chunk).reshape(B, S, N, -1)
        x = rearrange(x, "b s n c -> (b n) s c")
        x = rearrange(self.cross_attn(x, chunk), "(b n) s c -> b s n c", b=B)
        out: Tensor = feat + self.proj_out(x)
        return out
