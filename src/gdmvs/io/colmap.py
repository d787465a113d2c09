"""COLMAP sparse models (through pycolmap), and view selection from their 3D points.

COLMAP places the centre of the top-left pixel at ``(0.5, 0.5)``; gdmvs places
it at ``(0, 0)``. The reader therefore subtracts :data:`COLMAP_PIXEL_OFFSET`
from the principal point and the writer adds it back, so that a 3D point
projected with gdmvs's ``K`` lands on the same pixel as in COLMAP.

Only undistorted pinhole cameras (``PINHOLE``, ``SIMPLE_PINHOLE``) are read;
for any other camera model, undistort the images first with
``colmap image_undistorter``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from gdmvs.errors import InputError, InputTypeError
from gdmvs.io import SceneFormatError
from gdmvs.io._atomic import atomic_write
from gdmvs.io._common import as_matrices, fmt_float, require

__all__ = [
    "COLMAP_PIXEL_OFFSET",
    "ColmapModel",
    "find_colmap_model",
    "read_colmap_model",
    "select_views_colmap",
    "write_colmap_model",
    "write_colmap_text",
]

COLMAP_PIXEL_OFFSET = 0.5
"""COLMAP's coordinate of the top-left pixel centre; gdmvs's is 0."""

_MODEL_FILES = ("cameras.bin", "cameras.txt")


@dataclass(frozen=True)
class ColmapModel:
    """The registered images of a COLMAP model, sorted by name.

    Attributes:
        path: the model folder (holding ``cameras.bin`` or ``cameras.txt``).
        names: ``V`` image names, relative to the image folder.
        image_ids: ``V`` COLMAP image ids.
        K: ``(V, 3, 3)`` float64 intrinsics, gdmvs pixel convention.
        poses: ``(V, 4, 4)`` float64 world-to-camera poses (``cam_from_world``).
        sizes: ``(V, 2)`` int64 image ``(height, width)``.
        point_ids: ``V`` sorted int64 arrays: the 3D point ids each image observes.
        point3d_ids: ``(P,)`` sorted int64 ids of all 3D points.
        xyz: ``(P, 3)`` float64 world coordinates of the 3D points.
    """

    path: Path
    names: list[str]
    image_ids: list[int]
    K: npt.NDArray[np.float64]
    poses: npt.NDArray[np.float64]
    sizes: npt.NDArray[np.int64]
    point_ids: list[npt.NDArray[np.int64]]
    point3d_ids: npt.NDArray[np.int64]
    xyz: npt.NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.names)


def find_colmap_model(folder: str | os.PathLike[str]) -> Path:
    """Find the sparse model in a scene folder.

    Looks in ``folder`` itself, then ``folder/sparse/0``, then
    ``folder/sparse``, for ``cameras.bin`` or ``cameras.txt``.

    Args:
        folder: a scene folder or a model folder.

    Returns:
        The model folder.

    Raises:
        SceneFormatError: when none of them holds a model.

    Example:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> write_colmap_text(root / "sparse" / "0", ["a.png"], np.eye(3), np.eye(4)[None])
        >>> find_colmap_model(root).relative_to(root).as_posix()
        'sparse/0'
    """
    root = Path(folder)
    for cand in (root, root / "sparse" / "0", root / "sparse"):
        if any((cand / f).is_file() for f in _MODEL_FILES):
            return cand
    raise SceneFormatError(
        root, "no COLMAP model (cameras.bin or cameras.txt in ., sparse/0 or sparse)"
    )


def _cam_from_world(image: Any) -> npt.NDArray[np.float64]:
    """The 4x4 world-to-camera matrix of a pycolmap image, across pycolmap versions."""
    if hasattr(image, "cam_from_world"):
        rigid = image.cam_from_world
        # A method since pycolmap 3.12 (poses live on frames), a property before.
        if callable(rigid):
            rigid = rigid()
        m34 = np.asarray(rigid.matrix(), dtype=np.float64)
    else:  # pycolmap < 0.5
        m34 = np.concatenate(
            [np.asarray(image.rotmat(), dtype=np.float64), np.asarray(image.tvec)[:, None]], axis=1
        )
    return np.concatenate([m34, [[0.0, 0.0, 0.0, 1.0]]], axis=0)


def _has_pose(image: Any) -> bool:
    flag = getattr(image, "has_pose", True)
    return bool(flag() if callable(flag) else flag)


def read_colmap_model(folder: str | os.PathLike[str]) -> ColmapModel:
    """Read a COLMAP sparse model (``.bin`` or ``.txt``) with pycolmap.

    Args:
        folder: the model folder, or a scene folder holding ``sparse/0`` or
            ``sparse`` (see :func:`find_colmap_model`).

    Returns:
        The registered images sorted by name, with ``K`` shifted to gdmvs's
        pixel-centre convention (``cx - 0.5``, ``cy - 0.5``), their poses and
        the 3D points they observe.

    Raises:
        SceneFormatError: when there is no model, pycolmap cannot read it, it
            has no registered image, or a camera is not ``PINHOLE`` or
            ``SIMPLE_PINHOLE`` (the message names the model and says to run
            ``colmap image_undistorter``).
        ImportError: without pycolmap (``pip install "gdmvs[colmap]"``).

    Example:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> K = np.array([[100.0, 0, 31.5], [0, 100, 23.5], [0, 0, 1]])
        >>> write_colmap_text(root, ["b.png", "a.png"], K, np.stack([np.eye(4)] * 2))
        >>> model = read_colmap_model(root)
        >>> model.names, model.K[0, 0].tolist(), model.sizes[0].tolist()
        (['a.png', 'b.png'], [100.0, 0.0, 31.5], [48, 64])
    """
    pycolmap = require("pycolmap", "reading COLMAP models")
    model_dir = find_colmap_model(folder)
    try:
        rec = pycolmap.Reconstruction(model_dir)
    except Exception as exc:  # pycolmap raises RuntimeError, ValueError, ... by version
        raise SceneFormatError(model_dir, f"pycolmap cannot read the model ({exc})") from None
    cam_file = next(model_dir / f for f in _MODEL_FILES if (model_dir / f).is_file())
    images = sorted((im for im in rec.images.values() if _has_pose(im)), key=lambda im: im.name)
    if not images:
        raise SceneFormatError(model_dir, "the model has no registered image")
    Ks, poses, sizes = [], [], []
    for im in images:
        cam = rec.cameras[im.camera_id]
        model = str(getattr(cam, "model_name", None) or cam.model.name)
        p = np.asarray(cam.params, dtype=np.float64)
        if model == "PINHOLE":
            fx, fy, cx, cy = p[:4]
        elif model == "SIMPLE_PINHOLE":
            fx, cx, cy = p[:3]
            fy = fx
        else:
            raise SceneFormatError(
                cam_file,
                f"camera {im.camera_id} (image {im.name}) uses the {model} model; gdmvs reads "
                "only undistorted PINHOLE or SIMPLE_PINHOLE cameras: undistort the images with "
                "COLMAP's image undistorter first (colmap image_undistorter --image_path IMAGES "
                "--input_path SPARSE --output_path DENSE) and read DENSE",
            )
        Ks.append(
            [
                [fx, 0.0, cx - COLMAP_PIXEL_OFFSET],
                [0.0, fy, cy - COLMAP_PIXEL_OFFSET],
                [0.0, 0.0, 1.0],
            ]
        )
        poses.append(_cam_from_world(im))
        sizes.append((int(cam.height), int(cam.width)))
    index = {int(im.image_id): i for i, im in enumerate(images)}
    pids, xyz = [], []
    seen: list[list[int]] = [[] for _ in images]
    for pid, point in rec.points3D.items():
        pids.append(int(pid))
        xyz.append(np.asarray(point.xyz, dtype=np.float64))
        for el in point.track.elements:
            i = index.get(int(el.image_id))
            if i is not None:
                seen[i].append(int(pid))
    order = np.argsort(np.asarray(pids, dtype=np.int64), kind="stable")
    return ColmapModel(
        path=model_dir,
        names=[str(im.name) for im in images],
        image_ids=[int(im.image_id) for im in images],
        K=np.asarray(Ks, dtype=np.float64),
        poses=np.stack(poses),
        sizes=np.asarray(sizes, dtype=np.int64).reshape(-1, 2),
        point_ids=[np.unique(np.asarray(s, dtype=np.int64)) for s in seen],
        point3d_ids=np.asarray(pids, dtype=np.int64)[order],
        xyz=np.asarray(xyz, dtype=np.float64).reshape(-1, 3)[order],
    )


def select_views_colmap(
    model: ColmapModel,
    num_src: int = 4,
    theta0: float = 5.0,
    sigma1: float = 1.0,
    sigma2: float = 10.0,
) -> list[list[tuple[int, float]]]:
    """Choose source views by shared 3D points weighted by triangulation angle.

    The score of MVSNet's ``colmap2mvsnet`` converter: for reference ``i`` and
    candidate ``j``, the sum over the 3D points both observe of
    ``exp(-(theta - theta0)^2 / (2 sigma^2))``, where ``theta`` (degrees) is
    the angle at the point between the rays to the two camera centres and
    ``sigma`` is ``sigma1`` for ``theta <= theta0`` and ``sigma2`` above.

    Args:
        model: a model from :func:`read_colmap_model`.
        num_src: the most sources kept per view.
        theta0: the preferred triangulation angle, degrees.
        sigma1: the spread below ``theta0``, degrees.
        sigma2: the spread above ``theta0``, degrees.

    Returns:
        Per view (model order), up to ``num_src`` ``(index, score)`` pairs with
        score > 0, best first; ties go to the lower index.

    Example:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> poses = np.stack([np.eye(4)] * 3)
        >>> poses[:, 0, 3] = [0.0, -0.3, -3.0]
        >>> pts = np.array([[0.0, 0.0, 4.0], [0.1, 0.0, 4.0]])
        >>> K = np.array([[100.0, 0, 31.5], [0, 100, 23.5], [0, 0, 1]])
        >>> write_colmap_text(root, ["a", "b", "c"], K, poses, pts, [[0, 1, 2], [0, 1, 2]])
        >>> [[j for j, _ in s] for s in select_views_colmap(read_colmap_model(root), 1)]
        [[1], [0], [1]]
    """
    if int(num_src) < 1:
        raise InputError("num_src", "an integer >= 1", str(num_src))
    n = len(model)
    R, t = model.poses[:, :3, :3], model.poses[:, :3, 3]
    centres = -np.einsum("vji,vj->vi", R, t)
    obs_pt = np.concatenate(
        [np.searchsorted(model.point3d_ids, ids) for ids in model.point_ids]
        + [np.zeros(0, np.int64)]
    ).astype(np.int64)
    obs_im = np.concatenate(
        [np.full(len(ids), i, np.int64) for i, ids in enumerate(model.point_ids)]
        + [np.zeros(0, np.int64)]
    )
    score = np.zeros((n, n), dtype=np.float64)
    if len(obs_pt):
        order = np.lexsort((obs_im, obs_pt))
        pt, im = obs_pt[order], obs_im[order]
        starts = np.flatnonzero(np.r_[True, pt[1:] != pt[:-1]])
        lengths = np.diff(np.r_[starts, len(pt)])
        # Points with equally long tracks are handled together, all pairs at once.
        for length in np.unique(lengths[lengths >= 2]):
            first = starts[lengths == length]
            imgs = im[first[:, None] + np.arange(length)]  # (n_pts, L)
            rays = centres[imgs] - model.xyz[pt[first]][:, None, :]
            rays /= np.maximum(np.linalg.norm(rays, axis=-1, keepdims=True), 1e-300)
            a, b = np.triu_indices(int(length), 1)
            cos = np.clip(np.einsum("npk,npk->np", rays[:, a], rays[:, b]), -1.0, 1.0)
            theta = np.degrees(np.arccos(cos))
            sigma = np.where(theta <= theta0, sigma1, sigma2)
            w = np.exp(-((theta - theta0) ** 2) / (2.0 * sigma**2))
            np.add.at(score, (imgs[:, a], imgs[:, b]), w)
            np.add.at(score, (imgs[:, b], imgs[:, a]), w)
    out = []
    for i in range(n):
        ranked = np.argsort(-score[i], kind="stable")
        out.append(
            [(int(j), float(score[i, j])) for j in ranked[: int(num_src)] if score[i, j] > 0]
        )
    return out


def _rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` of a rotation matrix, ``w >= 0`` (COLMAP's order)."""
    import torch
    from kornia.geometry.conversions import rotation_matrix_to_quaternion

    q: np.ndarray = rotation_matrix_to_quaternion(torch.from_numpy(np.array(R, np.float64))).numpy()
    q = q / np.linalg.norm(q)
    sign = 1.0 if q[0] >= 0 else -1.0
    out: np.ndarray = sign * q
    return out


