"""The training dataset of procedural scenes."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from gdmvs.data.synthetic._common import HELDOUT_FIRST_SEED, RIGS, Rig
from gdmvs.data.synthetic._random import _Draw, _generator, _splitmix64
from gdmvs.data.synthetic.augment import photometric_augment
from gdmvs.data.synthetic.render import _check_args, render_scene
from gdmvs.errors import InputError


class SyntheticDataset(torch.utils.data.Dataset[dict[str, Tensor]]):
    """Map-style dataset of procedural scenes; item ``i`` renders seed ``seed_offset + i``.

    Scenes are rendered on the fly (a few tens of milliseconds at 128 x 160), so
    use DataLoader workers for throughput.

    Args:
        length: number of scenes.
        height: image height H.
        width: image width W.
        num_views: views per scene V.
        rig: as in :func:`render_scene` (ignored when ``rigs`` is given).
        seed_offset: seed of item 0; all seeds must stay below
            :data:`HELDOUT_FIRST_SEED`.
        rigs: draw each item's rig from these (stream 6 of its seed).
        photo_textures: as in :func:`render_scene`.
        augment: apply :func:`photometric_augment` to each item.

    Raises:
        InputError: if the seeds reach into the held-out range, or for bad sizes.

    Example:
        >>> ds = SyntheticDataset(4, height=16, width=20, num_views=2)
        >>> len(ds), tuple(ds[3]["depths"].shape)
        (4, (2, 16, 20))
    """

    def __init__(
        self,
        length: int,
        height: int = 128,
        width: int = 160,
        num_views: int = 5,
        rig: Rig = "random",
        seed_offset: int = 0,
        rigs: Sequence[str] | None = None,
        photo_textures: bool = False,
        augment: bool = False,
    ) -> None:
        _check_args(height, width, num_views, rig)
        for r in rigs or ():
            _check_args(height, width, num_views, r)
        if rigs is not None and len(rigs) == 0:
            raise InputError("rigs", f"at least one of {RIGS}", "an empty sequence")
        if length < 0 or seed_offset < 0 or seed_offset + length > HELDOUT_FIRST_SEED:
            raise InputError(
                "length, seed_offset",
                f"0 <= seed_offset and seed_offset + length <= {HELDOUT_FIRST_SEED}",
                f"length={length}, seed_offset={seed_offset}",
            )
        self.length, self.height, self.width = length, height, width
        self.num_views, self.rig, self.seed_offset = num_views, rig, seed_offset
        self.rigs = tuple(rigs) if rigs is not None else None
        self.photo_textures, self.augment = photo_textures, augment

    def __len__(self) -> int:
        return self.length

    def rig_of(self, seed: int) -> str:
        """The rig item ``seed`` is rendered with."""
        if self.rigs is None:
            return self.rig
        return self.rigs[_Draw(_generator(seed, 6)).i(0, len(self.rigs) - 1)]

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        """Render item ``i``: ``images`` (V, 3, H, W), ``depths`` (V, H, W), ``K``, ``poses``."""
        if not -self.length <= i < self.length:
            raise IndexError(f"index {i} out of range for {self.length} scenes")
        seed = self.seed_offset + (i % self.length)
        rig: Any = self.rig_of(seed)
        scene = render_scene(
            seed, self.height, self.width, self.num_views, rig, photo_textures=self.photo_textures
        )
        item = scene.to_dict()
        if self.augment:
            item["images"] = photometric_augment(item["images"], _splitmix64(seed) % 2**62)
        return item
