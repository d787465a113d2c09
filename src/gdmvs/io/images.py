"""Images on disk, and resizing or cropping them together with their intrinsics.

The intrinsics follow the pixel-centre convention: pixel ``(u, v)`` is the
centre of column ``u`` and row ``v``, so the image spans ``[-0.5, W - 0.5]``.
Resizing a ``W``-wide image to ``W'`` scales the *edges*, which gives
``u' = (u + 0.5) * s - 0.5`` with ``s = W' / W``, hence ``fx' = s * fx`` and
``cx' = (cx + 0.5) * s - 0.5``; cropping at ``(top, left)`` shifts the
principal point by ``(-left, -top)``.
"""

from __future__ import annotations

import os
from typing import Literal, get_args

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F

from gdmvs.errors import InputError, InputTypeError
from gdmvs.geometry import scale_intrinsics
from gdmvs.io import SceneFormatError
from gdmvs.io._atomic import atomic_write
from gdmvs.io._common import as_matrices, require

__all__ = ["crop_with_intrinsics", "load_image", "resize_with_intrinsics", "save_image"]

Resample = Literal["nearest", "bilinear", "bicubic", "lanczos", "box"]


def load_image(path: str | os.PathLike[str]) -> npt.NDArray[np.uint8]:
    """Load an image file as RGB uint8.

    Greyscale, palette, 16-bit and RGBA images are converted to RGB (alpha is
    dropped, not composited).

    Args:
        path: an image file pillow can decode (PNG, JPEG, ...).

    Returns:
        uint8 ``(H, W, 3)``.

    Raises:
        FileNotFoundError: when the file does not exist.
        SceneFormatError: when the file does not decode as an image.
        ImportError: without pillow (``pip install "gdmvs[io]"``).

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> path = Path(tempfile.mkdtemp()) / "a.png"
        >>> save_image(path, np.full((2, 3, 3), 7, dtype=np.uint8))
        >>> load_image(path).shape
        (2, 3, 3)
    """
    pil = require("PIL.Image", "load_image")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{os.fspath(path)}: no such image file")
    try:
        with pil.open(path) as img:
            img.load()
            if img.mode.startswith("I;16") or img.mode == "I":
                # 16-bit greyscale: keep the top 8 bits, as most viewers show it.
                wide = np.clip(np.asarray(img, dtype=np.int64), 0, 65535)
                grey = (wide >> 8).astype(np.uint8)
                return np.ascontiguousarray(np.repeat(grey[:, :, None], 3, axis=2))
            rgb = img.convert("RGB")
    except (OSError, ValueError, SyntaxError) as exc:
        # pillow raises UnidentifiedImageError (an OSError) for unknown formats and
        # OSError / SyntaxError / ValueError for truncated or corrupt data.
        raise SceneFormatError(path, f"does not decode as an image ({exc})") from None
    return np.array(rgb, dtype=np.uint8)  # a writable copy, not pillow's read-only buffer


def save_image(path: str | os.PathLike[str], image: npt.ArrayLike) -> None:
    """Save an image, atomically; the format follows the extension.

    Args:
        path: the destination (``.png`` is lossless, ``.jpg`` is not).
        image: uint8 ``(H, W, 3)`` or ``(H, W)``, or float in ``[0, 1]`` of
            those shapes (rounded to uint8).

    Raises:
        InputTypeError: on a non-numeric array.
        InputError: on another shape or float values outside ``[0, 1]``.
        ImportError: without pillow (``pip install "gdmvs[io]"``).

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> path = Path(tempfile.mkdtemp()) / "grey.png"
        >>> save_image(path, np.zeros((4, 4)))
        >>> load_image(path).shape
        (4, 4, 3)
    """
    pil = require("PIL.Image", "save_image")
    a = _as_uint8(image, "image")
    with atomic_write(path) as tmp:
        pil.fromarray(a).save(tmp)