@dataclass(frozen=True)
class _ModelLayout:
    """A checked model: cameras in COLMAP's pixel convention, tracks and 2D points."""

    names: list[str]
    params: list[list[float]]  # fx, fy, cx, cy (COLMAP convention) per image
    sizes: list[tuple[int, int]]  # (H, W) per image
    poses: npt.NDArray[np.float64]  # (V, 4, 4)
    xyz: npt.NDArray[np.float64]  # (P, 3)
    points2d: list[list[tuple[float, float, int]]]  # per image: (u, v, 1-based point id)
    tracks: list[list[tuple[int, int]]]  # per point: (1-based image id, 2D point index)


def _model_layout(
    names: Sequence[str],
    K: npt.ArrayLike,
    poses: npt.ArrayLike,
    points3d: npt.ArrayLike | None,
    observations: Sequence[Sequence[int]] | None,
    image_size: tuple[int, int] | Sequence[tuple[int, int]] | None,
    pixel_offset: float,
) -> _ModelLayout:
    if isinstance(names, str):
        raise InputTypeError("names", "a sequence of image names", names)
    n = len(names)
    if n == 0:
        raise InputError("names", "at least one image name", "none")
    if len(set(names)) != n:
        raise InputError("names", "unique image names", "duplicates")
    for i, name in enumerate(names):
        if not name or any(c.isspace() for c in name):
            raise InputError("names", "a non-empty name without whitespace", repr(name), view=i)
    Ks = as_matrices(K, "K", (3, 3), count=n)
    P = as_matrices(poses, "poses", (4, 4), count=n)
    if image_size is None:
        sizes = [(round(2 * k[1, 2] + 1), round(2 * k[0, 2] + 1)) for k in Ks]
    else:
        arr = np.asarray(image_size, dtype=np.int64)
        arr = np.broadcast_to(arr, (n, 2)) if arr.shape == (2,) else arr
        if arr.shape != (n, 2) or (arr <= 0).any():
            raise InputError("image_size", f"(H, W) or {n} positive (H, W)", str(arr.shape))
        sizes = [(int(h), int(w)) for h, w in arr]
    if points3d is None:
        X = np.zeros((0, 3))
    else:
        try:
            X = np.asarray(points3d, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputTypeError("points3d", "a numeric (P, 3) array", points3d) from exc
        if X.ndim != 2 or X.shape[1] != 3 or not np.isfinite(X).all():
            raise InputError("points3d", "finite (P, 3)", str(X.shape))
    # Projections in COLMAP pixel coordinates.
    cam = np.einsum("vij,pj->vpi", P[:, :3, :3], X) + P[:, None, :3, 3]
    z = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.einsum("vij,vpj->vpi", Ks, cam)[..., :2] / z[..., None] + pixel_offset
    if observations is None:
        hw = np.asarray(sizes, dtype=np.float64)[:, None, :]
        inside = (uv[..., 0] >= 0) & (uv[..., 0] <= hw[..., 1]) & (uv[..., 1] >= 0)
        inside &= uv[..., 1] <= hw[..., 0]
        vis = inside & (z > 0)
        tracks = [np.flatnonzero(vis[:, p]).tolist() for p in range(len(X))]
    else:
        if len(observations) != len(X):
            raise InputError(
                "observations", f"{len(X)} view lists, one per point", str(len(observations))
            )
        tracks = []
        for p, views in enumerate(observations):
            vs = sorted({int(v) for v in views})
            if any(not 0 <= v < n for v in vs):
                raise InputError("observations", f"view indices in [0, {n})", str(views), view=p)
            if any(z[v, p] <= 0 for v in vs):
                raise InputError("observations", "views with the point in front", str(vs), view=p)
            tracks.append(vs)
    points2d: list[list[tuple[float, float, int]]] = [[] for _ in range(n)]
    track_items: list[list[tuple[int, int]]] = []
    for p, views in enumerate(tracks):
        items = []
        for v in views:
            items.append((v + 1, len(points2d[v])))
            points2d[v].append((float(uv[v, p, 0]), float(uv[v, p, 1]), p + 1))
        track_items.append(items)

    params = [
        [
            float(k[0, 0]),
            float(k[1, 1]),
            float(k[0, 2]) + pixel_offset,
            float(k[1, 2]) + pixel_offset,
        ]
        for k in Ks
    ]
    return _ModelLayout(list(names), params, sizes, P, X, points2d, track_items)


def _write_text_model(root: Path, m: _ModelLayout) -> None:
    """COLMAP's text format by hand (when pycolmap is missing or too old)."""
    cam_lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
    ]
    for i, (params, (h, w)) in enumerate(zip(m.params, m.sizes, strict=True)):
        cam_lines.append(f"{i + 1} PINHOLE {w} {h} " + " ".join(fmt_float(x) for x in params))
    img_lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
    ]
    for i, name in enumerate(m.names):
        q = _rotmat_to_qvec(m.poses[i, :3, :3])
        vals = " ".join(fmt_float(x) for x in [*q, *m.poses[i, :3, 3]])
        img_lines.append(f"{i + 1} {vals} {i + 1} {name}")
        img_lines.append(
            " ".join(f"{fmt_float(u)} {fmt_float(v)} {pid}" for u, v, pid in m.points2d[i])
        )
    pt_lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
    ]
    for p, items in enumerate(m.tracks):
        if not items:  # COLMAP keeps no point without an observation
            continue
        xyz = " ".join(fmt_float(x) for x in m.xyz[p])
        track = " ".join(f"{im} {idx}" for im, idx in items)
        pt_lines.append(f"{p + 1} {xyz} 128 128 128 0.0 {track}".rstrip())
    for fname, lines in (
        ("cameras.txt", cam_lines),
        ("images.txt", img_lines),
        ("points3D.txt", pt_lines),
    ):
        with atomic_write(root / fname) as tmp:
            tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")


