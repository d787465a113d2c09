"""PLY point clouds through ``plyfile`` (the ``io`` extra).

:func:`write_ply` writes a ``vertex`` element with ``x y z`` (float32),
optionally ``nx ny nz`` (float32) and ``red green blue`` (uchar), binary
little-endian. :func:`read_ply` reads the ``vertex`` element of any PLY file
``plyfile`` reads: binary of either byte order or ASCII, in any element
order, with list properties (faces, or lists on the vertices) ignored.
"""

from __future__ import annotations

import os
import shutil
import types
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from gdmvs.errors import InputError, InputTypeError
from gdmvs.io import SceneFormatError
from gdmvs.io._atomic import atomic_write, temporary_beside
from gdmvs.io._common import require

__all__ = ["PlyWriter", "read_ply", "write_ply"]


def _plyfile() -> Any:
    return require("plyfile", "reading and writing PLY point clouds")


def _points(x: npt.ArrayLike | None, arg: str, n: int | None) -> np.ndarray | None:
    if x is None:
        return None
    a = np.asarray(x)
    if a.dtype.kind not in "biuf":
        raise InputTypeError(arg, "a real-valued (N, 3) array", a)
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and a.shape[0] != n):
        want = "(N, 3)" if n is None else f"({n}, 3)"
        raise InputError(arg, f"shape {want}", str(a.shape))
    return a


def _vertex_dtype(rgb: bool, normals: bool) -> np.dtype:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if rgb:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    return np.dtype(fields)


def _vertex_records(
    xyz: npt.ArrayLike, rgb: npt.ArrayLike | None, normals: npt.ArrayLike | None
) -> np.ndarray:
    """Checked ``(N,)`` structured vertex records, little-endian, as PLY stores them."""
    pts = _points(xyz, "xyz", None)
    if pts is None:
        raise InputTypeError("xyz", "a real-valued (N, 3) array", xyz)
    n = pts.shape[0]
    if not np.isfinite(pts).all():
        raise InputError("xyz", "finite positions", "NaN or Inf")
    cols = _points(rgb, "rgb", n)
    nrm = _points(normals, "normals", n)
    if cols is not None:
        if cols.dtype.kind == "f":
            if (cols < 0.0).any() or (cols > 1.0).any():
                raise InputError("rgb", "uint8, or float in [0, 1]", "floats outside [0, 1]")
            cols = np.round(cols * 255.0)
        elif (cols < 0).any() or (cols > 255).any():
            raise InputError("rgb", "values in [0, 255]", f"[{cols.min()}, {cols.max()}]")
    data = np.empty(n, dtype=_vertex_dtype(cols is not None, nrm is not None))
    for k, name in enumerate("xyz"):
        data[name] = pts[:, k]
    if nrm is not None:
        for k, name in enumerate(("nx", "ny", "nz")):
            data[name] = nrm[:, k]
    if cols is not None:
        for k, name in enumerate(("red", "green", "blue")):
            data[name] = cols[:, k]
    return data


def _vertex_document(data: np.ndarray) -> Any:
    """The plyfile document of one ``vertex`` element, binary little-endian (header and data)."""
    ply = _plyfile()
    return ply.PlyData(
        [ply.PlyElement.describe(data, "vertex")],
        text=False,
        byte_order="<",
        comments=["written by gdmvs"],
    )


