"""Photographic textures for the procedural scenes, from the photos scikit-image ships.

Real surfaces look like photographs, not like value noise: the training data
(``render_scene(..., photo_textures=True)``) textures some surfaces with crops
of these photos, mapped triplanarly onto each object's own frame so the
texture is consistent across views, and filtered from a mip pyramid by the
pixel footprint so it does not alias. The Middlebury "Motorcycle" pair that
``benchmarks/eval_real.py`` evaluates on is never used.

Needs scikit-image (the ``train`` extra); the photos are part of its wheel,
nothing is downloaded.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import Tensor

from gdmvs.errors import InputError

__all__ = ["PHOTO_NAMES", "photo_bank", "photo_colour"]

PHOTO_NAMES = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "immunohistochemistry",
    "hubble_deep_field",
    "brick",
    "grass",
    "gravel",
    "camera",
    "coins",
    "text",
    "page",
    "moon",
    "retina",
    "clock",
    "cell",
    "colorwheel",
)
"""The ``skimage.data`` photos used (none of them the evaluation pair)."""

_SIZE = 256  # the bank's photos are resized to this square size
_LEVELS = 6  # mip levels: 256 down to 8 texels


@functools.lru_cache(maxsize=1)
def photo_bank() -> tuple[Tensor, ...]:
    """Mip pyramids of the photos: per level ``l`` a ``(P, 3, 256 / 2^l, 256 / 2^l)`` tensor.

    Returns:
        ``_LEVELS`` float32 tensors in [0, 1]; greyscale photos are replicated to RGB.

    Raises:
        InputError: if scikit-image is not installed.
    """
    try:
        import skimage.data as data
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise InputError(
            "photo_textures", "scikit-image installed (pip install gdmvs[train])", "missing"
        ) from exc
    photos = []
    for name in PHOTO_NAMES:
        a = torch.as_tensor(getattr(data, name)()).float()
        if a.ndim == 2:
            a = a[..., None].expand(-1, -1, 3)
        x = a[..., :3].permute(2, 0, 1)[None] / 255.0
        x = F.interpolate(x, size=(_SIZE, _SIZE), mode="area")
        photos.append(x[0])
    level = torch.stack(photos)
    out = [level]
    for _ in range(_LEVELS - 1):
        out.append(F.avg_pool2d(out[-1], 2))
    return tuple(out)


def photo_colour(
    local: Tensor,
    normal: Tensor,
    footprint: Tensor,
    photo: Tensor,
    texels_per_unit: Tensor,
    angle: Tensor,
    gain: Tensor,
) -> Tensor:
    """Albedo of surface points textured with photos, triplanar in each object's frame.

    Args:
        local: ``(N, 3)`` hit points in their texture frames.
        normal: ``(N, 3)`` surface normals in the same frames.
        footprint: ``(N,)`` surface length one pixel covers at each hit.
        photo: ``(N,)`` int64 photo index in :data:`PHOTO_NAMES`.
        texels_per_unit: ``(N,)`` texture density (texels of the 256 px photo per unit length).
        angle: ``(N,)`` in-plane rotation of the texture, radians.
        gain: ``(N, 3)`` per-channel colour gain.

    Returns:
        ``(N, 3)`` albedo in [0, 1].
    """
    bank = photo_bank()
    axis = normal.abs().argmax(-1)
    # The two coordinates across the dominant normal axis.
    first = torch.where(axis == 0, local[:, 1], local[:, 0])
    second = torch.where(axis == 2, local[:, 1], local[:, 2])
    c, s = torch.cos(angle), torch.sin(angle)
    u = (c * first - s * second) * texels_per_unit / _SIZE
    v = (s * first + c * second) * texels_per_unit / _SIZE
    # Mirrored repeat: period 2 photo widths, continuous at the seams.
    u = 1 - (torch.remainder(u, 2.0) - 1).abs()
    v = 1 - (torch.remainder(v, 2.0) - 1).abs()
    level = (footprint * texels_per_unit).clamp_min(1.0).log2().round()
    level = level.clamp(0, _LEVELS - 1).long()
    out = torch.zeros(len(local), 3)
    for lv in range(_LEVELS):
        m = level == lv
        if not bool(m.any()):
            continue
        tex = bank[lv]  # (P, 3, s, s)
        idx = photo[m]
        rows = m.nonzero()[:, 0]
        grid = torch.stack([2 * u[m] - 1, 2 * v[m] - 1], dim=-1)
        for p in torch.unique(idx).tolist():
            sel = idx == p
            g = grid[sel].reshape(1, 1, -1, 2)
            col = F.grid_sample(
                tex[p : p + 1], g, mode="bilinear", padding_mode="border", align_corners=False
            )
            out[rows[sel]] = col[0, :, 0].T
    return (out * gain).clamp(0.0, 1.0)
