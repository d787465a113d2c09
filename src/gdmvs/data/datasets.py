"""PyTorch datasets over MVS training and evaluation folders.

Each sample is one reference view and its ``num_views - 1`` best sources, as a
dict of tensors in gdmvs conventions:

- ``"images"``: ``(V, 3, H, W)`` float32 in ``[0, 1]``, index 0 the reference;
- ``"K"``: ``(V, 3, 3)`` float32 intrinsics of those images (pixel centres at
  integer coordinates), adjusted for any resize and crop;
- ``"poses"``: ``(V, 4, 4)`` float32 world-to-camera poses;
- ``"depths"``: ``(V, H, W)`` float32 depth on the image grid, 0 where invalid
  (only when the dataset has depth maps);
- ``"scene"``: the scene name; ``"view_ids"``: ``(V,)`` int64 view ids.

Layouts:

- :class:`MVSDataset`: MVSNet-format scenes ``root/{scene}/images``,
  ``cams``, ``pair.txt`` and ``depths/{id:08d}.pfm`` (what
  :func:`gdmvs.io.write_mvsnet_scene` writes; also the DTU evaluation set).
- :class:`DTUDataset`: MVSNet's preprocessed ``dtu_training`` set.
- :class:`BlendedMVSDataset`: BlendedMVS (low resolution, 768x576).
- :class:`TanksAndTemplesDataset`: MVSNet's Tanks and Temples folders (no depth).

Every view of a sample must give the same image size after the optional
resize (``image_size``) and centre crop (``crop``); a view that does not raises
:class:`~gdmvs.io.SceneFormatError` naming its image.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch.utils.data import Dataset

from gdmvs.errors import InputError, InputTypeError
from gdmvs.io import SceneFormatError
from gdmvs.io.images import _as_size, crop_with_intrinsics, load_image, resize_with_intrinsics
from gdmvs.io.mvsnet import read_cam, read_mvsnet_scene, read_pair
from gdmvs.io.pfm import read_pfm

__all__ = [
    "DTU_SPLITS",
    "BlendedMVSDataset",
    "DTUDataset",
    "MVSDataset",
    "TanksAndTemplesDataset",
    "read_scene_list",
]

# The DTU scan splits of MVSNet (Yao et al. 2018), used by its successors.
_DTU_VAL = [3, 5, 17, 21, 28, 35, 37, 38, 40, 43, 56, 59, 66, 67, 82, 86, 106, 117]
_DTU_TEST = [1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118]
_DTU_TRAIN = [
    2, 6, 7, 8, 14, 16, 18, 19, 20, 22, 30, 31, 36, 39, 41, 42, 44, 45, 46, 47, 50, 51, 52, 53,
    55, 57, 58, 60, 61, 63, 64, 65, 68, 69, 70, 71, 72, 74, 76, 83, 84, 85, 87, 88, 89, 90, 91,
    92, 93, 94, 95, 96, 97, 98, 99, 100, 101, 102, 103, 104, 105, 107, 108, 109, 111, 112, 113,
    115, 116, 119, 120, 121, 122, 123, 124, 125, 126, 127, 128,
]  # fmt: skip
DTU_SPLITS: dict[str, list[str]] = {
    "train": [f"scan{i}" for i in _DTU_TRAIN],
    "val": [f"scan{i}" for i in _DTU_VAL],
    "test": [f"scan{i}" for i in _DTU_TEST],
}
"""MVSNet's DTU splits: 79 training, 18 validation and 22 test scans."""


def read_scene_list(path: str | os.PathLike[str]) -> list[str]:
    """Read a scene list file: one name per line, blank lines and ``#`` comments skipped.

    Args:
        path: the list file (e.g. MVSNet's ``lists/dtu/train.txt``).

    Returns:
        The scene names in file order.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "train.txt"
        >>> _ = path.write_text(chr(10).join(["scan2", "", "scan6  # comment"]))
        >>> read_scene_list(path)
        ['scan2', 'scan6']
    """
    names = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        name = line.split("#", 1)[0].strip()
        if name:
            names.append(name)
    return names


@dataclass(frozen=True)
class _SceneViews:
    """The views of one scene, as the datasets index them (internal)."""

    name: str
    view_ids: list[int]
    image_paths: list[list[Path]]  # per view, one path per variant (DTU lighting)
    K: npt.NDArray[np.float64]  # (V, 3, 3) for the stored images
    poses: npt.NDArray[np.float64]  # (V, 4, 4)
    sources: list[list[int]]
    depth_paths: list[Path] | None