class PlyWriter:
    """Write a binary little-endian PLY point cloud in chunks, atomically.

    Memory holds one chunk at a time: the vertices go to a temporary file as
    they come, and closing writes plyfile's header (which needs the final
    count) and the vertices under the final name. On an exception inside the
    ``with`` block, or without :meth:`close`, nothing is left at ``path``
    (an existing file there stays as it was).

    Args:
        path: the destination ``.ply`` file.
        rgb: every chunk has ``(N, 3)`` colours (uint8, or float in [0, 1]).
        normals: every chunk has ``(N, 3)`` normals.

    Raises:
        ImportError: without plyfile (``pip install "gdmvs[io]"``), at
            construction.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "cloud.ply"
        >>> with PlyWriter(path, rgb=True) as ply:
        ...     ply.write(np.zeros((2, 3), np.float32), np.full((2, 3), 255, np.uint8))
        ...     ply.write(np.ones((1, 3), np.float32), np.zeros((1, 3), np.uint8))
        >>> ply.count, read_ply(path)["xyz"].tolist()
        (3, [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    """

    def __init__(
        self, path: str | os.PathLike[str], *, rgb: bool = False, normals: bool = False
    ) -> None:
        _plyfile()  # needed at close: fail now, before the caller computes any vertex
        self.path = Path(path)
        self.rgb, self.normals = bool(rgb), bool(normals)
        self.count = 0
        self._dtype = _vertex_dtype(self.rgb, self.normals)
        self._body_path = temporary_beside(self.path.with_suffix(".vertices"))
        self._body = open(self._body_path, "wb")  # closed in close() or abort()
        self._open = True

    def write(
        self,
        xyz: npt.ArrayLike,
        rgb: npt.ArrayLike | None = None,
        normals: npt.ArrayLike | None = None,
    ) -> None:
        """Append ``(N, 3)`` positions with their colours and normals (as declared).

        Raises:
            InputError: on a wrong shape, a chunk without the declared colours
                or normals (or with undeclared ones), or non-finite positions.
        """
        if not self._open:
            raise InputError("PlyWriter", "an open writer", "a closed one")
        for arg, value, declared in (("rgb", rgb, self.rgb), ("normals", normals, self.normals)):
            if (value is not None) != declared:
                want = "an (N, 3) array" if declared else "None (not declared at construction)"
                raise InputError(arg, want, "None" if value is None else "an array")
        data = _vertex_records(xyz, rgb, normals)
        self._body.write(data.tobytes())
        self.count += len(data)

    def close(self) -> None:
        """Write the file under its final name (header, then every vertex)."""
        if not self._open:
            return
        self._open = False
        self._body.close()
        try:
            doc = _vertex_document(np.empty(self.count, self._dtype))
            with atomic_write(self.path) as tmp, open(tmp, "wb") as out:
                out.write(doc.header.encode("ascii") + b"\n")
                with open(self._body_path, "rb") as body:
                    shutil.copyfileobj(body, out, 1 << 20)
        finally:
            self._body_path.unlink(missing_ok=True)

    def abort(self) -> None:
        """Drop everything written so far; ``path`` is left as it was."""
        if self._open:
            self._open = False
            self._body.close()
            self._body_path.unlink(missing_ok=True)

    def __enter__(self) -> PlyWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: types.TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_ply(
    path: str | os.PathLike[str],
    xyz: npt.ArrayLike,
    rgb: npt.ArrayLike | None = None,
    normals: npt.ArrayLike | None = None,
) -> None:
    """Write a point cloud as binary little-endian PLY, atomically.

    Args:
        path: the destination ``.ply`` file.
        xyz: ``(N, 3)`` positions, stored as float32.
        rgb: ``(N, 3)`` uint8 colours (float colours in ``[0, 1]`` are scaled
            to uint8), or ``None``.
        normals: ``(N, 3)`` normals, stored as float32, or ``None``.

    Raises:
        InputError: on a wrong shape, mismatched counts or non-finite positions.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "cloud.ply"
        >>> xyz = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]], np.float32)
        >>> write_ply(path, xyz, rgb=np.array([[255, 0, 0], [0, 255, 0]], np.uint8))
        >>> cloud = read_ply(path)
        >>> cloud["xyz"].tolist(), cloud["rgb"][0].tolist()
        ([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]], [255, 0, 0])
    """
    doc = _vertex_document(_vertex_records(xyz, rgb, normals))
    with atomic_write(path) as tmp:
        doc.write(str(tmp))


def read_ply(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Read the vertices of a PLY file.

    Args:
        path: a ``.ply`` file, ``binary_little_endian``, ``binary_big_endian``
            or ``ascii``, with a ``vertex`` element.

    Returns:
        ``"xyz"``: float32 ``(N, 3)``; ``"rgb"``: uint8 ``(N, 3)`` when the file
        has ``red green blue``; ``"normals"``: float32 ``(N, 3)`` when it has
        ``nx ny nz``. Other vertex properties, list properties and other
        elements are read and dropped.

    Raises:
        FileNotFoundError: when the file does not exist.
        SceneFormatError: on a bad header, a missing ``vertex`` element or
            coordinate, or a truncated file.
        ImportError: when plyfile is missing (``pip install "gdmvs[io]"``).

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> path = Path(tempfile.mkdtemp()) / "a.ply"
        >>> header = ["ply", "format ascii 1.0", "element vertex 1", "property float x",
        ...           "property float y", "property float z", "end_header", "1 2 3", ""]
        >>> _ = path.write_text(chr(10).join(header))
        >>> read_ply(path)["xyz"]
        array([[1., 2., 3.]], dtype=float32)
    """
    ply = _plyfile()
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{os.fspath(path)}: no such PLY file")
    try:
        doc = ply.PlyData.read(os.fspath(path))
    except (ply.PlyParseError, ValueError, EOFError, UnicodeDecodeError) as exc:
        raise SceneFormatError(
            path, f"not a readable PLY file (truncated or malformed): {exc}"
        ) from exc
    if "vertex" not in doc:
        raise SceneFormatError(path, "no 'vertex' element")
    data = doc["vertex"].data
    names = data.dtype.names or ()
    for need in ("x", "y", "z"):
        if need not in names:
            raise SceneFormatError(path, f"the vertex element has no '{need}' property")
    cols = {name: np.asarray(data[name]) for name in names if data.dtype[name].shape == ()}
    out = {"xyz": np.stack([cols[c] for c in "xyz"], axis=1).astype(np.float32)}
    if all(c in cols for c in ("red", "green", "blue")):
        out["rgb"] = np.stack([cols[c] for c in ("red", "green", "blue")], axis=1).astype(np.uint8)
    if all(c in cols for c in ("nx", "ny", "nz")):
        out["normals"] = np.stack([cols[c] for c in ("nx", "ny", "nz")], axis=1).astype(np.float32)
    return out
