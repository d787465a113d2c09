"""MVSNet-format scenes: ``images/``, ``cams/XXXXXXXX_cam.txt`` and ``pair.txt``.

A cams file holds the world-to-camera ``extrinsic`` 4x4 block, the
``intrinsic`` 3x3 block (pixels), and usually a depth line, in one of the
layouts in use: ``DEPTH_MIN DEPTH_INTERVAL``, ``DEPTH_MIN DEPTH_INTERVAL
DEPTH_NUM`` or ``DEPTH_MIN DEPTH_INTERVAL DEPTH_NUM DEPTH_MAX``::

    extrinsic
    r11 r12 r13 t1
    r21 r22 r23 t2
    r31 r32 r33 t3
    0 0 0 1

    intrinsic
    fx 0 cx
    0 fy cy
    0 0 1

    425.0 2.5 192 905.0

The depth line is parsed and returned separately: gdmvs never gives it to the
model. Intrinsics are taken as stored (the files carry no pixel convention).

``pair.txt`` gives, per reference view, its source views best first::

    N
    ref_id
    M src_id score src_id score ...
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from gdmvs.errors import InputError, InputTypeError
from gdmvs.io import SceneFormatError
from gdmvs.io._atomic import atomic_write
from gdmvs.io._common import as_matrices, fmt_float

__all__ = [
    "DepthLine",
    "MVSNetCamera",
    "MVSNetScene",
    "read_cam",
    "read_mvsnet_scene",
    "read_pair",
    "select_views_geometric",
    "write_cam",
    "write_mvsnet_scene",
    "write_pair",
]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
_VIEW_STEM = re.compile(r"^\d+$")


@dataclass(frozen=True)
class DepthLine:
    """The depth line of a cams file, in whichever layout it came.

    Attributes:
        depth_min: the first depth hypothesis.
        depth_interval: the spacing of depth hypotheses.
        depth_num: the number of hypotheses, when given.
        depth_max: the last hypothesis, when given.
    """

    depth_min: float
    depth_interval: float
    depth_num: int | None = None
    depth_max: float | None = None

    def values(self) -> list[float]:
        """The numbers as they appear in the file.

        Example:
            >>> DepthLine(425.0, 2.5, 192).values()
            [425.0, 2.5, 192]
        """
        out: list[float] = [self.depth_min, self.depth_interval]
        if self.depth_num is not None:
            out.append(self.depth_num)
            if self.depth_max is not None:
                out.append(self.depth_max)
        elif self.depth_max is not None:
            raise InputError("depth_line", "depth_num whenever depth_max is given", "None")
        return out


@dataclass(frozen=True)
class MVSNetCamera:
    """One cams file.

    Attributes:
        K: ``(3, 3)`` float64 intrinsics in pixels.
        pose: ``(4, 4)`` float64 world-to-camera ``[R|t; 0 0 0 1]``.
        depth: the depth line, or ``None`` when the file has none.
    """

    K: npt.NDArray[np.float64]
    pose: npt.NDArray[np.float64]
    depth: DepthLine | None = None


@dataclass(frozen=True)
class MVSNetScene:
    """An MVSNet-format scene folder, cameras read, images not loaded.

    Views are sorted by id; ``sources`` index into that order.

    Attributes:
        root: the scene folder.
        view_ids: ``V`` ids, from the image names (``00000003.jpg`` is 3).
        image_paths: ``V`` image files.
        cam_paths: ``V`` cams files.
        K: ``(V, 3, 3)`` float64 intrinsics.
        poses: ``(V, 4, 4)`` float64 world-to-camera poses.
        depth_lines: ``V`` depth lines (``None`` where a file has none).
        sources: per view, its source view indices from ``pair.txt``, best
            first (empty for a view ``pair.txt`` does not list as reference).
        scores: the matching ``pair.txt`` scores.
        pair_path: the ``pair.txt`` read.
        skipped: ``(file, reason)`` of each view left out by a lenient read
            (``strict=False``): an image without a readable cams file, or a
            view ``pair.txt`` names that has no image. Empty when strict.
    """

    root: Path
    view_ids: list[int]
    image_paths: list[Path]
    cam_paths: list[Path]
    K: npt.NDArray[np.float64]
    poses: npt.NDArray[np.float64]
    depth_lines: list[DepthLine | None]
    sources: list[list[int]]
    scores: list[list[float]]
    pair_path: Path
    skipped: list[tuple[Path, str]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.view_ids)


def _tokens(path: str | os.PathLike[str]) -> list[tuple[str, int]]:
    """Return the whitespace-separated tokens of a text file with their line numbers."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise SceneFormatError(path, "not a text file") from None
    return [(tok, n) for n, line in enumerate(text.splitlines(), 1) for tok in line.split()]