def _check_size(size: tuple[int, int] | None, arg: str) -> tuple[int, int] | None:
    return None if size is None else _as_size(size, arg)


class MVSDataset(Dataset[dict[str, Any]]):
    """Samples from MVSNet-format scene folders.

    Layout: ``root/{scene}/images/{id:08d}.jpg|png``, ``cams/{id:08d}_cam.txt``,
    ``pair.txt`` and, unless ``depth_dir`` is ``None``,
    ``{depth_dir}/{id:08d}.pfm`` for every view. A reference with fewer than
    ``num_views - 1`` sources in ``pair.txt`` gives no sample.

    Args:
        root: the folder holding the scene folders.
        scenes: the scene folder names; ``None`` takes every sub-folder that
            holds ``cams/``, sorted.
        num_views: views per sample, reference included (>= 2).
        image_size: resize every image to ``(H, W)`` (bilinear, depth by
            nearest neighbour), or ``None`` to keep the stored size.
        crop: then centre-crop to ``(H, W)``, or ``None``.
        depth_dir: the depth folder inside each scene, or ``None`` for none.
        image_dir: the image folder inside each scene (``None``: ``images``,
            else ``blended_images``).
        cam_dir: the cams folder inside each scene.
        pair_file: the view-selection file inside each scene (``None``:
            ``pair.txt``, else ``cams/pair.txt``).

    Raises:
        SceneFormatError: naming the file, for a malformed or incomplete
            scene, or a depth folder or file that is missing.
        InputError: on bad arguments.

    Example:
        >>> import tempfile
        >>> from gdmvs.io import write_mvsnet_scene
        >>> root = Path(tempfile.mkdtemp())
        >>> poses = np.stack([np.eye(4)] * 3)
        >>> poses[:, 0, 3] = [0.0, -0.1, -0.2]
        >>> K = np.array([[40.0, 0, 15.5], [0, 40, 11.5], [0, 0, 1]])
        >>> write_mvsnet_scene(root / "s0", np.zeros((3, 24, 32, 3), np.uint8), K, poses,
        ...                    depths=np.ones((3, 24, 32)))
        >>> data = MVSDataset(root, num_views=2, image_size=(12, 16))
        >>> sample = data[0]
        >>> len(data), tuple(sample["images"].shape), tuple(sample["depths"].shape)
        (3, (2, 3, 12, 16), (2, 12, 16))
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        scenes: Sequence[str] | None = None,
        num_views: int = 5,
        image_size: tuple[int, int] | None = None,
        crop: tuple[int, int] | None = None,
        depth_dir: str | None = "depths",
        *,
        image_dir: str | None = None,
        cam_dir: str = "cams",
        pair_file: str | None = None,
    ) -> None:
        super().__init__()
        if isinstance(num_views, bool) or not isinstance(num_views, int) or num_views < 2:
            raise InputError("num_views", "an integer >= 2 (reference + sources)", repr(num_views))
        if isinstance(scenes, (str, os.PathLike)):
            raise InputTypeError("scenes", "a list of scene names (see read_scene_list)", scenes)
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{os.fspath(self.root)}: no such dataset folder")
        self.num_views = num_views
        self.image_size = _check_size(image_size, "image_size")
        self.crop = _check_size(crop, "crop")
        self.depth_dir = depth_dir
        self._image_dir, self._cam_dir, self._pair_file = image_dir, cam_dir, pair_file
        names = list(scenes) if scenes is not None else self._default_scenes()
        if not names:
            raise SceneFormatError(self.root, "no scenes found")
        self.scenes: list[_SceneViews] = [self._read_scene(name) for name in names]
        self._samples: list[tuple[int, int, int]] = [
            (s, ref, variant)
            for s, sc in enumerate(self.scenes)
            for ref in range(len(sc.view_ids))
            if len(sc.sources[ref]) >= num_views - 1
            for variant in range(len(sc.image_paths[ref]))
        ]

    # --- layout hooks, overridden by the dataset-specific subclasses ---------

    def _default_scenes(self) -> list[str]:
        return sorted(p.name for p in self.root.iterdir() if (p / self._cam_dir).is_dir())

    def _read_scene(self, name: str) -> _SceneViews:
        folder = self.root / name
        if not folder.is_dir():
            raise SceneFormatError(folder, "missing scene folder")
        mv = read_mvsnet_scene(
            folder,
            image_dir=self._image_dir,
            cam_dir=self._cam_dir,
            pair_path=None if self._pair_file is None else folder / self._pair_file,
        )
        depth_paths = None
        if self.depth_dir is not None:
            depth_root = folder / self.depth_dir
            if not depth_root.is_dir():
                raise SceneFormatError(
                    depth_root, "missing depth folder (pass depth_dir=None for no depth)"
                )
            depth_paths = [depth_root / f"{p.stem}.pfm" for p in mv.image_paths]
            _require_files(depth_paths, "depth map")
        return _SceneViews(
            name=name,
            view_ids=mv.view_ids,
            image_paths=[[p] for p in mv.image_paths],
            K=mv.K,
            poses=mv.poses,
            sources=mv.sources,
            depth_paths=depth_paths,
        )

    def _depth_to_image_grid(
        self, depth: npt.NDArray[np.float32], image_hw: tuple[int, int], path: Path
    ) -> npt.NDArray[np.float32]:
        """Bring a stored depth map onto its stored image's pixel grid."""
        if depth.shape != image_hw:
            raise SceneFormatError(
                path,
                f"the depth map is {depth.shape[0]}x{depth.shape[1]}, its image "
                f"{image_hw[0]}x{image_hw[1]}",
            )
        return depth

    # --- sampling ------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._samples)

    def __getitem__(self, index: int) -> dict[str, Any]:
        """Load sample ``index``: a reference and its sources, resized and cropped."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"sample {index} out of range for {len(self)} samples")
        s, ref, variant = self._samples[index]
        sc = self.scenes[s]
        views = [ref, *sc.sources[ref][: self.num_views - 1]]
        images, Ks, depths = [], [], []
        size: tuple[int, int] | None = None
        for v in views:
            path = sc.image_paths[v][variant]
            img = load_image(path)
            K = sc.K[v]
            depth = None
            if sc.depth_paths is not None:
                depth = _clean_depth(read_pfm(sc.depth_paths[v]), sc.depth_paths[v])
                depth = self._depth_to_image_grid(depth, img.shape[:2], sc.depth_paths[v])
            img, K, depth = self._transform(img, K, depth)
            if size is None:
                size = img.shape[:2]
            elif img.shape[:2] != size:
                raise SceneFormatError(
                    path,
                    f"gives a {img.shape[0]}x{img.shape[1]} image where the reference gives "
                    f"{size[0]}x{size[1]}; pass image_size to resize every view",
                )
            images.append(img)
            Ks.append(K)
            if depth is not None:
                depths.append(depth)
        out: dict[str, Any] = {
            "images": torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float().div_(255.0),
            "K": torch.from_numpy(np.stack(Ks)).float(),
            "poses": torch.from_numpy(sc.poses[views]).float(),
            "scene": sc.name,
            "view_ids": torch.tensor([sc.view_ids[v] for v in views], dtype=torch.int64),
        }
        if depths:
            out["depths"] = torch.from_numpy(np.stack(depths))
        return out

    def _transform(
        self, img: np.ndarray, K: np.ndarray, depth: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        if self.image_size is not None:
            if depth is not None:
                depth, _ = resize_with_intrinsics(depth, K, self.image_size, "nearest")
            img, K = resize_with_intrinsics(img, K, self.image_size, "bilinear")
        if self.crop is not None:
            h, w = img.shape[:2]
            ch, cw = self.crop
            if ch > h or cw > w:
                raise InputError("crop", f"a size within the {h}x{w} image", str(self.crop))
            box = ((h - ch) // 2, (w - cw) // 2, ch, cw)
            if depth is not None:
                depth, _ = crop_with_intrinsics(depth, K, box)
            img, K = crop_with_intrinsics(img, K, box)
        return img, K, depth


def _require_files(paths: Iterable[Path], what: str) -> None:
    for p in paths:
        if not p.is_file():
            raise SceneFormatError(p, f"missing {what}")


def _clean_depth(depth: np.ndarray, path: Path) -> npt.NDArray[np.float32]:
    if depth.ndim != 2:
        raise SceneFormatError(path, f"a depth map must have one channel, got shape {depth.shape}")
    d = np.asarray(depth, dtype=np.float32)
    # Datasets mark invalid pixels with 0, negative values, Inf or NaN; gdmvs with 0.
    return np.where(np.isfinite(d) & (d > 0), d, np.float32(0.0)).astype(np.float32)


class DTUDataset(MVSDataset):
    """MVSNet's preprocessed DTU training set (``dtu_training``).

    Layout (``root`` is the ``dtu`` folder of ``mvs_training``):

    - images ``Rectified/{scan}_train/rect_{view + 1:03d}_{light}_r5000.png``,
      640x512 crops of the 1600x1200 originals downscaled by 2, in 7 lightings
      (the file number is the view id plus one);
    - cameras ``Cameras/train/{view:08d}_cam.txt``, shared by all scans, whose
      intrinsics are for the 160x128 depth maps: they are multiplied by
      ``cam_scale`` (plain scaling, the inverse of how the set was made);
    - view selection ``Cameras/pair.txt``, shared by all scans;
    - depth ``{depth_dir}/{scan}_train/depth_map_{view:04d}.pfm`` (the 160x128
      ``Depths``) or ``{depth_dir}/{scan}/depth_map_{view:04d}.pfm`` (the
      1200x1600 ``Depths_raw``).

    A stored depth map is brought onto the 640x512 image grid by the same
    plain scaling the cameras use: a map ``s`` times smaller is sampled at the
    nearest ``(u / s, v / s)``; a 1200x1600 map is halved (every other pixel)
    and centre-cropped, as the images were. Each (scan, reference, lighting)
    is one sample.

    Args:
        root: the ``dtu`` folder.
        split: ``"train"``, ``"val"`` or ``"test"`` (:data:`DTU_SPLITS`),
            used when ``scenes`` is ``None``.
        scenes: scan names (``["scan1", ...]``), overriding ``split``.
        num_views: views per sample, reference included.
        image_size: resize to ``(H, W)``, or ``None`` (640x512 as stored).
        crop: then centre-crop to ``(H, W)``, or ``None``.
        lights: the lighting indices to sample (0 to 6).
        depth_dir: ``"Depths"``, ``"Depths_raw"`` or ``None`` for no depth.
        cam_scale: the factor from the stored intrinsics to the stored images.

    Example:
        >>> DTU_SPLITS["test"][:3]
        ['scan1', 'scan4', 'scan9']
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str = "train",
        scenes: Sequence[str] | None = None,
        num_views: int = 5,
        image_size: tuple[int, int] | None = None,
        crop: tuple[int, int] | None = None,
        lights: Sequence[int] = tuple(range(7)),
        depth_dir: str | None = "Depths",
        cam_scale: float = 4.0,
    ) -> None:
        if scenes is None:
            if split not in DTU_SPLITS:
                raise InputError("split", f"one of {', '.join(DTU_SPLITS)}", repr(split))
            scenes = DTU_SPLITS[split]
        self.lights = [int(i) for i in lights]
        if not self.lights or any(not 0 <= i <= 6 for i in self.lights):
            raise InputError("lights", "a non-empty list of lighting indices in 0..6", str(lights))
        if not cam_scale > 0:
            raise InputError("cam_scale", "a positive factor", repr(cam_scale))
        self.cam_scale = float(cam_scale)
        root_p = Path(root)
        self._pair_path = root_p / "Cameras" / "pair.txt"
        if not self._pair_path.is_file():
            raise SceneFormatError(self._pair_path, "missing: DTU needs Cameras/pair.txt")
        pairs = read_pair(self._pair_path)
        self._views = sorted(pairs)
        cams = []
        for v in self._views:
            cam_path = root_p / "Cameras" / "train" / f"{v:08d}_cam.txt"
            if not cam_path.is_file():
                raise SceneFormatError(cam_path, f"missing: view {v} has no cams file")
            cams.append(read_cam(cam_path))
        K = np.stack([c.K for c in cams])
        K[:, :2, :] *= self.cam_scale
        self._K, self._poses = K, np.stack([c.pose for c in cams])
        index = {v: i for i, v in enumerate(self._views)}
        self._sources = []
        for v in self._views:
            for s, _ in pairs[v]:
                if s not in index:
                    raise SceneFormatError(
                        self._pair_path, f"view {v} names source {s}, which is not a reference"
                    )
            self._sources.append([index[s] for s, _ in pairs[v]])
        super().__init__(root, scenes, num_views, image_size, crop, depth_dir)

    def _read_scene(self, name: str) -> _SceneViews:
        img_root = self.root / "Rectified" / f"{name}_train"
        if not img_root.is_dir():
            raise SceneFormatError(img_root, f"missing: no images for {name}")
        image_paths = [
            [img_root / f"rect_{v + 1:03d}_{light}_r5000.png" for light in self.lights]
            for v in self._views
        ]
        _require_files((p for ps in image_paths for p in ps), "image")
        depth_paths = None
        if self.depth_dir is not None:
            base = self.root / self.depth_dir
            folder = next((f for f in (base / f"{name}_train", base / name) if f.is_dir()), None)
            if folder is None:
                raise SceneFormatError(
                    base / f"{name}_train",
                    f"missing depth folder (nor {base / name}); pass depth_dir=None for no depth",
                )
            depth_paths = [folder / f"depth_map_{v:04d}.pfm" for v in self._views]
            _require_files(depth_paths, "depth map")
        return _SceneViews(
            name=name,
            view_ids=list(self._views),
            image_paths=image_paths,
            K=self._K,
            poses=self._poses,
            sources=self._sources,
            depth_paths=depth_paths,
        )

    def _depth_to_image_grid(
        self, depth: npt.NDArray[np.float32], image_hw: tuple[int, int], path: Path
    ) -> npt.NDArray[np.float32]:
        h, w = image_hw
        dh, dw = depth.shape
        if (dh, dw) == (h, w):
            return depth
        s = h / dh
        if dh < h and s == w / dw and s == round(s):
            # Plain scaling, as for K: image pixel (u, v) sees depth pixel (u / s, v / s).
            rows = np.minimum(np.floor(np.arange(h) / s + 0.5).astype(np.int64), dh - 1)
            cols = np.minimum(np.floor(np.arange(w) / s + 0.5).astype(np.int64), dw - 1)
            return np.ascontiguousarray(depth[rows[:, None], cols[None, :]])
        if dh >= 2 * h and dw >= 2 * w:
            # Depths_raw: halve (nearest, as cv2.INTER_NEAREST does), then centre-crop.
            half = depth[::2, ::2]
            top, left = (half.shape[0] - h) // 2, (half.shape[1] - w) // 2
            return np.ascontiguousarray(half[top : top + h, left : left + w])
        raise SceneFormatError(
            path, f"a {dh}x{dw} depth map does not fit its {h}x{w} image in the DTU layout"
        )


