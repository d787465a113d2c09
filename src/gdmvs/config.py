"""The model configuration: one frozen dataclass, saved inside every weights file."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from gdmvs.errors import InputError

__all__ = ["PRESETS", "ModelConfig", "StageConfig", "preset"]


@dataclass(frozen=True)
class StageConfig:
    """Sizes of one refinement stage (coarse at 1/16, fine at 1/4).

    Attributes:
        iters: GRU iterations (paper: t_c = 8, t_f = 2).
        levels: pyramid levels L of the epipolar cost (eq. 5).
        radius: samples r on each side of the match; M = 2r + 1.
        feat_dim: channels of the matching features at this stage.
        hidden_dim: GRU hidden state channels.
        context_dim: context feature channels.
        disp_dim: channels of the disparity feature F^d and hidden state H^d.
    """

    iters: int
    levels: int
    radius: int
    feat_dim: int
    hidden_dim: int
    context_dim: int
    disp_dim: int

    @property
    def cost_dim(self) -> int:
        """Correlation channels, ``L (2r + 1)``."""
        return self.levels * (2 * self.radius + 1)


@dataclass(frozen=True)
class ModelConfig:
    """Every size of :class:`gdmvs.model.GDPoseMVS` and one flag per paper component.

    Attributes:
        coarse: the 1/16-resolution stage.
        fine: the 1/4-resolution stage.
        encoder_dims: channels of the shared encoder at 1/2, 1/4, 1/8, 1/16.
        attn_dim: width of the multi-view disparity attention.
        attn_heads: attention heads.
        embed_dim: width of the 2D positional and of the 3D pose encodings.
        use_pose_embedding: concatenate the 3D pose embedding before attention (Sec. 3.4).
        use_uncertainty: feed the variance-based uncertainty U_i (eq. 6).
        use_disparity_hidden: keep the per-source disparity hidden state H_i^d (Sec. 3.3).
        use_multiview_attention: run the Multi-view Disparity Attention (Sec. 3.4).
        init: the coarse stage's starting depth: ``"midpoint"`` of the visible
            epipolar segment (the paper's, Sec. 3.2) or ``"search"``, a
            soft-argmax of the 1/16 feature correlation over the whole visible
            segment (range-free too; docs/design.md).
        init_samples: ``"search"`` only: the most samples per segment; a
            segment gets one per feature pixel of its length, up to this.
        flow_scale: the epipolar flow (eq. 1) enters the networks divided by this.
        edge_px: positions stay this many stage pixels inside the positive-depth
            segment, so depths stay finite and positive near the epipole.
        line_margin: how far, as a fraction of the stage's larger side, a
            position may leave the source image.

    Example:
        >>> cfg = ModelConfig()
        >>> cfg.coarse.iters, cfg.fine.iters, cfg.coarse.cost_dim
        (8, 2, 36)
        >>> ModelConfig.from_json(cfg.to_json()) == cfg
        True
    """

    coarse: StageConfig = field(default_factory=lambda: StageConfig(8, 4, 4, 64, 64, 64, 64))
    fine: StageConfig = field(default_factory=lambda: StageConfig(2, 2, 2, 32, 48, 32, 32))
    encoder_dims: tuple[int, int, int, int] = (32, 48, 64, 96)
    attn_dim: int = 64
    attn_heads: int = 4
    embed_dim: int = 16
    use_pose_embedding: bool = True
    use_uncertainty: bool = True
    use_disparity_hidden: bool = True
    use_multiview_attention: bool = True
    init: str = "midpoint"
    init_samples: int = 128
    flow_scale: float = 8.0
    edge_px: float = 1e-2
    line_margin: float = 0.5

    def __post_init__(self) -> None:
        if self.init not in ("midpoint", "search"):
            raise InputError("ModelConfig.init", "'midpoint' or 'search'", repr(self.init))
        if not isinstance(self.init_samples, int) or self.init_samples < 2:
            raise InputError("ModelConfig.init_samples", "an int >= 2", repr(self.init_samples))
        for name in ("flow_scale", "edge_px", "line_margin"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not v > 0:
                raise InputError(f"ModelConfig.{name}", "a positive number", repr(v))
        for name in ("coarse", "fine"):
            stage = getattr(self, name)
            for f in dataclasses.fields(stage):
                v = getattr(stage, f.name)
                low = 0 if f.name in ("iters", "radius") else 1
                if not isinstance(v, int) or v < low:
                    raise InputError(f"ModelConfig.{name}.{f.name}", f"an int >= {low}", repr(v))
        if self.attn_dim % self.attn_heads:
            raise InputError(
                "ModelConfig.attn_dim",
                f"a multiple of attn_heads={self.attn_heads}",
                str(self.attn_dim),
            )
        if len(self.encoder_dims) != 4:
            raise InputError("ModelConfig.encoder_dims", "4 ints", repr(self.encoder_dims))

    def replace(self, **changes: Any) -> ModelConfig:
        """A copy with some fields changed (configs are never mutated)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (JSON-serialisable)."""
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        """JSON text, as stored in a weights file's metadata."""
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`~gdmvs.errors.InputError`."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise InputError(
                "ModelConfig", f"fields among {sorted(known)}", f"unknown {sorted(unknown)}"
            )
        kw = dict(d)
        for name in ("coarse", "fine"):
            if name in kw and isinstance(kw[name], dict):
                kw[name] = StageConfig(**kw[name])
        if "encoder_dims" in kw:
            kw["encoder_dims"] = tuple(kw["encoder_dims"])
        return cls(**kw)

    @classmethod
    def from_json(cls, text: str) -> ModelConfig:
        """Inverse of :meth:`to_json`."""
        return cls.from_dict(json.loads(text))


def _presets() -> dict[str, ModelConfig]:
    base = ModelConfig()
    small = ModelConfig(
        coarse=StageConfig(8, 4, 4, 48, 48, 48, 48),
        fine=StageConfig(2, 2, 2, 24, 32, 24, 24),
        encoder_dims=(24, 32, 48, 64),
        attn_dim=48,
        attn_heads=4,
    )
    pairwise = base.replace(
        use_pose_embedding=False,
        use_uncertainty=False,
        use_disparity_hidden=False,
        use_multiview_attention=False,
    )
    return {
        "base": base,
        "small": small,
        "pairwise": pairwise,
        "small-pairwise": small.replace(
            use_pose_embedding=False,
            use_uncertainty=False,
            use_disparity_hidden=False,
            use_multiview_attention=False,
        ),
    }


PRESETS: dict[str, ModelConfig] = _presets()


def preset(name: str) -> ModelConfig:
    """A named configuration: ``base``, ``small``, ``pairwise`` or ``small-pairwise``.

    ``pairwise`` turns every paper component off: sources are refined
    independently and fused by weighted sum, the DispMVS-like baseline.

    Example:
        >>> preset("pairwise").use_multiview_attention
        False
    """
    try:
        return PRESETS[name]
    except KeyError:
        raise InputError("preset", f"one of {sorted(PRESETS)}", repr(name)) from None