def write_colmap_model(
    folder: str | os.PathLike[str],
    names: Sequence[str],
    K: npt.ArrayLike,
    poses: npt.ArrayLike,
    points3d: npt.ArrayLike | None = None,
    observations: Sequence[Sequence[int]] | None = None,
    *,
    image_size: tuple[int, int] | Sequence[tuple[int, int]] | None = None,
    pixel_offset: float = COLMAP_PIXEL_OFFSET,
    binary: bool = False,
) -> None:
    """Write a COLMAP sparse model, text or binary, through pycolmap where installed.

    One ``PINHOLE`` camera per image; ``K`` is in gdmvs's convention and
    written with COLMAP's ``+0.5`` principal point. The 2D observations are the
    exact projections of the 3D points. With pycolmap 3.12 or newer the model
    is a ``pycolmap.Reconstruction`` (one trivial rig per camera, one frame
    per image) written by pycolmap (``rigs``/``frames`` files included, which
    COLMAP before 3.12 ignores); without it the text files are written by
    gdmvs itself and ``binary=True`` raises ImportError. Each file is moved
    into place atomically.

    Args:
        folder: the model folder (created when missing).
        names: ``V`` image names without whitespace.
        K: ``(3, 3)`` or ``(V, 3, 3)`` intrinsics.
        poses: ``(V, 4, 4)`` world-to-camera poses.
        points3d: ``(P, 3)`` world points, or ``None`` for none.
        observations: per point, the view indices that see it; ``None`` uses
            every view where the point is in front and inside the image.
        image_size: ``(H, W)`` shared or per view; by default
            ``(round(2 cy + 1), round(2 cx + 1))`` of each ``K``.
        pixel_offset: added to the principal point: COLMAP's sparse convention
            by default; 0 for a dense workspace, whose depth maps COLMAP
            back-projects at integer pixel coordinates.
        binary: write ``.bin`` files instead of ``.txt`` (needs pycolmap).

    Raises:
        InputError: on inconsistent counts, bad names or shapes, or an
            observation behind its camera.
        ImportError: ``binary=True`` without pycolmap 3.12 or newer.

    Example:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> write_colmap_model(root, ["a.png"], np.eye(3), np.eye(4)[None], binary=True)
        >>> [p.name for p in sorted(root.iterdir()) if p.stem != "rigs" and p.stem != "frames"]
        ['cameras.bin', 'images.bin', 'points3D.bin']
    """
    m = _model_layout(names, K, poses, points3d, observations, image_size, pixel_offset)
    root = Path(folder)
    pycolmap = _pycolmap_with_rigs()
    if pycolmap is None:
        if binary:
            raise ImportError(
                "write_colmap_model(binary=True) needs pycolmap 3.12 or newer "
                '(pip install "gdmvs[colmap]")'
            )
        _write_text_model(root, m)
        _drop_other_format(root, ".txt")
        return
    _write_pycolmap_model(pycolmap, root, m, binary)