class BlendedMVSDataset(MVSDataset):
    """BlendedMVS (the 768x576 release).

    Layout: ``root/{scene}/blended_images/{view:08d}.jpg`` (the
    ``{view:08d}_masked.jpg`` files are skipped), ``{scene}/cams/{view:08d}_cam.txt``,
    ``{scene}/cams/pair.txt`` and ``{scene}/rendered_depth_maps/{view:08d}.pfm``.

    Args:
        root: the folder holding the scene folders.
        scenes: scene names (``read_scene_list`` reads the release's list
            files); ``None`` takes every scene folder.
        num_views: views per sample, reference included.
        image_size: resize to ``(H, W)``, or ``None`` (768x576 as stored).
        crop: then centre-crop to ``(H, W)``, or ``None``.
        depth_dir: ``"rendered_depth_maps"`` or ``None`` for no depth.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        scenes: Sequence[str] | None = None,
        num_views: int = 5,
        image_size: tuple[int, int] | None = None,
        crop: tuple[int, int] | None = None,
        depth_dir: str | None = "rendered_depth_maps",
    ) -> None:
        super().__init__(
            root, scenes, num_views, image_size, crop, depth_dir,
            image_dir="blended_images", cam_dir="cams", pair_file="cams/pair.txt",
        )  # fmt: skip


class TanksAndTemplesDataset(MVSDataset):
    """Tanks and Temples in MVSNet's layout, without depth.

    Layout: ``root/{scene}/images/{view:08d}.jpg``, ``{scene}/cams/{view:08d}_cam.txt``
    and ``{scene}/pair.txt`` (``root`` is e.g. the ``intermediate`` folder).

    Args:
        root: the folder holding the scene folders.
        scenes: scene names (``["Family", "Horse", ...]``); ``None`` takes every
            scene folder.
        num_views: views per sample, reference included.
        image_size: resize to ``(H, W)``, or ``None``.
        crop: then centre-crop to ``(H, W)``, or ``None``.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        scenes: Sequence[str] | None = None,
        num_views: int = 5,
        image_size: tuple[int, int] | None = None,
        crop: tuple[int, int] | None = None,
    ) -> None:
        super().__init__(
            root, scenes, num_views, image_size, crop, None,
            image_dir="images", cam_dir="cams", pair_file="pair.txt",
        )  # fmt: skip
