"""One scene type for every input format: names, image paths, cameras, sources.

Images are not loaded here: a pipeline loads the reference and its sources one
reference at a time, so that memory stays bounded on large scenes.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

from gdmvs.errors import InputError
from gdmvs.io import SceneFormatError
from gdmvs.io.colmap import find_colmap_model, read_colmap_model, select_views_colmap
from gdmvs.io.mvsnet import read_mvsnet_scene, select_views_geometric

__all__ = ["Scene", "SceneFormat", "detect_format", "load_scene"]

SceneFormat = Literal["mvsnet", "colmap"]


@dataclass(frozen=True)
class Scene:
    """A scene's views and cameras, in gdmvs conventions.

    The arrays are read-only copies, so that the frozen scene stays unchanged.

    Attributes:
        names: ``V`` image names (relative to the image folder).
        image_paths: ``V`` image files.
        K: ``(V, 3, 3)`` float64 intrinsics, pixels, integer coordinates at
            pixel centres.
        poses: ``(V, 4, 4)`` float64 world-to-camera poses, OpenCV axes.
        sources: per view, its source view indices, best first (may be empty).
        sizes: ``(V, 2)`` int64 ``(height, width)`` of the images the cameras
            were calibrated on, where the format records them (COLMAP), else
            ``None`` (MVSNet). A scene run refuses a view whose image has
            another size.
        skipped: ``(file, reason)`` of the views a lenient
            :func:`load_scene` left out (``strict=False``); empty otherwise.
    """

    names: list[str]
    image_paths: list[Path]
    K: npt.NDArray[np.float64]
    poses: npt.NDArray[np.float64]
    sources: list[list[int]]
    sizes: npt.NDArray[np.int64] | None = None
    skipped: list[tuple[str, str]] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = len(self.names)
        K = np.array(self.K, dtype=np.float64)
        poses = np.array(self.poses, dtype=np.float64)
        if K.shape != (n, 3, 3):
            raise InputError("K", f"shape ({n}, 3, 3)", str(K.shape))
        if poses.shape != (n, 4, 4):
            raise InputError("poses", f"shape ({n}, 4, 4)", str(poses.shape))
        if len(self.image_paths) != n or len(self.sources) != n:
            raise InputError(
                "image_paths, sources",
                f"{n} entries each",
                f"{len(self.image_paths)} and {len(self.sources)}",
            )
        for i, srcs in enumerate(self.sources):
            if any(not 0 <= j < n or j == i for j in srcs):
                raise InputError("sources", f"indices in [0, {n}) other than {i}", str(srcs), i)
        if self.sizes is not None:
            sizes = np.array(self.sizes, dtype=np.int64)
            if sizes.shape != (n, 2):
                raise InputError("sizes", f"shape ({n}, 2) or None", str(sizes.shape))
            sizes.flags.writeable = False
            object.__setattr__(self, "sizes", sizes)
        K.flags.writeable = False
        poses.flags.writeable = False
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "names", list(self.names))
        object.__setattr__(self, "image_paths", [Path(p) for p in self.image_paths])
        object.__setattr__(self, "sources", [list(s) for s in self.sources])
        object.__setattr__(self, "skipped", [(str(f), str(r)) for f, r in self.skipped])

    def __len__(self) -> int:
        return len(self.names)


def detect_format(folder: str | os.PathLike[str]) -> SceneFormat:
    """Tell an MVSNet-format scene folder from a COLMAP one.

    A folder with ``cams/`` and a ``pair.txt`` (at the top or in ``cams/``) is
    ``"mvsnet"``; otherwise one with a sparse model (``cameras.bin|txt`` in
    ``.``, ``sparse/0`` or ``sparse``) is ``"colmap"``. A folder with both is
    ``"mvsnet"``, since its ``pair.txt`` already holds a view selection.

    Args:
        folder: the scene folder.

    Returns:
        ``"mvsnet"`` or ``"colmap"``.

    Raises:
        FileNotFoundError: when ``folder`` does not exist.
        SceneFormatError: when it is neither.

    Example:
        >>> import tempfile
        >>> from gdmvs.io.colmap import write_colmap_text
        >>> root = Path(tempfile.mkdtemp())
        >>> write_colmap_text(root / "sparse", ["a.png"], np.eye(3), np.eye(4)[None])
        >>> detect_format(root)
        'colmap'
    """
    root = Path(folder)
    if not root.is_dir():
        raise FileNotFoundError(f"{os.fspath(root)}: no such scene folder")
    if (root / "cams").is_dir() and any((p / "pair.txt").is_file() for p in (root, root / "cams")):
        return "mvsnet"
    try:
        find_colmap_model(root)
    except SceneFormatError:
        raise SceneFormatError(
            root,
            "neither an MVSNet scene (cams/ and pair.txt) nor a COLMAP one "
            "(cameras.bin|txt in ., sparse/0 or sparse)",
        ) from None
    return "colmap"


def load_scene(
    folder: str | os.PathLike[str],
    format: SceneFormat | None = None,
    num_src: int = 4,
    strict: bool = True,
) -> Scene:
    """Load a scene's cameras and view selection (not its images).

    MVSNet scenes take their sources from ``pair.txt`` (first ``num_src``).
    COLMAP scenes score sources by shared 3D points and triangulation angle
    (:func:`~gdmvs.io.colmap.select_views_colmap`); a model without 3D points
    falls back to the camera geometry
    (:func:`~gdmvs.io.mvsnet.select_views_geometric`). COLMAP images are
    expected in ``folder/images``; ``K`` is converted to gdmvs's pixel-centre
    convention (see :mod:`gdmvs.io.colmap`).

    Args:
        folder: the scene folder.
        format: ``"mvsnet"`` or ``"colmap"``; ``None`` detects it.
        num_src: the most sources kept per view.
        strict: raise on any view that cannot be used; ``False`` leaves out
            an MVSNet view whose cams file is missing or malformed, and the
            ``pair.txt`` entries naming views without an image, listing them
            in ``Scene.skipped`` (see :func:`~gdmvs.io.mvsnet.read_mvsnet_scene`).

    Returns:
        The scene.

    Raises:
        FileNotFoundError: when ``folder`` does not exist.
        SceneFormatError: naming the file, when the scene is malformed or a
            COLMAP image file is missing.
        InputError: on a bad ``format`` or ``num_src``.

    Example:
        >>> import tempfile
        >>> from gdmvs.io.mvsnet import write_mvsnet_scene
        >>> root = Path(tempfile.mkdtemp())
        >>> poses = np.stack([np.eye(4)] * 3)
        >>> poses[:, 0, 3] = [0.0, -0.1, -0.2]
        >>> write_mvsnet_scene(root, np.zeros((3, 8, 8, 3), np.uint8), np.eye(3), poses)
        >>> scene = load_scene(root, num_src=1)
        >>> scene.names, scene.sources
        (['00000000.png', '00000001.png', '00000002.png'], [[1], [0], [1]])
    """
    if isinstance(num_src, bool) or not isinstance(num_src, (int, np.integer)) or num_src < 1:
        raise InputError("num_src", "an integer >= 1", repr(num_src))
    fmt = detect_format(folder) if format is None else format
    if fmt == "mvsnet":
        mv = read_mvsnet_scene(folder, strict=strict)
        return Scene(
            names=[p.name for p in mv.image_paths],
            image_paths=mv.image_paths,
            K=mv.K,
            poses=mv.poses,
            sources=[s[:num_src] for s in mv.sources],
            skipped=[(os.fspath(path), reason) for path, reason in mv.skipped],
        )
    if fmt == "colmap":
        model = read_colmap_model(folder)
        root = Path(folder)
        # The image folder sits beside sparse/ (root/sparse/0 or root/sparse).
        if model.path.parent.name == "sparse":
            root = model.path.parent.parent
        elif model.path.name == "sparse":
            root = model.path.parent
        paths = [root / "images" / name for name in model.names]
        for p in paths:
            if not p.is_file():
                raise SceneFormatError(
                    p, f"missing: the COLMAP model {model.path} names this image"
                )
        if len(model.xyz):
            chosen = select_views_colmap(model, num_src)
        else:
            chosen = select_views_geometric(model.poses, num_src)
        return Scene(
            names=model.names,
            image_paths=paths,
            K=model.K,
            poses=model.poses,
            sources=[[j for j, _ in s] for s in chosen],
            sizes=model.sizes,
        )
    raise InputError("format", "'mvsnet', 'colmap' or None", repr(format))