def _number(path: str | os.PathLike[str], tok: str, line: int, what: str) -> float:
    try:
        x = float(tok)
    except ValueError:
        msg = f"line {line}: expected a number ({what}), got {tok!r}"
        raise SceneFormatError(path, msg) from None
    if not math.isfinite(x):
        raise SceneFormatError(path, f"line {line}: {what} is {tok}, expected a finite number")
    return x


def _integer(path: str | os.PathLike[str], tok: str, line: int, what: str) -> int:
    x = _number(path, tok, line, what)
    if x != int(x):
        raise SceneFormatError(path, f"line {line}: expected an integer ({what}), got {tok!r}")
    return int(x)


def _check_camera(path: str | os.PathLike[str], K: np.ndarray, pose: np.ndarray) -> None:
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise SceneFormatError(path, f"extrinsic: last row must be 0 0 0 1, got {pose[3].tolist()}")
    R = pose[:3, :3]
    # Loose: cams files often store 6 decimals.
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-3) or np.linalg.det(R) <= 0:
        raise SceneFormatError(
            path, "extrinsic: the 3x3 block is not a rotation (orthonormal, det +1)"
        )
    if not np.allclose(K[2], [0.0, 0.0, 1.0], atol=1e-9) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SceneFormatError(
            path, f"intrinsic: expected fx > 0, fy > 0 and last row 0 0 1, got {K.tolist()}"
        )


def read_cam(path: str | os.PathLike[str]) -> MVSNetCamera:
    """Read an MVSNet cams file.

    Args:
        path: a ``XXXXXXXX_cam.txt`` file.

    Returns:
        The intrinsics, the world-to-camera pose and the depth line, if any
        (2, 3 or 4 numbers; see the module docstring).

    Raises:
        FileNotFoundError: when the file does not exist.
        SceneFormatError: on a missing block, a malformed number, a pose that
            is not ``[R|t; 0 0 0 1]`` with a rotation ``R``, or ``K`` without
            positive focal lengths.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "00000000_cam.txt"
        >>> K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> write_cam(path, K, np.eye(4), DepthLine(425.0, 2.5, 192, 902.5))
        >>> cam = read_cam(path)
        >>> cam.K[0].tolist()
        [500.0, 0.0, 320.0]
        >>> cam.depth
        DepthLine(depth_min=425.0, depth_interval=2.5, depth_num=192, depth_max=902.5)
    """
    toks = _tokens(path)
    words = [t.lower() for t, _ in toks]
    for key in ("extrinsic", "intrinsic"):
        if key not in words:
            raise SceneFormatError(path, f"no '{key}' block")
    i_ext, i_int = words.index("extrinsic"), words.index("intrinsic")
    if i_ext != 0 or i_int != 17:
        raise SceneFormatError(
            path, "expected 'extrinsic' and 16 numbers, then 'intrinsic' and 9 numbers"
        )
    pose = np.array(
        [_number(path, t, n, "extrinsic") for t, n in toks[1:17]], dtype=np.float64
    ).reshape(4, 4)
    if len(toks) < 27:
        raise SceneFormatError(path, "the 'intrinsic' block has fewer than 9 numbers")
    K = np.array(
        [_number(path, t, n, "intrinsic") for t, n in toks[18:27]], dtype=np.float64
    ).reshape(3, 3)
    rest = toks[27:]
    depth: DepthLine | None = None
    if len(rest) == 1 or len(rest) > 4:
        line = rest[0][1]
        raise SceneFormatError(
            path,
            f"line {line}: the depth line must hold 2, 3 or 4 numbers "
            f"(DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]), got {len(rest)}",
        )
    if rest:
        nums = [_number(path, t, n, "depth line") for t, n in rest[:2]]
        num = _integer(path, *rest[2], "DEPTH_NUM") if len(rest) >= 3 else None
        dmax = _number(path, *rest[3], "DEPTH_MAX") if len(rest) == 4 else None
        depth = DepthLine(nums[0], nums[1], num, dmax)
    _check_camera(path, K, pose)
    return MVSNetCamera(K=K, pose=pose, depth=depth)


