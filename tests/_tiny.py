"""A tiny network configuration that keeps model tests fast."""

from gdmvs.config import ModelConfig, StageConfig

TINY = ModelConfig(
    coarse=StageConfig(3, 3, 2, 16, 16, 16, 16),
    fine=StageConfig(2, 2, 1, 8, 16, 8, 8),
    encoder_dims=(8, 8, 16, 16),
    attn_dim=16,
    attn_heads=2,
    embed_dim=8,
)
