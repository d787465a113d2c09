"""One error family for gdmvs, and the small checkers that raise it.

Every input mistake raises :class:`InputError` (a ``ValueError``) or
:class:`InputTypeError` (a ``TypeError``). Both carry the argument's name, the
view index where one applies, what was expected and what came, so that a
message reads like ``poses[2]: expected a rotation with det(R) = +1, got det = -1.0``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = [
    "GdmvsError",
    "InputError",
    "InputTypeError",
    "WeightsError",
    "check_finite",
    "check_shape",
    "where",
]


class GdmvsError(Exception):
    """Base class of every error gdmvs raises on purpose."""


def where(arg: str, view: int | None = None) -> str:
    """Format the place of a mistake: ``"poses"`` or ``"poses[2]"``.

    Example:
        >>> where("K", 3)
        'K[3]'
    """
    return arg if view is None else f"{arg}[{view}]"


class InputError(GdmvsError, ValueError):
    """A value that does not meet the documented conventions.

    Attributes:
        arg: the argument's name.
        view: the view index, or ``None`` when the mistake is not about one view.
        expected: what was expected, in words.
        got: what came, in words.
    """

    def __init__(self, arg: str, expected: str, got: str, view: int | None = None) -> None:
        self.arg, self.view, self.expected, self.got = arg, view, expected, got
        super().__init__(f"{where(arg, view)}: expected {expected}, got {got}")


class InputTypeError(GdmvsError, TypeError):
    """An argument of the wrong type (a path where an array belongs, say)."""

    def __init__(self, arg: str, expected: str, got: object, view: int | None = None) -> None:
        self.arg, self.view, self.expected = arg, view, expected
        self.got = type(got).__name__
        super().__init__(f"{where(arg, view)}: expected {expected}, got {self.got}")


class WeightsError(GdmvsError, ValueError):
    """A weights file that cannot be used, with the reason."""


def check_shape(x: torch.Tensor, arg: str, pattern: Sequence[int | str]) -> dict[str, int]:
    """Check ``x.shape`` against a pattern of sizes and names; return the named sizes.

    A name binds the size the first time it is met and must match afterwards;
    ``"*"`` accepts any size.

    Args:
        x: the tensor to check.
        arg: the argument's name for the message.
        pattern: e.g. ``("B", "V", 3, 3)``.

    Returns:
        The sizes bound to each name.

    Example:
        >>> check_shape(torch.zeros(2, 3, 3), "K", ("V", 3, 3))
        {'V': 2}
        >>> check_shape(torch.zeros(2, 4), "K", ("V", 3, 3))
        Traceback (most recent call last):
        ...
        gdmvs.errors.InputError: K: expected shape (V, 3, 3), got (2, 4)
    """
    want = "(" + ", ".join(str(p) for p in pattern) + ")"
    got = tuple(x.shape)
    if len(got) != len(pattern):
        raise InputError(arg, f"shape {want}", str(got))
    sizes: dict[str, int] = {}
    for p, g in zip(pattern, got, strict=True):
        if p == "*":
            continue
        if isinstance(p, int):
            if p != g:
                raise InputError(arg, f"shape {want}", str(got))
        elif sizes.setdefault(p, g) != g:
            raise InputError(arg, f"shape {want} with equal {p}", str(got))
    return sizes


def check_finite(x: torch.Tensor, arg: str, view_dim: int | None = None) -> None:
    """Raise :class:`InputError` naming the first view that holds NaN or Inf.

    Args:
        x: the tensor to check.
        arg: the argument's name for the message.
        view_dim: the dimension that indexes views, if any.

    Example:
        >>> check_finite(torch.tensor([[0.0], [float("nan")]]), "poses", view_dim=0)
        Traceback (most recent call last):
        ...
        gdmvs.errors.InputError: poses[1]: expected finite values, got NaN or Inf
    """
    finite = torch.isfinite(x)
    if bool(finite.all()):
        return
    view = None
    if view_dim is not None:
        bad = (~finite).movedim(view_dim, 0).reshape(x.shape[view_dim], -1).any(dim=1)
        view = int(torch.nonzero(bad)[0])
    raise InputError(arg, "finite values", "NaN or Inf", view)