def write_colmap_text(
    folder: str | os.PathLike[str],
    names: Sequence[str],
    K: npt.ArrayLike,
    poses: npt.ArrayLike,
    points3d: npt.ArrayLike | None = None,
    observations: Sequence[Sequence[int]] | None = None,
    *,
    image_size: tuple[int, int] | Sequence[tuple[int, int]] | None = None,
    pixel_offset: float = COLMAP_PIXEL_OFFSET,
) -> None:
    """Write a COLMAP text model: :func:`write_colmap_model` with ``binary=False``.

    Example:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> write_colmap_text(root, ["a.png"], np.eye(3), np.eye(4)[None])
        >>> sorted(p.name for p in root.iterdir() if p.stem not in ("rigs", "frames"))
        ['cameras.txt', 'images.txt', 'points3D.txt']
    """
    write_colmap_model(
        folder,
        names,
        K,
        poses,
        points3d,
        observations,
        image_size=image_size,
        pixel_offset=pixel_offset,
    )


def _pycolmap_with_rigs() -> Any:
    """The pycolmap module if it has the rig/frame API (3.12+), else None."""
    try:
        import pycolmap
    except ImportError:
        return None
    rigs = hasattr(pycolmap.Reconstruction, "add_camera_with_trivial_rig")
    return pycolmap if rigs and hasattr(pycolmap.Reconstruction, "add_point3D_with_id") else None


