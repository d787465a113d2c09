"""Small helpers shared by the readers and writers of :mod:`gdmvs.io`."""

from __future__ import annotations

import importlib
import os
from types import ModuleType

import numpy as np
import numpy.typing as npt

from gdmvs.errors import InputError, InputTypeError

__all__ = ["as_matrices", "fmt_float", "require"]

# The optional dependency each lazily imported module comes from (pyproject extras).
_EXTRA = {
    "PIL": "io",
    "matplotlib": "io",
    "plyfile": "io",
    "pycolmap": "colmap",
    "scipy": "eval",
}


def require(module: str, purpose: str) -> ModuleType:
    """Import an optional dependency, or say which extra to install.

    Args:
        module: the importable name, e.g. ``"pycolmap"``.
        purpose: what it is needed for, for the message.

    Returns:
        The imported module.

    Raises:
        ImportError: naming ``pip install "gdmvs[extra]"``.

    Example:
        >>> require("numpy", "tests").__name__
        'numpy'
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        extra = _EXTRA.get(module.split(".")[0], "io")
        raise ImportError(
            f'{purpose} needs the optional dependency {module!r}: pip install "gdmvs[{extra}]"'
        ) from exc


def fmt_float(x: float) -> str:
    """Format a float so that reading it back gives the same float.

    Example:
        >>> fmt_float(0.1), fmt_float(2.0), fmt_float(1e-20)
        ('0.1', '2.0', '1e-20')
    """
    return repr(float(x))


def as_matrices(
    x: object, arg: str, shape: tuple[int, int], count: int | None = None
) -> npt.NDArray[np.float64]:
    """Convert ``x`` to a float64 stack ``(N, *shape)`` of finite matrices.

    A single matrix of ``shape`` is accepted and broadcast to ``count`` copies
    when ``count`` is given.

    Args:
        x: an array-like of shape ``shape`` or ``(N, *shape)``.
        arg: the argument's name for error messages.
        shape: the matrix shape, e.g. ``(3, 3)``.
        count: the required ``N``, if known.

    Returns:
        A new float64 array ``(N, *shape)``.

    Raises:
        InputTypeError: when ``x`` is not numeric.
        InputError: on a wrong shape or non-finite values.

    Example:
        >>> as_matrices(np.eye(3), "K", (3, 3), count=2).shape
        (2, 3, 3)
    """
    if isinstance(x, (str, bytes, os.PathLike)):
        raise InputTypeError(arg, "an array", x)
    try:
        a = np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputTypeError(arg, "a numeric array", x) from exc
    if a.shape == shape:
        a = np.broadcast_to(a, (count if count is not None else 1, *shape)).copy()
    want = f"shape {shape} or (N, {', '.join(map(str, shape))})"
    if a.ndim != 3 or a.shape[1:] != shape:
        raise InputError(arg, want, str(a.shape))
    if count is not None and a.shape[0] != count:
        raise InputError(arg, f"{count} matrices of shape {shape}", f"{a.shape[0]}")
    bad = ~np.isfinite(a).reshape(a.shape[0], -1).all(axis=1)
    if bad.any():
        raise InputError(arg, "finite values", "NaN or Inf", view=int(np.flatnonzero(bad)[0]))
    return a
