"""PFM (portable float map) depth maps, as MVSNet-style datasets store them.

The format: a text header ``PF`` (3 channels) or ``Pf`` (1 channel), then
``width height``, then a scale whose sign gives the byte order (negative:
little endian), then raw float32 samples with the rows stored bottom to top.
"""

from __future__ import annotations

import os
import re

import numpy as np
import numpy.typing as npt

from gdmvs.errors import InputError, InputTypeError
from gdmvs.io import SceneFormatError
from gdmvs.io._atomic import atomic_write

__all__ = ["read_pfm", "write_pfm"]

_HEADER = re.compile(rb"^(PF|Pf)\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s")


def read_pfm(path: str | os.PathLike[str]) -> npt.NDArray[np.float32]:
    """Read a PFM file in either byte order.

    Args:
        path: the ``.pfm`` file.

    Returns:
        float32 ``(H, W)`` for a ``Pf`` file or ``(H, W, 3)`` for a ``PF``
        file, top row first, in native byte order. Values are returned as
        stored (depth maps may hold 0, Inf or NaN where invalid).

    Raises:
        FileNotFoundError: when the file does not exist.
        SceneFormatError: on a bad header or a truncated file.

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> path = Path(tempfile.mkdtemp()) / "depth.pfm"
        >>> depth = np.arange(6, dtype=np.float32).reshape(2, 3)
        >>> write_pfm(path, depth)
        >>> read_pfm(path)
        array([[0., 1., 2.],
               [3., 4., 5.]], dtype=float32)
    """
    with open(path, "rb") as f:
        data = f.read()
    # The header is three whitespace-separated lines; one whitespace byte ends it.
    m = _HEADER.match(data[:256])
    if m is None:
        raise SceneFormatError(path, "not a PFM file (expected 'PF' or 'Pf', width, height, scale)")
    channels = 3 if m.group(1) == b"PF" else 1
    width, height = int(m.group(2)), int(m.group(3))
    try:
        scale = float(m.group(4))
    except ValueError:
        raise SceneFormatError(path, f"bad PFM scale {m.group(4).decode()!r}") from None
    if scale == 0.0:
        raise SceneFormatError(path, "PFM scale is 0, which gives no byte order")
    dtype = np.dtype("<f4" if scale < 0 else ">f4")
    count = width * height * channels
    body = data[m.end() :]
    if len(body) < count * 4:
        raise SceneFormatError(
            path,
            f"truncated PFM: {width}x{height}x{channels} needs {count * 4} bytes, "
            f"the file holds {len(body)}",
        )
    values = np.frombuffer(body, dtype=dtype, count=count).astype(np.float32)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(np.flipud(values.reshape(shape)))


def write_pfm(path: str | os.PathLike[str], array: npt.ArrayLike) -> None:
    """Write a float map as little-endian PFM, atomically.

    Args:
        path: the destination ``.pfm`` file (parent folders are created).
        array: ``(H, W)``, ``(H, W, 1)`` or ``(H, W, 3)`` real values, stored
            as float32, top row first.

    Raises:
        InputTypeError: when ``array`` is not real-valued.
        InputError: on another shape.

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> path = Path(tempfile.mkdtemp()) / "rgb.pfm"
        >>> write_pfm(path, np.ones((4, 5, 3)))
        >>> read_pfm(path).shape
        (4, 5, 3)
    """
    a = np.asarray(array)
    if a.dtype.kind not in "biuf":
        raise InputTypeError("array", "a real-valued array", a)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)) or 0 in a.shape:
        raise InputError("array", "shape (H, W), (H, W, 1) or (H, W, 3)", str(a.shape))
    height, width = a.shape[:2]
    header = f"{'PF' if a.ndim == 3 else 'Pf'}\n{width} {height}\n-1.0\n".encode("ascii")
    body = np.ascontiguousarray(np.flipud(a), dtype="<f4").tobytes()
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        f.write(header)
        f.write(body)