def _write_pycolmap_model(pycolmap: Any, root: Path, m: _ModelLayout, binary: bool) -> None:
    rec = pycolmap.Reconstruction()
    for i, (params, (h, w)) in enumerate(zip(m.params, m.sizes, strict=True)):
        cam = pycolmap.Camera(model="PINHOLE", width=w, height=h, params=params, camera_id=i + 1)
        rec.add_camera_with_trivial_rig(cam)
    for i, name in enumerate(m.names):
        pts = pycolmap.Point2DList(
            [pycolmap.Point2D(np.array([u, v], np.float64)) for u, v, _ in m.points2d[i]]
        )
        image = pycolmap.Image(name=name, points2D=pts, camera_id=i + 1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(m.poses[i, :3, :4]))
    grey = np.full(3, 128, np.uint8)
    for p, items in enumerate(m.tracks):
        if not items:  # COLMAP keeps no point without an observation
            continue
        track = pycolmap.Track()
        for image_id, idx in items:
            track.add_element(image_id, idx)
        # Point ids are 1 + the row of points3d, as in the text writer; adding a
        # point also points its images' 2D points at it.
        point = pycolmap.Point3D(xyz=m.xyz[p], track=track, color=grey)
        rec.add_point3D_with_id(p + 1, point)
    # pycolmap writes into a folder: stage it beside the model, then move each file.
    root.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".gdmvs-model-", dir=root))
    try:
        (rec.write_binary if binary else rec.write_text)(str(stage))
        for f in sorted(stage.iterdir()):
            os.replace(f, root / f.name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    _drop_other_format(root, ".bin" if binary else ".txt")


def _drop_other_format(root: Path, kept: str) -> None:
    """Remove a previous model of the other format, which readers would prefer or mix."""
    other = ".txt" if kept == ".bin" else ".bin"
    for stem in ("cameras", "images", "points3D", "rigs", "frames"):
        (root / f"{stem}{other}").unlink(missing_ok=True)
