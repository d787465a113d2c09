"""Atomic file writing shared by every writer in :mod:`gdmvs.io`.

A writer that fails halfway (a full disk, a bad array, Ctrl-C) must not leave a
truncated file under the final name, since a later run would read it as valid
data. Each writer therefore writes to a temporary file in the same folder (so
that the final :func:`os.replace` is a rename within one file system, which
POSIX and Windows make atomic) and renames it only once the write succeeded.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_write", "temporary_beside"]


def temporary_beside(path: str | os.PathLike[str]) -> Path:
    """Create an empty, uniquely named temporary file beside ``path``; return its path.

    The name is ``.<stem>.<12 hex digits>.tmp<suffix>``, the pattern that
    ``gdmvs depth`` sweeps away after a killed run. Parent folders are created
    when missing; the caller removes or renames the file.
    """
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = dest.with_name(f".{dest.stem}.{secrets.token_hex(6)}.tmp{dest.suffix}")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:  # pragma: no cover - 48 random bits collided
            continue
        os.close(fd)
        return tmp


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; move it onto ``path`` on success.

    The temporary name keeps the final suffix (``.png`` stays ``.png``), so
    libraries that choose a format from the extension still work. It is
    created with the usual ``0o666 & ~umask`` permissions, not the ``0o600``
    of :func:`tempfile.mkstemp`. On an exception the temporary file is removed,
    the destination is left as it was (absent or with its previous content),
    and the exception propagates. Parent folders are created when missing.

    Args:
        path: the destination file.

    Yields:
        The temporary path to write to. It exists (empty) when yielded.

    Example:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> with atomic_write(folder / "a.txt") as tmp:
        ...     _ = tmp.write_text("hello")
        >>> (folder / "a.txt").read_text()
        'hello'
        >>> try:
        ...     with atomic_write(folder / "b.txt") as tmp:
        ...         _ = tmp.write_text("half")
        ...         raise RuntimeError("disk full")
        ... except RuntimeError:
        ...     pass
        >>> sorted(p.name for p in folder.iterdir())
        ['a.txt']
    """
    dest = Path(path)
    tmp = temporary_beside(dest)
    try:
        yield tmp
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
