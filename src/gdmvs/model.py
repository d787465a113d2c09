"""The GD-PoseMVS network: two refinement stages over epipolar disparity flow (paper Sec. 3)."""

from __future__ import annotations

import math
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gdmvs import geometry as G
from gdmvs.attention import INFERENCE_CHUNK, MultiViewDisparityAttention
from gdmvs.config import ModelConfig, StageConfig
from gdmvs.encoders import Encoder
from gdmvs.geometry import scale_intrinsics
from gdmvs.refine import DisparityEncoder, UpdateBlock, convex_upsample, masked_softmax, uncertainty
from gdmvs.sampling import EpipolarCost, epipolar_search, stride_nearest, stride_upsample

__all__ = [
    "GDPoseMVS",
    "InitSearch",
    "ModelOutput",
    "fuse_sources",
    "pose_features",
    "pose_static",
    "scale_intrinsics",
    "search_initial_depth",
]

# The pose embedding's input (Sec. 3.4) is kept bounded so that a point at the
# camera, or one behind a source, cannot blow up the MLP: inverse depths (in
# scene-scale units, the scene about 1 across) are clamped to [0, 100], a
# source depth is taken as at least 1/100 of the scene, and the match, in
# image-normalised coordinates [-1, 1], to [-2, 2] (one image beyond each side).
_MAX_INVERSE_DEPTH = 100.0
_MIN_SOURCE_DEPTH = 1e-2
_MAX_MATCH_NORMALISED = 2.0
# The global search's soft-argmax window (samples either side of the best) and
# its temperature's initial value: correlations of unit-scale features, times 10,
# give a softmax that is peaked but still trains (a learned parameter after that).
SEARCH_WINDOW = 2
_SEARCH_LOG_TEMPERATURE_INIT = math.log(10.0)


@dataclass
class ModelOutput:
    """What :class:`GDPoseMVS` returns; depths in the unit of the input poses.

    Attributes:
        depth: ``(B, H, W)`` final depth.
        confidence: ``(B, H, W)`` in [0, 1].
        confidence_logits: ``(B, H, W)`` before the sigmoid (for training).
        coarse_depths: per coarse iteration, ``(B, ceil(H/4), ceil(W/4))``;
            pixel ``j`` is input pixel ``4 j``.
        fine_depths: per fine iteration, ``(B, H, W)``.
        init_depth: ``(B, ceil(H/16), ceil(W/16))`` the range-free initial
            depth D_0; pixel ``j`` is input pixel ``16 j``.
        scale: ``(B,)`` the scene scale the network ran in.
        search: with ``init="search"``, the correlations and the depths they
            were taken at (for the training loss); else ``None``.
        seen: ``(B, H, W)`` bool: some source sees the pixel's match (the fine
            stage's last fusion, at the nearest 1/4 pixel); elsewhere the depth
            is a fill-in no source supports.
    """

    depth: Tensor
    confidence: Tensor
    confidence_logits: Tensor
    coarse_depths: list[Tensor]
    fine_depths: list[Tensor]
    init_depth: Tensor
    scale: Tensor
    search: InitSearch | None = None
    seen: Tensor | None = None


@dataclass
class InitSearch:
    """What the global search of ``init="search"`` looked at, at 1/16 resolution.

    Attributes:
        logits: ``(B, S, N, M)`` correlation logits along each segment.
        depth: ``(B, S, N, M)`` reference depth of each sample, in the input's unit.
        valid: ``(B, S, N)`` the segment is visible in that source.
        size: ``(h, w)`` the 1/16 grid, ``N = h w`` (the input padded to a multiple of 16).
    """

    logits: Tensor
    depth: Tensor
    valid: Tensor
    size: tuple[int, int]


@dataclass
class _Stage:
    """Per-forward state of one stage: geometry and the cost lookup (never on a module)."""

    lines: G.EpipolarLines
    lam_lo: Tensor
    lam_hi: Tensor
    valid: Tensor
    K_ref: Tensor
    K_src: Tensor
    pix: Tensor
    size: tuple[int, int]