def resize_with_intrinsics(
    image: npt.ArrayLike,
    K: npt.ArrayLike,
    size: tuple[int, int],
    resample: Resample = "bilinear",
) -> tuple[np.ndarray, npt.NDArray[np.float64]]:
    """Resize an image to ``size`` and adjust its intrinsics exactly.

    With ``sx = W' / W`` and ``sy = H' / H``: ``fx' = sx fx``, ``skew' = sx skew``,
    ``cx' = (cx + 0.5) sx - 0.5``, ``fy' = sy fy``, ``cy' = (cy + 0.5) sy - 0.5``,
    so that a 3D point projects to the same place on the resized image.

    ``"nearest"`` picks, for each output pixel, the input pixel whose area holds
    the output pixel's centre, and works on any dtype and channel count (use it
    for depth maps: it never mixes valid and invalid depths). ``"bilinear"`` and
    ``"bicubic"`` go through kornia's resize, antialiased when shrinking (a
    Gaussian of sigma ``(1/s - 1) / 2`` input pixels first, symmetric, so it
    moves nothing); ``"box"`` averages the input pixels each output pixel covers
    (exact for integer factors); ``"lanczos"`` goes through pillow. All of them
    filter in float32 and round integer images back to their dtype.

    Args:
        image: ``(H, W)`` or ``(H, W, C)``.
        K: ``(3, 3)`` intrinsics of ``image``.
        size: the output ``(H', W')``.
        resample: the filter.

    Returns:
        The resized image (same dtype and channel count) and its ``(3, 3)``
        float64 intrinsics.

    Raises:
        InputError: on a bad shape, size or filter name.

    Example:
        >>> K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
        >>> img, K2 = resize_with_intrinsics(np.zeros((48, 64, 3), np.uint8), K, (24, 32))
        >>> img.shape, K2[0].tolist()
        ((24, 32, 3), [50.0, 0.0, 15.5])
    """
    a = _as_image_array(image)
    Km = as_matrices(K, "K", (3, 3))[0]
    out_h, out_w = _as_size(size, "size")
    if resample not in get_args(Resample):
        raise InputError("resample", f"one of {', '.join(get_args(Resample))}", repr(resample))
    h, w = a.shape[:2]
    sx, sy = out_w / w, out_h / h
    K2 = scale_intrinsics(torch.from_numpy(np.array(Km, np.float64)), sx, sy).numpy()
    if (out_h, out_w) == (h, w):
        return a.copy(), K2
    if resample == "nearest":
        rows = np.minimum(((np.arange(out_h) + 0.5) / sy).astype(np.int64), h - 1)
        cols = np.minimum(((np.arange(out_w) + 0.5) / sx).astype(np.int64), w - 1)
        return np.ascontiguousarray(a[rows[:, None], cols[None, :]]), K2
    if resample == "lanczos":
        return _pil_resize(a, (out_h, out_w), resample), K2
    return _kornia_resize(a, (out_h, out_w), resample), K2


def crop_with_intrinsics(
    image: npt.ArrayLike, K: npt.ArrayLike, box: tuple[int, int, int, int]
) -> tuple[np.ndarray, npt.NDArray[np.float64]]:
    """Crop an image and shift its principal point.

    Args:
        image: ``(H, W)`` or ``(H, W, C)``.
        K: ``(3, 3)`` intrinsics of ``image``.
        box: ``(top, left, height, width)`` in pixels, inside the image.

    Returns:
        The crop ``(height, width[, C])`` (a copy) and its ``(3, 3)`` float64
        intrinsics: ``cx' = cx - left``, ``cy' = cy - top``.

    Raises:
        InputError: when the box leaves the image or is empty.

    Example:
        >>> K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
        >>> img, K2 = crop_with_intrinsics(np.zeros((48, 64)), K, (8, 16, 32, 32))
        >>> img.shape, K2[:2, 2].tolist()
        ((32, 32), [15.5, 15.5])
    """
    a = _as_image_array(image)
    Km = as_matrices(K, "K", (3, 3))[0]
    try:
        top, left, height, width = (int(v) for v in box)
    except (TypeError, ValueError) as exc:
        raise InputTypeError("box", "(top, left, height, width) integers", box) from exc
    h, w = a.shape[:2]
    if height <= 0 or width <= 0 or top < 0 or left < 0 or top + height > h or left + width > w:
        raise InputError(
            "box", f"(top, left, height, width) inside the {h}x{w} image", str(tuple(box))
        )
    K2 = Km.copy()
    K2[0, 2] = Km[0, 2] - left
    K2[1, 2] = Km[1, 2] - top
    return a[top : top + height, left : left + width].copy(), K2


