"""PLY point clouds: binary little-endian writing, and reading of what it writes.

:func:`write_ply` writes a ``vertex`` element with ``x y z`` (float32),
optionally ``nx ny nz`` (float32) and ``red green blue`` (uchar).
:func:`read_ply` reads the ``vertex`` element of binary (either byte order)
or ASCII files, provided it is the first element (the usual layout, with any
``face`` element after it).
"""

from __future__ import annotations

import os

import numpy as np
import numpy.typing as npt

from gdmvs.errors import InputError, InputTypeError
from gdmvs.io import SceneFormatError
from gdmvs.io._atomic import atomic_write

__all__ = ["read_ply", "write_ply"]

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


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
        >>> from pathlib import Path
        >>> path = Path(tempfile.mkdtemp()) / "cloud.ply"
        >>> xyz = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]], np.float32)
        >>> write_ply(path, xyz, rgb=np.array([[255, 0, 0], [0, 255, 0]], np.uint8))
        >>> cloud = read_ply(path)
        >>> cloud["xyz"].tolist(), cloud["rgb"][0].tolist()
        ([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]], [255, 0, 0])
    """
    pts = _points(xyz, "xyz", None)
    if pts is None:
        raise InputTypeError("xyz", "a real-valued (N, 3) array", xyz)
    n = pts.shape[0]
    if not np.isfinite(pts).all():
        raise InputError("xyz", "finite positions", "NaN or Inf")
    cols = _points(rgb, "rgb", n)
    nrm = _points(normals, "normals", n)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if nrm is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if cols is not None:
        if cols.dtype.kind == "f":
            if (cols < 0.0).any() or (cols > 1.0).any():
                raise InputError("rgb", "uint8, or float in [0, 1]", "floats outside [0, 1]")
            cols = np.round(cols * 255.0)
        elif (cols < 0).any() or (cols > 255).any():
            raise InputError("rgb", "values in [0, 255]", f"[{cols.min()}, {cols.max()}]")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(n, dtype=fields)
    for k, name in enumerate("xyz"):
        data[name] = pts[:, k]
    if nrm is not None:
        for k, name in enumerate(("nx", "ny", "nz")):
            data[name] = nrm[:, k]
    if cols is not None:
        for k, name in enumerate(("red", "green", "blue")):
            data[name] = cols[:, k]
    names = {"<f4": "float", "u1": "uchar"}
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment written by gdmvs",
        f"element vertex {n}",
    ]
    header += [f"property {names[t]} {name}" for name, t in fields]
    header.append("end_header")
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(data.tobytes())


def read_ply(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Read the vertices of a PLY file.

    Args:
        path: a ``.ply`` file, ``binary_little_endian``, ``binary_big_endian``
            or ``ascii``, whose first element is ``vertex``.

    Returns:
        ``"xyz"``: float32 ``(N, 3)``; ``"rgb"``: uint8 ``(N, 3)`` when the file
        has ``red green blue``; ``"normals"``: float32 ``(N, 3)`` when it has
        ``nx ny nz``. Other vertex properties are read and dropped.

    Raises:
        FileNotFoundError: when the file does not exist.
        SceneFormatError: on a bad header, an unsupported layout or a
            truncated file.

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
    with open(path, "rb") as f:
        raw = f.read()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise SceneFormatError(path, "not a PLY file (no 'ply' magic or no 'end_header')")
    nl = raw.find(b"\n", end)
    body = raw[nl + 1 :] if nl >= 0 else b""
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for n, line in enumerate(lines, 1):
        words = line.split()
        if not words or words[0] in ("ply", "comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            if words[1] == "list":
                elements[-1][2].append((words[-1], "list"))
            elif len(words) == 3 and words[1] in _TYPES:
                elements[-1][2].append((words[2], _TYPES[words[1]]))
            else:
                raise SceneFormatError(path, f"header line {n}: bad property {line.strip()!r}")
        else:
            raise SceneFormatError(path, f"header line {n}: unexpected {line.strip()!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise SceneFormatError(path, f"unsupported PLY format {fmt!r}")
    if not elements or elements[0][0] != "vertex":
        raise SceneFormatError(path, "the first element must be 'vertex'")
    _, count, props = elements[0]
    names = [p for p, _ in props]
    if any(t == "list" for _, t in props):
        raise SceneFormatError(path, "list properties in 'vertex' are not supported")
    for need in ("x", "y", "z"):
        if need not in names:
            raise SceneFormatError(path, f"the vertex element has no '{need}' property")
    if fmt == "ascii":
        rows = body.decode("ascii", errors="replace").split("\n")[:count]
        try:
            table = np.array([r.split()[: len(props)] for r in rows], dtype=np.float64)
            table = table.reshape(len(rows), -1) if rows else np.zeros((0, len(props)))
        except ValueError:
            raise SceneFormatError(path, "malformed ASCII vertex data") from None
        if table.shape != (count, len(props)):
            raise SceneFormatError(path, f"expected {count} vertices of {len(props)} values")
        cols = {name: table[:, k] for k, name in enumerate(names)}
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(name, order + t) for name, t in props])
        if len(body) < count * dtype.itemsize:
            raise SceneFormatError(
                path,
                f"truncated: {count} vertices need {count * dtype.itemsize} bytes, "
                f"the file holds {len(body)}",
            )
        data = np.frombuffer(body, dtype=dtype, count=count)
        cols = {name: data[name] for name in names}
    out = {"xyz": np.stack([cols[c] for c in "xyz"], axis=1).astype(np.float32)}
    if all(c in cols for c in ("red", "green", "blue")):
        out["rgb"] = np.stack([cols[c] for c in ("red", "green", "blue")], axis=1).astype(np.uint8)
    if all(c in cols for c in ("nx", "ny", "nz")):
        out["normals"] = np.stack([cols[c] for c in ("nx", "ny", "nz")], axis=1).astype(np.float32)
    return out
