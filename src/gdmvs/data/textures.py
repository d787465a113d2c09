"""The photographic textures, now :mod:`gdmvs.data.synthetic.textures` (this name keeps working)."""

from gdmvs.data.synthetic.textures import PHOTO_NAMES, photo_bank, photo_colour

__all__ = ["PHOTO_NAMES", "photo_bank", "photo_colour"]
