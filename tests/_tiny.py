"""A tiny network configuration and a tiny rig that keep model and API tests fast."""

import torch

from gdmvs.config import ModelConfig, StageConfig

TINY = ModelConfig(
    coarse=StageConfig(3, 3, 2, 16, 16, 16, 16),
    fine=StageConfig(2, 2, 1, 8, 16, 8, 8),
    encoder_dims=(8, 8, 16, 16),
    attn_dim=16,
    attn_heads=2,
    embed_dim=8,
)


API_H, API_W = 40, 56


def api_scene(views: int = 3):
    """Random images, one shared ``K`` and sideways poses: ``(V, 3, H, W), (3, 3), (V, 4, 4)``."""
    g = torch.Generator().manual_seed(1)
    images = torch.rand(views, 3, API_H, API_W, generator=g)
    K = torch.tensor([[50.0, 0, (API_W - 1) / 2], [0, 50.0, (API_H - 1) / 2], [0, 0, 1]])
    poses = torch.eye(4).repeat(views, 1, 1)
    for v in range(1, views):
        poses[v, 0, 3] = -0.1 * v
        poses[v, 1, 3] = 0.03 * v
    return images, K, poses