def _fp32(x: Tensor) -> AbstractContextManager[None]:
    return torch.autocast(x.device.type, enabled=False)


def fuse_sources(
    lam: Tensor, geo: _Stage, logit: Tensor, prev: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Fuse per-source matches into one reference depth (Sec. 3.5).

    Each source's position is turned into a reference depth; the sources are
    combined by a softmax of the fusion logits over the sources that see the
    pixel, as a weighted mean of inverse depth. A pixel no source sees keeps
    ``prev``.

    Args:
        lam: ``(B, S, N)`` positions along the epipolar lines, inside the segments.
        geo: the stage's geometry.
        logit: ``(B, S, N)`` fusion logits.
        prev: ``(B, N)`` the previous depth.

    Returns:
        ``(depth, inv, weight, seen)``: ``(B, N)`` fused depth and its inverse,
        ``(B, S, N)`` the fusion weights and ``(B, N)`` bool, seen by a source.
    """
    d_src, _ = G.depth_from_lam(lam, geo.lines, geo.K_src)
    ok = geo.valid & (d_src > 0) & torch.isfinite(d_src)
    d_src = torch.where(ok, d_src, prev.unsqueeze(1).expand_as(d_src))
    weight = masked_softmax(logit, ok, dim=1)
    inv = (weight / d_src).sum(1)
    seen = ok.any(1)
    inv = torch.where(seen, inv, 1.0 / prev)
    return 1.0 / inv, inv, weight, seen


def _attend(
    net: _StageNet, disp: Tensor, pose: Tensor | None, shape: tuple[int, int, int, int]
) -> Tensor:
    """Multi-view disparity attention over the sources' encodings (Sec. 3.4), if the stage has it.

    Inference runs the attention's token-wise steps in chunks (less memory).
    """
    if net.mda is None:
        return disp
    B, S, h, w = shape
    tokens = disp.reshape(B, S, -1, h * w).transpose(-1, -2)
    chunk = None if torch.is_grad_enabled() else INFERENCE_CHUNK
    tokens = net.mda(tokens, (h, w), pose, chunk)
    out: Tensor = tokens.transpose(-1, -2).reshape(B * S, -1, h, w)
    return out


def _fuse_hidden(
    hidden: Tensor, weight: Tensor, seen: Tensor, shape: tuple[int, int, int, int]
) -> Tensor:
    """The sources' hidden states fused by the fusion weights; their mean where none sees."""
    B, S, h, w = shape
    per_source = hidden.reshape(B, S, -1, h, w)
    fused = (weight.to(hidden.dtype).reshape(B, S, 1, h, w) * per_source).sum(1)
    return torch.where(seen.reshape(B, 1, h, w), fused, per_source.mean(1))


def _seen(geo: _Stage, lam: Tensor) -> Tensor:
    """``(B, N)``: some source has the pixel's match inside its image (and in front)."""
    h, w = geo.size
    match = G.match_from_lam(lam, geo.lines)
    inside = (match[..., 0] >= -0.5) & (match[..., 0] <= w - 0.5)
    inside &= (match[..., 1] >= -0.5) & (match[..., 1] <= h - 0.5)
    return (inside & geo.valid).any(1)


def pose_static(ref_T_src: Tensor, N: int) -> Tensor:
    """Per source: pose distance (eq. 8) and angle between optical axes, ``(B, S, N, 2)``."""
    src_T_ref = G.inverse_pose(ref_T_src)
    dist = G.relative_pose_distance(src_T_ref)
    # The source's optical axis in reference axes is the third column of R_ref_src.
    cos = ref_T_src[..., 2, 2].clamp(-1, 1)
    angle = torch.arccos(cos)
    return torch.stack([dist, angle], dim=-1)[:, :, None].expand(-1, -1, N, -1)


def pose_features(
    geo: _Stage, depth: Tensor, lam: Tensor, ref_T_src: Tensor, static: Tensor
) -> Tensor:
    """The 3D pose embedding's input per pixel and source (Sec. 3.4), ``(B, S, N, 12)``.

    Args:
        geo: the stage's geometry.
        depth: ``(B, N)`` current reference depth (scene-scale units).
        lam: ``(B, S, N)`` current positions.
        ref_T_src: ``(B, S, 4, 4)`` source-to-reference transforms.
        static: ``(B, S, N, 2)`` from :func:`pose_static`.

    Returns:
        Pose distance and axis angle, the match in normalised source
        coordinates, clamped reference and source inverse depths, and the two
        unit rays to the 3D point.
    """
    h, w = geo.size
    match = G.match_from_lam(lam, geo.lines)
    size = torch.tensor([w, h], dtype=match.dtype, device=match.device)
    match_n = (2 * (match + 0.5) / size - 1).clamp(-_MAX_MATCH_NORMALISED, _MAX_MATCH_NORMALISED)
    d_ref = depth[:, None].expand_as(lam)
    _, d_src = G.match_from_depth(d_ref, geo.lines.ray, geo.lines.t, geo.K_src)
    inv_r = (1.0 / d_ref).clamp(0, _MAX_INVERSE_DEPTH)
    inv_s = (1.0 / d_src.clamp_min(_MIN_SOURCE_DEPTH)).clamp(0, _MAX_INVERSE_DEPTH)
    r0, ri = G.point_rays(geo.pix.expand(*lam.shape, 2), d_ref, geo.K_ref, ref_T_src)
    return torch.cat([static, match_n, inv_r[..., None], inv_s[..., None], r0, ri], dim=-1)


def search_initial_depth(
    ref: Tensor,
    src: Tensor,
    init: G.InitialDepth,
    K_src: Tensor,
    max_samples: int,
    temperature: Tensor,
    window: int = SEARCH_WINDOW,
) -> tuple[Tensor, Tensor, Tensor]:
    """Range-free global initialisation: soft-argmax of the correlation along each segment.

    For each reference pixel and source, ``M`` samples (one per feature pixel
    of the visible segment, at most ``max_samples``) are correlated with the
    reference feature; the position is the soft-argmax over the ``2 window + 1``
    samples around the best one, its depth comes from the geometry, and the
    sources are fused as the midpoint initialisation fuses them. Pixels
    whose segment is empty keep the midpoint's depth.

    Args:
        ref: ``(B, C, h, w)`` reference features at 1/16.
        src: ``(B, S, C, h, w)`` source features.
        init: the midpoint initialisation (its segments and fallback depth).
        K_src: ``(B, S, 3, 3)`` source intrinsics at this stage.
        max_samples: the most samples per segment.
        temperature: scalar tensor multiplying the correlations.
        window: half-width of the soft-argmax window.

    Returns:
        ``(depth, logits, sample_depth)``: ``(B, N)`` fused depth, ``(B, S, N, M)``
        logits and ``(B, S, N, M)`` reference depth of every sample. ``M`` is
        the largest sample count of the batch; a scene with fewer samples has
        its last sample repeated, with logit ``-inf``.
    """
    # One sample per feature pixel of each scene's longest segment, so that a scene's
    # samples (and depth) do not depend on the other scenes of its batch; shorter
    # scenes are padded with repeats of the segment's end, masked out of the search.
    length = (init.lam_hi - init.lam_lo).masked_fill(~init.valid, 0)
    B = length.shape[0]
    longest = length.reshape(B, -1).amax(1) if length[0].numel() else length.new_zeros(B)
    counts = [int(min(max_samples, max(2, math.ceil(float(x)) + 1))) for x in longest]
    M = max(counts)
    fractions = torch.ones(B, M, device=ref.device)
    for b, m in enumerate(counts):
        fractions[b, :m] = torch.linspace(0.0, 1.0, m, device=ref.device)
    corr, lam = epipolar_search(
        ref, src, init.lines.origin, init.lines.direction, init.lam_lo, init.lam_hi, M, fractions
    )
    idx = torch.arange(M, device=corr.device)
    padded = idx >= torch.tensor(counts, device=corr.device)[:, None]  # (B, M)
    logits = (corr * temperature).masked_fill(padded[:, None, None], float("-inf"))
    best = logits.argmax(-1, keepdim=True)
    near = (idx - best).abs() <= window
    w = torch.softmax(logits.masked_fill(~near, float("-inf")), dim=-1)
    lam_star = (w * lam).sum(-1)
    lines = init.lines._replace(
        origin=init.lines.origin.unsqueeze(-2),
        direction=init.lines.direction.unsqueeze(-2),
        ray=init.lines.ray.unsqueeze(-2),
        t=init.lines.t.unsqueeze(-2),
    )
    d_samples, _ = G.depth_from_match(
        G.match_from_lam(lam, lines),
        lines.ray,
        lines.t,
        K_src[..., None, :, :],
    )
    d_src, z_src = G.depth_from_lam(lam_star, init.lines, K_src)
    ok = init.valid & (d_src > 0) & (z_src > 0) & torch.isfinite(d_src)
    d_src = torch.where(ok, d_src, torch.ones_like(d_src))
    fused = G.fuse_inverse_depth(d_src, ok.to(d_src.dtype), dim=-2)
    fused = torch.where(ok.any(-2), fused, init.depth)
    return fused, logits, d_samples


def _per_sample(fn: Callable[..., tuple[Tensor | None, ...]], *args: Tensor | None) -> Any:
    """``fn(*args)``, one sample of the batch dimension at a time when not training.

    For networks whose samples are independent (convolutions, per-image
    norms): the same outputs, concatenated, with the temporaries of one
    sample instead of all at once. ``None`` arguments and outputs pass through.
    """
    first = next(a for a in args if a is not None)
    if torch.is_grad_enabled() or first.shape[0] == 1:
        return fn(*args)
    parts = [
        fn(*(a[i : i + 1] if a is not None else None for a in args)) for i in range(first.shape[0])
    ]
    outputs: list[Tensor | None] = []
    for j in range(len(parts[0])):
        pieces = [p[j] for p in parts]
        outputs.append(
            None if pieces[0] is None else torch.cat([x for x in pieces if x is not None])
        )
    return tuple(outputs)


class _StageNet(nn.Module):
    def __init__(self, stage: StageConfig, cfg: ModelConfig, last: bool) -> None:
        super().__init__()
        self.cfg, self.stage = cfg, stage
        self.encoder = DisparityEncoder(stage, cfg.use_uncertainty, cfg.use_disparity_hidden)
        self.mda = (
            MultiViewDisparityAttention(
                stage.disp_dim, cfg.attn_dim, cfg.attn_heads, cfg.embed_dim, cfg.use_pose_embedding
            )
            if cfg.use_multiview_attention
            else None
        )
        self.update = UpdateBlock(stage, with_confidence=last)


def _normalised_poses(poses: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Scale normalisation (docs/design.md): the network runs in units of the mean baseline.

    Args:
        poses: ``(B, V, 4, 4)`` world-to-camera, view 0 the reference.

    Returns:
        ``(scale, src_T_ref, ref_T_src)``: ``(B,)`` the scene scale
        (:func:`gdmvs.geometry.scene_scale`, at least the smallest float32), and
        ``(B, V-1, 4, 4)`` relative poses with translations divided by it.
    """
    poses = poses.float()
    scale = G.scene_scale(poses).clamp_min(torch.finfo(torch.float32).tiny)
    poses_n = poses.clone()
    poses_n[..., :3, 3] = poses[..., :3, 3] / scale[:, None, None]
    src_T_ref = G.relative_pose(poses_n[:, :1], poses_n[:, 1:])
    return scale, src_T_ref, G.inverse_pose(src_T_ref)


class GDPoseMVS(nn.Module):
    """GD-PoseMVS: depth-range-free multi-view stereo with pose embedding.

    The forward reads top to bottom: scale normalisation, features, then per
    stage the range-free initialisation (coarse) or the previous stage's depth
    (fine) and ``for k in range(iters)``: positions, cost, encode, attend,
    update, fuse, upsample (docs/design.md).

    Args:
        config: sizes and component flags; defaults to ``ModelConfig()``.

    Example:
        >>> from gdmvs.config import preset
        >>> net = GDPoseMVS(preset("small")).eval()
        >>> K = torch.tensor([[40.0, 0, 23.5], [0, 40, 15.5], [0, 0, 1]]).expand(1, 3, 3, 3)
        >>> poses = torch.eye(4).repeat(1, 3, 1, 1)
        >>> poses[0, 1, 0, 3], poses[0, 2, 0, 3] = -0.1, 0.1
        >>> out = net(torch.rand(1, 3, 3, 32, 48), K, poses)
        >>> tuple(out.depth.shape), bool((out.depth > 0).all())
        ((1, 32, 48), True)
    """

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        cfg = config or ModelConfig()
        self.config = cfg
        c, f = cfg.coarse, cfg.fine
        self.fnet = Encoder(cfg.encoder_dims, c.feat_dim, f.feat_dim, "instance")
        self.cnet = Encoder(
            cfg.encoder_dims, c.hidden_dim + c.context_dim, f.hidden_dim + f.context_dim, "group"
        )
        self.coarse = _StageNet(c, cfg, last=False)
        self.fine = _StageNet(f, cfg, last=True)
        # Log of the correlation temperature of the global search (init="search").
        self.search_log_temp = (
            nn.Parameter(torch.tensor(_SEARCH_LOG_TEMPERATURE_INIT))
            if cfg.init == "search"
            else None
        )

    def forward(
        self,
        images: Tensor,
        K: Tensor,
        poses: Tensor,
        iters: tuple[int, int] | None = None,
        return_all: bool | None = None,
    ) -> ModelOutput:
        """Estimate the reference depth.

        Args:
            images: ``(B, V, 3, H, W)`` in [0, 1], view 0 the reference, ``V >= 2``.
            K: ``(B, V, 3, 3)`` intrinsics in pixels.
            poses: ``(B, V, 4, 4)`` world-to-camera.
            iters: ``(coarse, fine)`` iterations; defaults to the config's.
            return_all: upsample every iteration (for the sequence loss); defaults
                to ``self.training``.

        Returns:
            :class:`ModelOutput`.
        """
        cfg = self.config
        B, V, _, H, W = images.shape
        n_c, n_f = iters if iters is not None else (cfg.coarse.iters, cfg.fine.iters)
        all_iterations = self.training if return_all is None else return_all
        with _fp32(images):
            scale, src_T_ref, ref_T_src = _normalised_poses(poses)
            K = K.float()
        f16, f4, c16, c4 = self._features(images)
        Hp, Wp = -(-H // 16) * 16, -(-W // 16) * 16  # the padded size the features cover
        with _fp32(images):
            coarse_geo = self._geometry(K, src_T_ref, 16, Hp // 16, Wp // 16)
            depth0, search = self._initial_depth(coarse_geo, src_T_ref, f16, scale, V)
        coarse_up, _, _, _ = self._stage(
            self.coarse, coarse_geo, f16, c16, depth0, ref_T_src, n_c, all_iterations
        )
        with _fp32(images):
            fine_geo = self._geometry(K, src_T_ref, 4, Hp // 4, Wp // 4)
        depth_c = coarse_up[-1].detach().reshape(B, -1)
        fine_up, fine_hidden, mask, seen = self._stage(
            self.fine, fine_geo, f4, c4, depth_c, ref_T_src, n_f, all_iterations
        )
        conf_logits = self._confidence_logits(fine_hidden, mask)[:, :H, :W]
        s = scale[:, None, None]
        fine = [d[:, :H, :W] * s for d in fine_up]
        h4, w4, h16, w16 = -(-H // 4), -(-W // 4), -(-H // 16), -(-W // 16)
        return ModelOutput(
            depth=fine[-1],
            confidence=torch.sigmoid(conf_logits),
            confidence_logits=conf_logits,
            coarse_depths=[d[:, :h4, :w4] * s for d in coarse_up],
            fine_depths=fine,
            init_depth=(depth0.reshape(B, *coarse_geo.size) * s)[:, :h16, :w16],
            scale=scale,
            search=search,
            seen=stride_nearest(seen.reshape(B, *fine_geo.size), 4, (H, W)),
        )

    def _features(self, images: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Matching features of every view and context features of the reference.

        Args:
            images: ``(B, V, 3, H, W)``.

        Returns:
            ``(f16, f4, c16, c4)``: ``(B V, C, Hp/16, Wp/16)``, ``(B V, C, Hp/4, Wp/4)``
            and the reference's ``(B, C, ., .)`` at both strides, where ``(Hp, Wp)``
            is ``(H, W)`` padded (replicated right and bottom, which keeps ``K``) to
            a multiple of 16.
        """
        B, V, _, H, W = images.shape
        Hp, Wp = -(-H // 16) * 16, -(-W // 16) * 16
        x = images.reshape(B * V, 3, H, W)
        if (Hp, Wp) != (H, W):
            x = F.pad(x, (0, Wp - W, 0, Hp - H), mode="replicate")
        # Inference encodes one image at a time (the norms are per image): the
        # same features with a fifth of the peak memory for five views.
        f16, f4 = _per_sample(self.fnet, x)
        c16, c4 = _per_sample(self.cnet, x.reshape(B, V, 3, Hp, Wp)[:, 0])
        return f16, f4, c16, c4

    def _initial_depth(
        self, geo: _Stage, src_T_ref: Tensor, f16: Tensor, scale: Tensor, V: int
    ) -> tuple[Tensor, InitSearch | None]:
        """The coarse stage's starting depth ``(B, N)`` (scale-normalised), and the search's.

        The midpoint of the visible epipolar segments (``G.initial_depth``), or,
        with ``init="search"``, the global search along them
        (:func:`search_initial_depth`; its samples returned in metric depth for the loss).
        """
        init = G.initial_depth(geo.pix, geo.K_ref, geo.K_src, src_T_ref, *geo.size)
        if self.search_log_temp is None:
            return init.depth, None
        f = f16.float().reshape(-1, V, *f16.shape[1:])
        depth0, logits, d_samples = search_initial_depth(
            f[:, 0], f[:, 1:], init, geo.K_src, self.config.init_samples, self.search_log_temp.exp()
        )
        s = scale[:, None, None, None]
        return depth0, InitSearch(logits, d_samples * s, init.valid, geo.size)

    def _confidence_logits(self, fine_hidden: Tensor, mask: Tensor | None) -> Tensor:
        """The confidence head on the last fine hidden state, upsampled: ``(B, 4h, 4w)`` float32."""
        conf = self.fine.update.confidence(fine_hidden)
        conf = convex_upsample(conf, mask, 4) if mask is not None else stride_upsample(conf, 4)
        return conf[:, 0].float()

    def _geometry(self, K: Tensor, src_T_ref: Tensor, stride: int, h: int, w: int) -> _Stage:
        cfg = self.config
        Ks = G.stride_intrinsics(K, stride)
        K_ref, K_src = Ks[:, :1], Ks[:, 1:]
        pix = G.pixel_grid(h, w, torch.float32, K.device)[None, None]
        lines = G.epipolar_lines(pix, K_ref, K_src, src_T_ref, h, w)
        lam_in, lam_out = G.clip_line_to_image(
            lines.origin, lines.direction, h, w, margin=cfg.line_margin * max(h, w)
        )
        lo = torch.maximum(lines.lam_min + cfg.edge_px, lam_in)
        hi = torch.minimum(lines.lam_max - cfg.edge_px, lam_out)
        valid = lines.valid & (hi > lo)
        zero = torch.zeros_like(lo)
        lo, hi = torch.where(valid, lo, zero), torch.where(valid, hi, zero)
        return _Stage(lines, lo, hi, valid, K_ref, K_src, pix, (h, w))

    def _encode(
        self,
        net: _StageNet,
        corr: Tensor,
        flow_in: Tensor,
        disp_hidden: Tensor | None,
        shape: tuple[int, int, int, int],
    ) -> tuple[Tensor, Tensor | None]:
        """The disparity encoder on each source's cost, uncertainty and flow (Sec. 3.3).

        Sources are independent in the encoder and the update: at inference
        they run one at a time (:func:`_per_sample`), which bounds the temporaries.
        """
        B, S, h, w = shape
        dtype = flow_in.dtype
        unc = uncertainty(corr, net.stage.levels) if self.config.use_uncertainty else None
        out: tuple[Tensor, Tensor | None] = _per_sample(
            net.encoder,
            corr.reshape(B * S, -1, h, w).to(dtype),
            unc.reshape(B * S, -1, h, w).to(dtype) if unc is not None else None,
            flow_in,
            disp_hidden,
        )
        return out

    def _stage(
        self,
        net: _StageNet,
        geo: _Stage,
        feats: Tensor,
        ctx: Tensor,
        depth: Tensor,
        ref_T_src: Tensor,
        iters: int,
        all_iterations: bool,
    ) -> tuple[list[Tensor], Tensor, Tensor | None, Tensor]:
        """Run one stage.

        Returns:
            The x4-upsampled depths, the fused hidden state, the last upsampling
            mask and ``(B, N)`` whether some source sees each pixel.
        """
        stage_cfg = net.stage
        B, S = ref_T_src.shape[:2]
        h, w = geo.size
        N = h * w
        feats = feats.reshape(B, S + 1, *feats.shape[1:])
        cost = EpipolarCost(feats[:, 0], feats[:, 1:], stage_cfg.levels, stage_cfg.radius)
        hidden_init, context_init = ctx[:, : stage_cfg.hidden_dim], ctx[:, stage_cfg.hidden_dim :]
        hidden = torch.tanh(hidden_init).repeat_interleave(S, dim=0)
        context = torch.relu(context_init).repeat_interleave(S, dim=0)
        disp_hidden = (
            torch.zeros(B * S, stage_cfg.disp_dim, h, w, dtype=hidden.dtype, device=hidden.device)
            if self.config.use_disparity_hidden
            else None
        )
        dtype = feats.dtype
        validf = geo.valid.to(dtype).reshape(B * S, 1, h, w)
        with _fp32(feats):
            lam0 = G.lam_from_depth(depth[:, None], geo.lines, geo.K_src, geo.lam_lo, geo.lam_hi)
        static = pose_static(ref_T_src, N) if self.config.use_pose_embedding else None

        outputs: list[Tensor] = []
        mask: Tensor | None = None
        fused_h = torch.tanh(hidden_init)
        lam_new = lam0
        for k in range(iters):
            # Positions and cost (float32 geometry).
            with _fp32(feats):
                d = depth.detach()
                lam = G.lam_from_depth(d[:, None], geo.lines, geo.K_src, geo.lam_lo, geo.lam_hi)
                flow = lam - lam0  # eq. 1
                corr = cost(geo.lines.origin, geo.lines.direction, lam)  # (B, S, LM, N)
                pose = pose_features(geo, d, lam, ref_T_src, static) if static is not None else None
            # Encode, attend, update.
            flow_in = torch.cat(
                [(flow / self.config.flow_scale).reshape(B * S, 1, h, w).to(dtype), validf], dim=1
            )
            disp, disp_hidden = self._encode(net, corr, flow_in, disp_hidden, (B, S, h, w))
            disp = _attend(net, disp, pose, (B, S, h, w))
            hidden, delta, logit = _per_sample(net.update, hidden, disp, context, flow_in)
            # Fuse the sources (float32), then upsample.
            with _fp32(feats):
                lam_new = torch.minimum(
                    torch.maximum(lam + delta.float().reshape(B, S, N), geo.lam_lo), geo.lam_hi
                )
                depth, inv, weight, seen = fuse_sources(
                    lam_new, geo, logit.float().reshape(B, S, N), depth
                )
            fused_h = _fuse_hidden(hidden, weight, seen, (B, S, h, w))
            if all_iterations or k == iters - 1:
                mask = net.update.upsample_mask(fused_h)
                up = convex_upsample(inv.reshape(B, 1, h, w), mask.float(), 4)
                outputs.append(1.0 / up[:, 0])
        if iters == 0:
            up = stride_upsample(1.0 / depth.reshape(B, 1, h, w).float(), 4)
            outputs.append(1.0 / up[:, 0])
        return outputs, fused_h, mask, _seen(geo, lam_new)
