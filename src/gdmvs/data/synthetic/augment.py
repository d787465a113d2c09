"""Photometric augmentation of rendered views (kornia), seeded per item."""

from __future__ import annotations

import functools

import torch
from torch import Tensor


@functools.lru_cache(maxsize=1)
def _augmenter() -> torch.nn.Module:
    """The kornia pipeline of :func:`photometric_augment`, built once (it keeps no state)."""
    import kornia.augmentation as KA

    return torch.nn.Sequential(
        KA.ColorJiggle(0.15, 0.15, 0.15, 0.02, p=0.8),
        KA.RandomGamma((0.85, 1.2), p=0.5),
        KA.RandomGaussianBlur((5, 5), (0.1, 1.2), p=0.3),
        KA.RandomGaussianNoise(std=0.015, p=0.4),
        KA.RandomJPEG(jpeg_quality=(40.0, 95.0), p=0.3),
    )


def photometric_augment(images: Tensor, seed: int) -> Tensor:
    """Per-view photometric changes a real camera makes, reproducible from ``seed``.

    Brightness, contrast, saturation and hue jitter, gamma, blur, noise and
    JPEG artefacts, drawn independently for every view with
    ``kornia.augmentation``; geometry (and so the depth) is untouched.

    Args:
        images: ``(V, 3, H, W)`` in [0, 1].
        seed: seeds the draws (the global RNG is left as it was).

    Returns:
        ``(V, 3, H, W)`` in [0, 1].
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        out: Tensor = _augmenter()(images)
    return out.clamp(0.0, 1.0).contiguous()
