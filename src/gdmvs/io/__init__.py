"""Reading and writing scenes, cameras, depth maps, images and point clouds.

Formats: MVSNet folders (``cams/XXXXXXXX_cam.txt``, ``pair.txt``), COLMAP
sparse models (through pycolmap), PFM depth maps, PLY point clouds and ordinary
images. Every array follows the conventions of ``docs/conventions.md``: images
uint8 ``(H, W, 3)``, intrinsics ``K`` in pixels with integer coordinates at
pixel centres, world-to-camera poses ``[R|t; 0 0 0 1]`` with OpenCV axes, and
float32 depth that is z in the camera and 0 where invalid.

Every writer is atomic: a failed write leaves no partial file behind. A file
that cannot be read as its format raises :class:`SceneFormatError`, whose
message starts with the file's path.
"""

from __future__ import annotations

import os

from gdmvs.errors import GdmvsError


class SceneFormatError(GdmvsError, ValueError):
    """A file or folder that does not hold what its format requires.

    The message always starts with the offending path, then the reason:
    ``scan1/cams/00000003_cam.txt: missing; every image needs a cams file``.

    Attributes:
        path: the offending file or folder.
        reason: what is wrong with it, in words.
    """

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path, self.reason = os.fspath(path), reason
        super().__init__(f"{self.path}: {reason}")


from gdmvs.io._atomic import atomic_write  # noqa: E402
from gdmvs.io.colmap import (  # noqa: E402
    COLMAP_PIXEL_OFFSET,
    ColmapModel,
    find_colmap_model,
    read_colmap_model,
    select_views_colmap,
    write_colmap_model,
    write_colmap_text,
)
from gdmvs.io.images import (  # noqa: E402
    crop_with_intrinsics,
    load_image,
    resize_with_intrinsics,
    save_image,
)
from gdmvs.io.mvsnet import (  # noqa: E402
    DepthLine,
    MVSNetCamera,
    MVSNetScene,
    read_cam,
    read_mvsnet_scene,
    read_pair,
    select_views_geometric,
    write_cam,
    write_mvsnet_scene,
    write_pair,
)
from gdmvs.io.pfm import read_pfm, write_pfm  # noqa: E402
from gdmvs.io.ply import PlyWriter, read_ply, write_ply  # noqa: E402
from gdmvs.io.scene import Scene, detect_format, load_scene  # noqa: E402

__all__ = [
    "COLMAP_PIXEL_OFFSET",
    "ColmapModel",
    "DepthLine",
    "MVSNetCamera",
    "MVSNetScene",
    "PlyWriter",
    "Scene",
    "SceneFormatError",
    "atomic_write",
    "crop_with_intrinsics",
    "detect_format",
    "find_colmap_model",
    "load_image",
    "load_scene",
    "read_cam",
    "read_colmap_model",
    "read_mvsnet_scene",
    "read_pair",
    "read_pfm",
    "read_ply",
    "resize_with_intrinsics",
    "save_image",
    "select_views_colmap",
    "select_views_geometric",
    "write_cam",
    "write_colmap_model",
    "write_colmap_text",
    "write_mvsnet_scene",
    "write_pair",
    "write_pfm",
    "write_ply",
]