def _as_image_array(image: npt.ArrayLike) -> np.ndarray:
    if isinstance(image, (str, bytes, os.PathLike)):
        raise InputTypeError("image", "an array (load files with load_image)", image)
    a = np.asarray(image)
    if a.dtype.kind not in "biuf":
        raise InputTypeError("image", "a real-valued array", a)
    if a.ndim not in (2, 3) or a.shape[0] == 0 or a.shape[1] == 0:
        raise InputError("image", "shape (H, W) or (H, W, C)", str(a.shape))
    return a


def _as_size(size: tuple[int, int], arg: str) -> tuple[int, int]:
    try:
        out_h, out_w = (int(v) for v in size)
    except (TypeError, ValueError) as exc:
        raise InputTypeError(arg, "(height, width) integers", size) from exc
    if out_h <= 0 or out_w <= 0:
        raise InputError(arg, "positive (height, width)", str(tuple(size)))
    return out_h, out_w


def _as_uint8(image: npt.ArrayLike, arg: str) -> npt.NDArray[np.uint8]:
    a = _as_image_array(image)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 3 and a.shape[2] not in (3, 4):
        raise InputError(arg, "shape (H, W), (H, W, 3) or (H, W, 4)", str(a.shape))
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a)
    if a.dtype.kind == "f":
        if not np.isfinite(a).all() or a.min() < 0.0 or a.max() > 1.0:
            raise InputError(arg, "float values in [0, 1]", f"range [{a.min()}, {a.max()}]")
        return np.ascontiguousarray(np.round(a * 255.0).astype(np.uint8))
    if a.min() < 0 or a.max() > 255:
        raise InputError(arg, "integer values in [0, 255]", f"range [{a.min()}, {a.max()}]")
    return np.ascontiguousarray(a.astype(np.uint8))


def _kornia_resize(a: np.ndarray, size: tuple[int, int], resample: str) -> np.ndarray:
    from kornia.geometry.transform import resize  # imported here: `import gdmvs` stays light

    modes = {"bilinear": "bilinear", "bicubic": "bicubic", "box": "area"}
    chans = a[..., None] if a.ndim == 2 else a
    x = torch.from_numpy(np.ascontiguousarray(chans, dtype=np.float32)).permute(2, 0, 1)[None]
    if modes[resample] == "area":
        y = F.interpolate(x, size=size, mode="area")
    else:
        y = resize(x, size, interpolation=modes[resample], align_corners=False, antialias=True)
    out = y[0].permute(1, 2, 0).numpy()
    out = out[..., 0] if a.ndim == 2 else out
    return _back_to_dtype(out, a.dtype)


def _back_to_dtype(out: np.ndarray, dtype: np.dtype) -> np.ndarray:
    if dtype.kind == "f":
        return np.ascontiguousarray(out.astype(dtype))
    info = np.iinfo(dtype)
    return np.ascontiguousarray(np.clip(np.round(out), info.min, info.max).astype(dtype))


def _pil_resize(a: np.ndarray, size: tuple[int, int], resample: str) -> np.ndarray:
    # Lanczos only: kornia has no Lanczos kernel. Each channel is filtered in float32.
    pil = require("PIL.Image", f"resize_with_intrinsics(resample={resample!r})")
    out_h, out_w = size
    chans = a[..., None] if a.ndim == 2 else a
    out = np.stack(
        [
            np.asarray(
                pil.fromarray(np.ascontiguousarray(chans[..., c], dtype=np.float32)).resize(
                    (out_w, out_h), pil.Resampling.LANCZOS
                )
            )
            for c in range(chans.shape[2])
        ],
        axis=-1,
    )
    out = out[..., 0] if a.ndim == 2 else out
    return _back_to_dtype(out, a.dtype)