def write_cam(
    path: str | os.PathLike[str],
    K: npt.ArrayLike,
    pose: npt.ArrayLike,
    depth: DepthLine | None = None,
) -> None:
    """Write an MVSNet cams file, atomically, with exact round-trip numbers.

    The layout matches MVSNet's line-indexed readers: ``extrinsic`` on line 0,
    ``intrinsic`` on line 6, the depth line (when given) on line 11.

    Args:
        path: the destination file.
        K: ``(3, 3)`` intrinsics in pixels.
        pose: ``(4, 4)`` world-to-camera pose.
        depth: the depth line to write, or ``None`` for none.

    Raises:
        InputError: on wrong shapes or non-finite values.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "00000000_cam.txt"
        >>> write_cam(path, np.eye(3), np.eye(4))
        >>> print(path.read_text().splitlines()[6])
        intrinsic
    """
    Km = as_matrices(K, "K", (3, 3), count=1)[0]
    P = as_matrices(pose, "pose", (4, 4), count=1)[0]
    lines = ["extrinsic"]
    lines += [" ".join(fmt_float(x) for x in row) for row in P]
    lines += ["", "intrinsic"]
    lines += [" ".join(fmt_float(x) for x in row) for row in Km]
    if depth is not None:
        vals = depth.values()
        text = [fmt_float(v) for v in vals]
        if depth.depth_num is not None:
            text[2] = str(int(depth.depth_num))
        lines += ["", " ".join(text)]
    with atomic_write(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")


def read_pair(path: str | os.PathLike[str]) -> dict[int, list[tuple[int, float]]]:
    """Read a ``pair.txt`` view-selection file.

    Args:
        path: the ``pair.txt`` file.

    Returns:
        For each reference view id, in file order, its ``(source_id, score)``
        pairs in file order (best first by convention).

    Raises:
        FileNotFoundError: when the file does not exist.
        SceneFormatError: on malformed numbers, counts that do not match, a
            reference listed twice, or a view listed as its own source.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "pair.txt"
        >>> write_pair(path, {0: [(1, 0.5)], 1: [(0, 0.5)]})
        >>> read_pair(path)
        {0: [(1, 0.5)], 1: [(0, 0.5)]}
    """
    toks = _tokens(path)
    if not toks:
        raise SceneFormatError(path, "empty; expected the number of views on the first line")
    it = iter(toks)
    n_views = _integer(path, *next(it), "number of views")
    pairs: dict[int, list[tuple[int, float]]] = {}

    def take(what: str) -> tuple[str, int]:
        try:
            return next(it)
        except StopIteration:
            raise SceneFormatError(
                path, f"ends early: {n_views} views announced, file ends while reading {what}"
            ) from None

    for _ in range(n_views):
        tok, line = take("a reference id")
        ref = _integer(path, tok, line, "reference view id")
        if ref in pairs:
            raise SceneFormatError(path, f"line {line}: view {ref} is listed twice as reference")
        count = _integer(path, *take(f"the source count of view {ref}"), "source count")
        if count < 0:
            raise SceneFormatError(path, f"line {line + 1}: negative source count {count}")
        srcs: list[tuple[int, float]] = []
        for _ in range(count):
            tok, line = take(f"the sources of view {ref}")
            src = _integer(path, tok, line, "source view id")
            if src == ref:
                raise SceneFormatError(path, f"line {line}: view {ref} is listed as its own source")
            score = _number(path, *take(f"the sources of view {ref}"), "score")
            srcs.append((src, score))
        pairs[ref] = srcs
    extra = next(it, None)
    if extra is not None:
        raise SceneFormatError(
            path, f"line {extra[1]}: unexpected {extra[0]!r} after the {n_views} announced views"
        )
    return pairs


def write_pair(
    path: str | os.PathLike[str], pairs: Mapping[int, Sequence[tuple[int, float]]]
) -> None:
    """Write a ``pair.txt`` file, atomically.

    Args:
        path: the destination file.
        pairs: for each reference view id, its ``(source_id, score)`` pairs,
            best first; written in the mapping's order.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "pair.txt"
        >>> write_pair(path, {0: [(1, 2.0), (2, 1.0)]})
        >>> print(path.read_text(), end="")
        1
        0
        2 1 2.0 2 1.0
    """
    lines = [str(len(pairs))]
    for ref, srcs in pairs.items():
        lines.append(str(int(ref)))
        items = [f"{int(s)} {fmt_float(score)}" for s, score in srcs]
        lines.append(" ".join([str(len(items)), *items]))
    with atomic_write(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")


def select_views_geometric(
    poses: npt.ArrayLike, num_src: int = 10
) -> list[list[tuple[int, float]]]:
    """Choose source views from the cameras alone, for scenes without 3D points.

    The score of source ``j`` for reference ``i`` prefers cameras that look the
    same way and sit at the typical camera spacing::

        score = exp(-a^2 / (2 * 30deg^2)) * x * exp(1 - x),    x = |C_i - C_j| / d

    where ``a`` is the angle between the optical axes (score 0 from 90 deg),
    ``C`` the camera centres and ``d`` the median distance of each camera to
    its nearest neighbour. The distance term peaks (at 1) at ``x = 1`` and
    vanishes for a camera at the same place, which gives no parallax.

    Args:
        poses: ``(V, 4, 4)`` world-to-camera poses.
        num_src: the most sources kept per view.

    Returns:
        Per view, up to ``num_src`` ``(index, score)`` pairs with score > 0,
        best first.

    Example:
        >>> poses = np.stack([np.eye(4)] * 3)
        >>> poses[:, 0, 3] = [0.0, -1.0, -3.0]  # centres at x = 0, 1, 3
        >>> [[j for j, _ in s] for s in select_views_geometric(poses, 2)]
        [[1, 2], [0, 2], [1, 0]]
    """
    P = as_matrices(poses, "poses", (4, 4))
    if int(num_src) < 1:
        raise InputError("num_src", "an integer >= 1", str(num_src))
    R, t = P[:, :3, :3], P[:, :3, 3]
    centres = -np.einsum("vji,vj->vi", R, t)
    axes = R[:, 2, :]  # the camera z axis in world coordinates
    cos = np.clip(axes @ axes.T, -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    n = len(P)
    if n < 2:
        return [[]]
    off = dist + np.diag(np.full(n, np.inf))
    nearest = off.min(axis=1)
    scale = float(np.median(nearest[nearest > 0])) if (nearest > 0).any() else 1.0
    x = dist / scale
    score = np.exp(-(angle**2) / (2 * 30.0**2)) * x * np.exp(1.0 - x)
    score[angle >= 90.0] = 0.0
    np.fill_diagonal(score, 0.0)
    out = []
    for i in range(n):
        order = np.argsort(-score[i], kind="stable")
        out.append([(int(j), float(score[i, j])) for j in order[: int(num_src)] if score[i, j] > 0])
    return out


def read_mvsnet_scene(
    folder: str | os.PathLike[str],
    *,
    image_dir: str | None = None,
    cam_dir: str = "cams",
    pair_path: str | os.PathLike[str] | None = None,
    strict: bool = True,
) -> MVSNetScene:
    """Read the cameras and view selection of an MVSNet-format scene folder.

    Views are the images named by a number (``00000000.jpg``, ``.jpeg`` or
    ``.png``); other files (BlendedMVS's ``00000000_masked.jpg``) are ignored.

    Args:
        folder: the scene folder.
        image_dir: the image folder inside ``folder``; by default ``images``
            or, failing that, ``blended_images`` (BlendedMVS).
        cam_dir: the cams folder inside ``folder``.
        pair_path: the view-selection file; by default ``folder/pair.txt`` or,
            failing that, ``folder/cams/pair.txt`` (BlendedMVS).
        strict: raise on a view that cannot be used; ``False`` leaves it
            out instead and lists it in ``skipped`` (an image whose cams file
            is missing or malformed; a ``pair.txt`` entry naming a view that
            has no image, as a reference or as a source), so that one broken
            view costs only itself. Errors of the scene as a whole (no images,
            no or a malformed ``pair.txt``) raise either way.

    Returns:
        The scene, views sorted by id.

    Raises:
        FileNotFoundError: when ``folder`` does not exist.
        SceneFormatError: naming the file, for: no image folder or no images,
            an image without its cams file, a malformed cams or pair file, a
            missing ``pair.txt``, or a ``pair.txt`` naming a view that has no
            image.

    Example:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> K = np.array([[50.0, 0, 15.5], [0, 50, 11.5], [0, 0, 1]])
        >>> poses = np.stack([np.eye(4), np.eye(4)])
        >>> poses[1, 0, 3] = -0.1
        >>> write_mvsnet_scene(root, np.zeros((2, 24, 32, 3), np.uint8), K, poses)
        >>> scene = read_mvsnet_scene(root)
        >>> scene.view_ids, scene.sources
        ([0, 1], [[1], [0]])
    """
    root = Path(folder)
    if not root.is_dir():
        raise FileNotFoundError(f"{os.fspath(root)}: no such scene folder")
    candidates = [image_dir] if image_dir is not None else ["images", "blended_images"]
    img_root = next((root / c for c in candidates if (root / c).is_dir()), None)
    if img_root is None:
        raise SceneFormatError(root, f"no image folder ({' or '.join(candidates)}/)")
    found: dict[int, Path] = {}
    for p in sorted(img_root.iterdir()):
        if p.suffix.lower() not in IMAGE_SUFFIXES or not _VIEW_STEM.match(p.stem):
            continue
        vid = int(p.stem)
        if vid in found:
            raise SceneFormatError(p, f"view {vid} has two images: {found[vid].name} and {p.name}")
        found[vid] = p
    if not found:
        raise SceneFormatError(img_root, "no images named like 00000000.jpg or 00000000.png")
    skipped: list[tuple[Path, str]] = []
    view_ids, image_paths, cam_paths, cams = [], [], [], []
    for vid in sorted(found):
        img = found[vid]
        cam_path = root / cam_dir / f"{img.stem}_cam.txt"
        try:
            if not cam_path.is_file():
                raise SceneFormatError(cam_path, f"missing: the image {img} has no cams file")
            cam = read_cam(cam_path)
        except SceneFormatError as exc:
            if strict:
                raise
            skipped.append((img, str(exc)))
            continue
        view_ids.append(vid)
        image_paths.append(img)
        cam_paths.append(cam_path)
        cams.append(cam)
    if not view_ids:
        raise SceneFormatError(root / cam_dir, "no image has a usable cams file")
    if pair_path is None:
        options = [root / "pair.txt", root / cam_dir / "pair.txt"]
        pair_file = next((p for p in options if p.is_file()), options[0])
    else:
        pair_file = Path(pair_path)
    if not pair_file.is_file():
        raise SceneFormatError(pair_file, "missing: an MVSNet scene needs a pair.txt")
    pairs = read_pair(pair_file)
    index = {v: i for i, v in enumerate(view_ids)}
    sources: list[list[int]] = [[] for _ in view_ids]
    scores: list[list[float]] = [[] for _ in view_ids]

    def no_image(vid: int) -> str:
        return f"names view {vid}, which has no image in {img_root}"

    missing: set[int] = set()
    for ref, srcs in pairs.items():
        for vid in [ref, *(s for s, _ in srcs)]:
            if vid not in found:
                if strict:
                    raise SceneFormatError(pair_file, no_image(vid))
                missing.add(vid)
        if ref not in index:
            continue
        kept = [(s, score) for s, score in srcs if s in index]
        sources[index[ref]] = [index[s] for s, _ in kept]
        scores[index[ref]] = [score for _, score in kept]
    skipped += [(pair_file, no_image(vid)) for vid in sorted(missing)]
    return MVSNetScene(
        root=root,
        view_ids=view_ids,
        image_paths=image_paths,
        cam_paths=cam_paths,
        K=np.stack([c.K for c in cams]),
        poses=np.stack([c.pose for c in cams]),
        depth_lines=[c.depth for c in cams],
        sources=sources,
        scores=scores,
        pair_path=pair_file,
        skipped=skipped,
    )


def write_mvsnet_scene(
    folder: str | os.PathLike[str],
    images: Sequence[npt.ArrayLike] | npt.NDArray[np.uint8],
    K: npt.ArrayLike,
    poses: npt.ArrayLike,
    depths: Sequence[npt.ArrayLike] | npt.NDArray[np.floating] | None = None,
    pairs: Sequence[Sequence[int] | Sequence[tuple[int, float]]] | None = None,
    *,
    num_src: int = 10,
) -> None:
    """Write an MVSNet-format scene: ``images/``, ``cams/``, ``pair.txt``, ``depths/``.

    View ``i`` becomes ``images/{i:08d}.png`` and ``cams/{i:08d}_cam.txt``;
    each depth map becomes ``depths/{i:08d}.pfm``. When depths are given, each
    cams file gets a depth line spanning the valid depths of its view with 192
    hypotheses, for MVSNet tools that need one (gdmvs ignores it).

    Args:
        folder: the scene folder (created when missing).
        images: ``V`` uint8 ``(H, W, 3)`` images (or float in ``[0, 1]``).
        K: ``(3, 3)`` or ``(V, 3, 3)`` intrinsics.
        poses: ``(V, 4, 4)`` world-to-camera poses.
        depths: ``V`` ``(H, W)`` depth maps (0 where invalid), or ``None``.
        pairs: per view, its source indices best first, either plain indices
            or ``(index, score)`` pairs; ``None`` chooses them with
            :func:`select_views_geometric`.
        num_src: the most sources per view when ``pairs`` is ``None``.

    Raises:
        InputError: on inconsistent counts, bad shapes, or a pair naming a
            view that does not exist.

    Example:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> write_mvsnet_scene(root, np.zeros((2, 8, 8, 3), np.uint8), np.eye(3),
        ...                    np.stack([np.eye(4)] * 2), pairs=[[1], [0]])
        >>> sorted(p.name for p in (root / "cams").iterdir())
        ['00000000_cam.txt', '00000001_cam.txt']
    """
    from gdmvs.io.images import save_image
    from gdmvs.io.pfm import write_pfm

    if isinstance(images, (str, bytes, os.PathLike)):
        raise InputTypeError("images", "a sequence of (H, W, 3) arrays", images)
    n = len(images)
    if n == 0:
        raise InputError("images", "at least one image", "none")
    Ks = as_matrices(K, "K", (3, 3), count=n)
    P = as_matrices(poses, "poses", (4, 4), count=n)
    if depths is not None and len(depths) != n:
        raise InputError("depths", f"{n} depth maps, one per image", str(len(depths)))
    if pairs is None:
        chosen = select_views_geometric(P, num_src)
    else:
        if len(pairs) != n:
            raise InputError("pairs", f"{n} source lists, one per image", str(len(pairs)))
        chosen = []
        for i, srcs in enumerate(pairs):
            items: list[tuple[int, float]] = []
            for rank, s in enumerate(srcs):
                j, score = s if isinstance(s, tuple) else (s, float(len(srcs) - rank))
                if not 0 <= int(j) < n or int(j) == i:
                    raise InputError(
                        "pairs", f"source indices in [0, {n}) other than {i}", str(j), view=i
                    )
                items.append((int(j), float(score)))
            chosen.append(items)
    root = Path(folder)
    for i in range(n):
        save_image(root / "images" / f"{i:08d}.png", images[i])
        depth_line = None
        if depths is not None:
            d = np.asarray(depths[i], dtype=np.float32)
            if d.ndim != 2:
                raise InputError("depths", "shape (H, W)", str(d.shape), view=i)
            write_pfm(root / "depths" / f"{i:08d}.pfm", d)
            valid = d[np.isfinite(d) & (d > 0)]
            if valid.size:
                lo, hi = float(valid.min()), float(valid.max())
                depth_line = DepthLine(lo, (hi - lo) / 191.0, 192, hi)
        write_cam(root / "cams" / f"{i:08d}_cam.txt", Ks[i], P[i], depth_line)
    write_pair(root / "pair.txt", {i: chosen[i] for i in range(n)})
