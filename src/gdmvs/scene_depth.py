"""Scenes in, point clouds out: depth for every view of a scene folder, then fusion.

:func:`estimate_scene_depths` runs the network on every view of an MVSNet or
COLMAP scene (see :func:`gdmvs.io.load_scene`) and writes, per view::

    OUT/depth/<key>.pfm        metric depth, at the image's own resolution; 0 where no source sees
    OUT/confidence/<key>.pfm   confidence in [0, 1], same size
    OUT/mask/<key>.png         255 where some source sees the pixel, 0 elsewhere
    OUT/normal/<key>.pfm       refined runs: unit normals (H, W, 3), camera axes
    OUT/preview/<key>.png      inverse depth, colour-mapped (turbo)
    OUT/meta/<key>.json        what made them: weights hash, max size, iterations, sources

:func:`write_colmap_workspace` turns such a folder into a COLMAP dense
workspace (``images/``, ``sparse/``, ``stereo/depth_maps/*.geometric.bin``
and normal maps), which ``colmap stereo_fusion``, ``poisson_mesher`` and
``delaunay_mesher`` read.

where ``<key>`` is the image name without its extension (``00000003`` for
``images/00000003.jpg``; a name in a sub-folder keeps it: ``cam1/img7``).
Only one reference view and its sources are in memory at a time, so scenes of
any length fit. Every file is written to a temporary name and renamed when
complete, preview first and depth last, so a view whose depth *and*
confidence files exist, with a record of the same settings, is complete: a
rerun skips it (and redoes it when the weights or settings differ), and an
interrupted run resumes with nothing lost or half-written; temporary files a
killed run left behind are removed. A view that fails (an unreadable image, a
camera that does not fit its image) is reported and skipped; the others are
still written, and the call then raises :class:`SceneDepthError` listing the
failures.

:func:`fuse_scene` reads those depth maps back, one reference and its sources
at a time, filters them by geometric consistency and writes one coloured PLY
cloud view by view (:func:`gdmvs.fusion.iter_fused_clouds` into a
:class:`gdmvs.io.PlyWriter`), so neither input nor output is ever held whole.
:func:`evaluate_depth_maps` scores a folder of depth maps against a
ground-truth folder.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import NamedTuple, TypedDict

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from gdmvs._version import __version__
from gdmvs.api import (
    MIN_IMAGE_SIZE,
    REFINEMENTS,
    DepthPredictor,
    DepthResult,
    _in_reference_frame,
    _refined_confidence,
    _useful_sources,
    world_points,
)
from gdmvs.errors import GdmvsError, InputError, InputTypeError
from gdmvs.fusion import iter_fused_clouds
from gdmvs.geometry import plane_fit_normals, scale_intrinsics
from gdmvs.io import (
    PlyWriter,
    Scene,
    SceneFormatError,
    load_image,
    load_scene,
    read_pfm,
    resize_with_intrinsics,
    save_image,
    write_pfm,
)
from gdmvs.io._atomic import atomic_write
from gdmvs.io._common import require
from gdmvs.io.pfm import _HEADER as _PFM_HEADER
from gdmvs.io.scene import SceneFormat
from gdmvs.metrics import depth_metrics
from gdmvs.model import GDPoseMVS
from gdmvs.patchmatch import PatchMatchConfig, patchmatch_refine

__all__ = [
    "FusedFile",
    "SceneDepthError",
    "estimate_scene_depths",
    "evaluate_depth_maps",
    "fuse_scene",
    "read_colmap_array",
    "shard_views",
    "view_key",
    "write_colmap_array",
    "write_colmap_workspace",
]

DEPTH_DIR, CONFIDENCE_DIR, PREVIEW_DIR, META_DIR, MASK_DIR, NORMAL_DIR = (
    "depth",
    "confidence",
    "preview",
    "meta",
    "mask",
    "normal",
)
"""Sub-folders of an output folder of :func:`estimate_scene_depths`."""


class _PlaneFit(TypedDict):
    window: int
    step: int
    max_rel_depth: float


WORKSPACE_NORMALS: _PlaneFit = {"window": 21, "step": 3, "max_rel_depth": 0.05}
"""Plane-fit settings of the normals :func:`write_colmap_workspace` derives
from unrefined depth (:func:`gdmvs.geometry.plane_fit_normals`). Chosen on
``benchmarks/colmap_fusion.py``'s scene: ``colmap stereo_fusion`` kept 602
points of the network's depth with central-difference normals, 5,543 with
these, 7,369 with a 31-pixel window (docs/design.md#normals-for-colmap)."""


@dataclass(frozen=True)
class FusedFile:
    """What :func:`fuse_scene` wrote (the points themselves stay on disk).

    Attributes:
        path: the PLY file.
        points_per_view: reference view index -> number of its points, in
            the file's order (views that kept nothing included, with 0).
        normals: whether the file has normals.

    Example:
        >>> f = FusedFile(Path("c.ply"), {0: 3, 2: 5}, normals=False)
        >>> len(f)
        8
    """

    path: Path
    points_per_view: dict[int, int]
    normals: bool

    def __len__(self) -> int:
        return sum(self.points_per_view.values())


class SceneDepthError(GdmvsError):
    """Some views of a scene failed; the others were written.

    Attributes:
        written: image names of the views written by the call.
        failed: ``(image name, reason)`` of each view that failed.
    """

    def __init__(self, written: list[str], failed: list[tuple[str, str]]) -> None:
        self.written, self.failed = written, failed
        lines = "\n".join(f"  {name}: {reason}" for name, reason in failed)
        super().__init__(
            f"{len(failed)} view(s) failed and were skipped, {len(written)} written:\n{lines}"
        )


# --------------------------------------------------------------------------- #
# naming and sharding
# --------------------------------------------------------------------------- #


def view_key(name: str) -> str:
    """The output name of a view: its image name without the extension.

    Args:
        name: the image name, relative to the scene's image folder.

    Returns:
        A relative POSIX path without suffix.

    Raises:
        InputError: on an absolute name or one that leaves the folder (``..``).

    Example:
        >>> view_key("00000003.jpg"), view_key("cam1/img7.png")
        ('00000003', 'cam1/img7')
    """
    p = PurePosixPath(name.replace("\\", "/"))
    if p.is_absolute() or ".." in p.parts or not p.name:
        raise InputError("name", "an image name relative to the image folder", repr(name))
    return p.with_suffix("").as_posix()


def _scene_keys(scene: Scene) -> list[str]:
    keys = [view_key(n) for n in scene.names]
    seen: dict[str, int] = {}
    for i, k in enumerate(keys):
        if k in seen:
            raise SceneFormatError(
                scene.image_paths[i],
                f"has the same name without extension as {scene.image_paths[seen[k]]}; "
                "their depth maps would overwrite each other",
            )
        seen[k] = i
    return keys


def _world_rank() -> tuple[int, int]:
    """``(rank, world)`` from torch.distributed if initialised, else torchrun's env."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    try:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
    except ValueError:
        return 0, 1
    if world < 1 or not 0 <= rank < world:
        return 0, 1
    return rank, world


def shard_views(num_views: int, shard: tuple[int, int] | None = None) -> list[int]:
    """The views one worker handles: ``v % n == i``.

    Args:
        num_views: the scene's view count ``V``.
        shard: ``(i, n)``: this worker's index and the worker count; ``None``
            takes them from ``torch.distributed`` when it is initialised, else
            from torchrun's ``RANK`` / ``WORLD_SIZE`` environment, else ``(0, 1)``.

    Returns:
        The view indices, ascending.

    Raises:
        InputError: on a bad ``shard``.

    Example:
        >>> shard_views(5, (1, 2))
        [1, 3]
    """
    if shard is None:
        rank, world = _world_rank()
    else:
        try:
            rank, world = shard
        except (TypeError, ValueError):
            raise InputTypeError("shard", "a pair (i, n) of ints", shard) from None
        ok = all(isinstance(x, int | np.integer) and not isinstance(x, bool) for x in shard)
        if not ok or world < 1 or not 0 <= rank < world:
            raise InputError("shard", "(i, n) with n >= 1 and 0 <= i < n", repr(shard))
    return [v for v in range(num_views) if v % world == rank]


# --------------------------------------------------------------------------- #
# depth for every view
# --------------------------------------------------------------------------- #


def _default_device() -> str:
    if torch.cuda.is_available():
        # Under torchrun each process takes its own GPU.
        return f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
    return "cpu"


def _work_size(h: int, w: int, max_size: int | None) -> tuple[int, int]:
    if max_size is None or max(h, w) <= max_size:
        return h, w
    s = max_size / max(h, w)
    return max(round(h * s), MIN_IMAGE_SIZE), max(round(w * s), MIN_IMAGE_SIZE)


def _preview(depth: npt.NDArray[np.float32]) -> npt.NDArray[np.uint8]:
    """Colour-map inverse depth (near is red, far is blue; invalid is black)."""
    valid = np.isfinite(depth) & (depth > 0)
    inv = np.zeros(depth.shape, np.float64)
    inv[valid] = 1.0 / depth[valid]
    t = np.zeros(depth.shape, np.float64)
    if valid.any():
        # Percentiles, not min/max: a few stray pixels must not flatten the map.
        lo, hi = np.percentile(inv[valid], [2.0, 98.0])
        t = np.clip((inv - lo) / max(hi - lo, 1e-12 * max(abs(hi), 1e-300)), 0.0, 1.0)
    try:
        import matplotlib
    except ImportError:  # the preview is a convenience: grey without matplotlib
        rgb = np.repeat(t[..., None], 3, axis=2)
    else:
        rgb = matplotlib.colormaps["turbo"](t)[..., :3]
    out = np.round(rgb * 255.0).astype(np.uint8)
    out[~valid] = 0
    return out


def _to_size(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Resize ``(H, W)`` bilinearly (pixel-centre convention) to ``size``."""
    if tuple(x.shape) == size:
        return x
    return F.interpolate(x[None, None], size=size, mode="bilinear", align_corners=False)[0, 0]


def _check_camera_fits(scene: Scene, v: int, size: tuple[int, int]) -> None:
    """The image must be the camera's: of its recorded size, the principal point on it.

    Raises:
        SceneFormatError: naming the image and both sizes, or the principal point.
    """
    h, w = size
    if scene.sizes is not None and tuple(int(x) for x in scene.sizes[v]) != (h, w):
        ch, cw = (int(x) for x in scene.sizes[v])
        raise SceneFormatError(
            scene.image_paths[v],
            f"the image is {w}x{h} but its camera was calibrated on {cw}x{ch}: the "
            "image was resized or cropped without its camera (resize it back, or "
            "re-run the undistorter), or belongs to another camera",
        )
    cx, cy = float(scene.K[v][0, 2]), float(scene.K[v][1, 2])
    if not (0.0 <= cx <= w - 1 and 0.0 <= cy <= h - 1):
        raise SceneFormatError(
            scene.image_paths[v],
            f"the image is {w}x{h} but its camera's principal point is ({cx:g}, {cy:g}), "
            "outside it: the image was resized or cropped without its camera, or belongs "
            "to another camera",
        )


_ViewOutputs = tuple[
    npt.NDArray[np.float32],  # depth (H, W)
    npt.NDArray[np.float32],  # confidence (H, W)
    npt.NDArray[np.bool_],  # seen (H, W)
    npt.NDArray[np.float32] | None,  # normals (H, W, 3) of refined runs
]
"""What one view's estimate writes, at the reference image's resolution."""


class _ViewInputs(NamedTuple):
    """A reference view and its usable sources at the reference's working size."""

    views: list[int]  # the reference first, then its usable sources
    images: list[npt.NDArray[np.uint8]]  # (h, w, 3) each
    K: npt.NDArray[np.float64]  # (V, 3, 3) at the working size
    size: tuple[int, int]  # the reference image's (H, W)


def _view_inputs(
    scene: Scene, ref: int, max_size: int | None, unusable: dict[int, str]
) -> _ViewInputs:
    """Load a reference and its sources, resized to the reference's working size.

    ``unusable`` (view -> reason), shared by the views of one run, holds the
    sources found unreadable so far: each is warned about once, the first
    time, and skipped without reading it again.
    """
    ref_image = load_image(scene.image_paths[ref])
    _check_camera_fits(scene, ref, ref_image.shape[:2])
    h0, w0 = ref_image.shape[:2]
    size = _work_size(h0, w0, max_size)
    views, images, Ks = [], [], []
    for v in [ref, *scene.sources[ref]]:
        if v in unusable:
            continue
        try:
            img = ref_image if v == ref else load_image(scene.image_paths[v])
            _check_camera_fits(scene, v, img.shape[:2])
        except (SceneFormatError, OSError) as exc:
            # A bad source costs the views that use it one source, not their depth.
            unusable[v] = str(exc)
            warnings.warn(
                f"{scene.names[v]}: skipped as a source of every view that uses it: {exc}",
                stacklevel=4,
            )
            continue
        # Sources of another size (COLMAP scenes mix cameras) are resized to the
        # reference's working size; K follows exactly.
        if img.shape[:2] != size:
            img, K = resize_with_intrinsics(img, scene.K[v], size, "bilinear")
        else:
            K = np.array(scene.K[v])
        if not img.flags.writeable:  # pillow's buffer: torch warns on read-only arrays
            img = img.copy()
        views.append(v)
        images.append(img)
        Ks.append(K)
    if len(views) < 2:
        raise SceneFormatError(scene.image_paths[ref], "no usable source view")
    return _ViewInputs(views, images, np.stack(Ks), (h0, w0))


def _predict(
    predictor: DepthPredictor,
    scene: Scene,
    inputs: _ViewInputs,
    iters: tuple[int, int] | None,
    dtype: torch.dtype,
    refine: str | None,
) -> DepthResult:
    """The predictor on one view's inputs (at the working size); a bad camera names the view."""
    try:
        return predictor(
            inputs.images[0],
            inputs.images[1:],
            inputs.K,
            scene.poses[inputs.views],
            iters=iters,
            dtype=dtype,
            refine=refine,
        )
    except InputError as exc:
        # Cameras or images of this view break the conventions: name the view.
        ref = inputs.views[0]
        raise SceneFormatError(scene.image_paths[ref], f"cannot estimate its depth: {exc}") from exc


def _at_image_size(
    depth: torch.Tensor,
    conf: torch.Tensor,
    seen: torch.Tensor,
    normals: torch.Tensor | None,
    size: tuple[int, int],
) -> _ViewOutputs:
    """Working-size outputs (any device) as numpy at the reference image's ``size``."""
    depth = depth.detach().to("cpu", torch.float32)
    conf = conf.detach().to("cpu", torch.float32)
    seen_np = seen.detach().cpu().numpy()
    normals_np = None if normals is None else normals.detach().to("cpu", torch.float32).numpy()
    if depth.shape != size:
        # Interpolate inverse depth: it is what the network regresses, and it
        # keeps depth discontinuities from producing far-away mixtures.
        depth = 1.0 / _to_size(1.0 / depth, size)
        conf = _to_size(conf, size).clamp(0.0, 1.0)
        seen_np = resize_with_intrinsics(seen_np, np.eye(3), size, "nearest")[0]
        if normals_np is not None:  # a normal is a direction: nearest, never a blend
            normals_np = resize_with_intrinsics(normals_np, np.eye(3), size, "nearest")[0]
    return depth.numpy(), conf.numpy(), seen_np, normals_np


def _predict_view(
    predictor: DepthPredictor,
    scene: Scene,
    ref: int,
    max_size: int | None,
    iters: tuple[int, int] | None,
    dtype: torch.dtype = torch.float32,
    refine: str | None = "patchmatch",
    unusable: dict[int, str] | None = None,
) -> _ViewOutputs:
    """Depth, confidence, "seen" and normals of one reference view at its image's resolution.

    Depth, confidence and "seen" are ``(H, W)``; normals ``(H, W, 3)`` in
    refined runs, else ``None``. ``unusable``: see :func:`_view_inputs`.
    """
    inputs = _view_inputs(scene, ref, max_size, {} if unusable is None else unusable)
    res = _predict(predictor, scene, inputs, iters, dtype, refine)
    assert res.seen is not None
    return _at_image_size(res.depth, res.confidence, res.seen, res.normals, inputs.size)


class _FirstPass(NamedTuple):
    """One view's first pass at its working size, kept for the geometric pass."""

    depth: torch.Tensor  # (h, w) refined depth, positive everywhere
    known: torch.Tensor  # (h, w) bool: some source saw it (its depth is a match, not a fill)
    confidence: torch.Tensor  # (h, w) the network's
    views: list[int]  # the reference and the sources it used (weak ones dropped)


def _first_pass(
    predictor: DepthPredictor,
    scene: Scene,
    v: int,
    max_size: int | None,
    iters: tuple[int, int] | None,
    dtype: torch.dtype,
    unusable: dict[int, str],
) -> _FirstPass:
    inputs = _without_weak_sources(_view_inputs(scene, v, max_size, unusable), scene)
    net = _predict(predictor, scene, inputs, iters, dtype, None)
    images, K, poses = _tensors(inputs, scene, net.depth.device)
    with torch.autocast(images.device.type, enabled=False):
        pm = patchmatch_refine(images, K, poses, net.depth.float(), net.confidence.float())
    return _FirstPass(pm.depth, ~pm.hidden, net.confidence.float(), inputs.views)


def _without_weak_sources(inputs: _ViewInputs, scene: Scene) -> _ViewInputs:
    """The inputs less the sources ``estimate_depth`` drops (baseline below ``WEAK_BASELINE``).

    The network drops them itself; the refinement run beside it here must see
    the same sources (the same rule, warned about the same way).
    """
    P = torch.from_numpy(np.asarray(scene.poses[inputs.views], np.float64))[None]
    keep = [0, *_useful_sources(_in_reference_frame(P))]
    return _pick(inputs, keep)


def _pick(inputs: _ViewInputs, idx: list[int]) -> _ViewInputs:
    """The inputs of the views at positions ``idx`` (0, the reference, first)."""
    return _ViewInputs(
        [inputs.views[i] for i in idx], [inputs.images[i] for i in idx], inputs.K[idx], inputs.size
    )


def _tensors(
    inputs: _ViewInputs, scene: Scene, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    images = torch.from_numpy(np.stack(inputs.images)).permute(0, 3, 1, 2).float() / 255
    K = torch.from_numpy(inputs.K).float()
    poses = torch.from_numpy(np.asarray(scene.poses[inputs.views], np.float64))
    return images.to(device), K.to(device), poses.to(device)


def _depth_to_size(first: _FirstPass, size: tuple[int, int]) -> torch.Tensor:
    """A source's first-pass depth at another working size, 0 where unknown or unseen."""
    if tuple(first.depth.shape) == size:
        return torch.where(first.known, first.depth, torch.zeros_like(first.depth))
    inv = _to_size(torch.where(first.known, 1.0 / first.depth, torch.zeros_like(first.depth)), size)
    known = _to_size(first.known.float(), size) > 0.999
    return torch.where(known, 1.0 / inv.clamp_min(1e-30), torch.zeros_like(inv))


def _geometric_view(
    scene: Scene,
    v: int,
    first: dict[int, _FirstPass],
    max_size: int | None,
    unusable: dict[int, str],
) -> _ViewOutputs:
    """View ``v`` refined again against its sources' first passes (at its image's size)."""
    own = first[v]
    inputs = _view_inputs(scene, v, max_size, unusable)
    # The sources of the first pass (weak ones dropped there, warned about once).
    inputs = _pick(inputs, [i for i, u in enumerate(inputs.views) if u in own.views])
    if len(inputs.views) < 2:
        raise SceneFormatError(scene.image_paths[v], "no usable source view")
    images, K, poses = _tensors(inputs, scene, own.depth.device)
    size = (images.shape[-2], images.shape[-1])
    empty = torch.zeros(size, device=own.depth.device)
    src = [_depth_to_size(first[s], size) if s in first else empty for s in inputs.views[1:]]
    cfg = PatchMatchConfig()
    with torch.autocast(images.device.type, enabled=False):
        r = patchmatch_refine(
            images, K, poses, own.depth, own.confidence, cfg.replace(iters=cfg.geometric_iters),
            source_depths=torch.stack(src),
        )  # fmt: skip
    conf = _refined_confidence(r, own.confidence)  # as estimate_depth's refined results
    return _at_image_size(r.depth, conf, ~r.hidden, r.normals, inputs.size)


def _paths(out: Path, key: str) -> tuple[Path, Path, Path]:
    return (
        out / DEPTH_DIR / f"{key}.pfm",
        out / CONFIDENCE_DIR / f"{key}.pfm",
        out / PREVIEW_DIR / f"{key}.png",
    )


def _meta_path(out: Path, key: str) -> Path:
    return out / META_DIR / f"{key}.json"


def _mask_path(out: Path, key: str) -> Path:
    return out / MASK_DIR / f"{key}.png"


def _normal_path(out: Path, key: str) -> Path:
    return out / NORMAL_DIR / f"{key}.pfm"


def _weights_hash(model: GDPoseMVS) -> str:
    """SHA-256 of the model's configuration and parameters (what the depth depends on)."""
    h = hashlib.sha256(model.config.to_json().encode())
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()


def _file_digest(path: Path) -> bytes:
    """SHA-256 of a file's bytes (``b"unreadable"`` if it cannot be read: the run reports it)."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return b"unreadable"
    return h.digest()


def _inputs_digest(scene: Scene, ref: int, files: dict[int, bytes]) -> str:
    """SHA-256 of what a view's depth depends on besides the settings.

    The reference and its chosen sources, in order: their names, ``K`` and
    poses (as float64 bytes) and their image files' digests (``files``, view
    -> :func:`_file_digest`, so that each image is read once per run however
    many views use it). A re-run redoes a view whose digest changed (new
    cameras after SfM ran again, edited images, another view selection).
    """
    h = hashlib.sha256()
    for v in [ref, *scene.sources[ref]]:
        h.update(scene.names[v].encode() + b"\0")
        h.update(np.ascontiguousarray(scene.K[v], np.float64).tobytes())
        h.update(np.ascontiguousarray(scene.poses[v], np.float64).tobytes())
        if v not in files:
            files[v] = _file_digest(scene.image_paths[v])
        h.update(files[v])
    return h.hexdigest()


def _remove_stale_temporaries(out: Path, keys: list[str]) -> None:
    """Delete the temporary files a killed run left for these views (``atomic_write`` names)."""
    for folder in (DEPTH_DIR, CONFIDENCE_DIR, PREVIEW_DIR, META_DIR, MASK_DIR, NORMAL_DIR):
        for key in keys:
            parent = (out / folder / key).parent
            if not parent.is_dir():
                continue
            for tmp in parent.glob(f".{PurePosixPath(key).name}.*.tmp*"):
                tmp.unlink(missing_ok=True)


def estimate_scene_depths(
    scene_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    format: SceneFormat | None = None,
    num_src: int = 4,
    max_size: int | None = None,
    weights: str | os.PathLike[str] | None = None,
    model: GDPoseMVS | None = None,
    device: str | torch.device | None = None,
    shard: tuple[int, int] | None = None,
    progress: bool = True,
    iters: tuple[int, int] | None = None,
    overwrite: bool = False,
    dtype: torch.dtype = torch.float32,
    refine: str | None = "patchmatch",
    geometric: bool = False,
) -> list[str]:
    """Estimate the depth of every view of a scene folder and write it to ``out_dir``.

    For each reference view (of this worker's share, see :func:`shard_views`)
    only the reference and its ``num_src`` best sources are loaded; with
    ``max_size`` they are downscaled so that the longer side is at most
    ``max_size`` pixels (intrinsics adjusted exactly), and the depth (in
    inverse depth) and confidence are upsampled back. Outputs, all at the
    reference image's resolution ``(H, W)`` and written atomically:
    ``out_dir/depth/<key>.pfm`` (float32 metric depth), ``out_dir/confidence/
    <key>.pfm`` (float32 in [0, 1]) and ``out_dir/preview/<key>.png`` (RGB
    uint8), ``out_dir/mask/<key>.png`` (255 where some source sees the
    pixel; the depth is 0 elsewhere) and ``out_dir/meta/<key>.json`` (the
    weights' SHA-256, ``max_size``, ``iters``, ``num_src``, ``dtype`` and ``refine`` that made
    them, the sources used and a SHA-256 of the view's inputs: the names, ``K``,
    poses and image files of the reference and its sources), and, refined,
    ``out_dir/normal/<key>.pfm`` (unit normals in camera axes), with
    ``<key>`` from
    :func:`view_key`. Views whose depth and confidence exist with a record of
    the same settings and inputs are skipped, so an interrupted run resumes;
    other settings redo them, and so do changed inputs (SfM run again,
    images edited), with a warning that counts and names those views. Views
    without any source are skipped with a warning. A view that fails (an
    image that does not decode, or is not the size its COLMAP camera
    records) is reported and skipped, and the call raises
    :class:`SceneDepthError` once the rest are written.

    Args:
        scene_dir: an MVSNet scene folder or a COLMAP workspace (``images/``
            beside ``sparse/``), see :func:`gdmvs.io.load_scene`.
        out_dir: the output folder (created when missing).
        format: ``"mvsnet"`` or ``"colmap"``; ``None`` detects it.
        num_src: the most sources per reference view.
        max_size: the longest image side the network sees, ``>= 32``; ``None``
            keeps the input resolution.
        weights: a gdmvs ``.safetensors`` file; ``None`` uses the bundled weights.
        model: a :class:`~gdmvs.GDPoseMVS` to use instead of ``weights``.
        device: where the network runs; default ``model``'s device if given,
            else CUDA when available (the ``LOCAL_RANK`` GPU under torchrun),
            else CPU.
        shard: ``(i, n)``: process views ``v % n == i`` only; ``None`` takes
            them from torch.distributed / torchrun's environment, else all views.
        progress: show a tqdm bar over this worker's views.
        iters: ``(coarse, fine)`` iterations; default the model's.
        overwrite: redo every view, whatever exists.
        dtype: the networks' precision (see :func:`gdmvs.estimate_depth`).
        refine: ``"patchmatch"`` or ``None``, as in :func:`gdmvs.estimate_depth`.
        geometric: with ``refine="patchmatch"``, a second, geometric-consistency
            pass (:func:`gdmvs.patchmatch.geometric_consistency_pass`): every
            view to do and its sources get a first pass (network, then
            PatchMatch), kept in memory, then each view to do is refined again
            against its sources' first passes and written (about 1.3x the
            time of a refined run; docs/design.md). The whole scene is one
            worker's: not with ``shard``.

    Returns:
        The image names of the views written by this call (skipped views not
        included), in view order.

    Raises:
        FileNotFoundError: when ``scene_dir`` does not exist.
        SceneFormatError: naming the file, on a malformed scene.
        SceneDepthError: after the other views are written, listing the views
            that failed (an image that does not decode, a camera that does not
            fit its image or breaks the conventions).
        InputError: on a bad argument.
        WeightsError: when the weights cannot be used.

    Example:
        >>> import tempfile
        >>> from gdmvs.config import preset
        >>> from gdmvs.data.synthetic import render_scene
        >>> from gdmvs.io import write_mvsnet_scene
        >>> s = render_scene(0, 32, 40, num_views=3)
        >>> root = Path(tempfile.mkdtemp())
        >>> images = s.images.permute(0, 2, 3, 1).numpy()
        >>> write_mvsnet_scene(root / "scene", images, s.K.numpy(), s.poses.numpy())
        >>> net = GDPoseMVS(preset("small"))
        >>> estimate_scene_depths(root / "scene", root / "out", model=net, device="cpu",
        ...                       iters=(1, 1), progress=False)
        ['00000000.png', '00000001.png', '00000002.png']
        >>> read_pfm(root / "out" / "depth" / "00000002.pfm").shape
        (32, 40)
        >>> estimate_scene_depths(root / "scene", root / "out", model=net, iters=(1, 1),
        ...                       progress=False)
        []
        >>> len(estimate_scene_depths(root / "scene", root / "out", model=net, progress=False))
        3
    """
    iters = _check_run_args(max_size, iters, refine, geometric)
    # Leniently: a view whose cams file is broken fails alone, after the others.
    scene = load_scene(scene_dir, format=format, num_src=num_src, strict=False)
    keys = _scene_keys(scene)
    out = Path(out_dir)
    mine = shard_views(len(scene), shard)
    rank, world = shard if shard is not None else _world_rank()
    if geometric and world > 1:
        raise InputError(
            "geometric", "one worker for the whole scene (no shard)", f"{world} workers"
        )
    _remove_stale_temporaries(out, [keys[v] for v in mine])

    written: list[str] = []
    # The scene's broken views are reported once, by the first worker.
    failed: list[tuple[str, str]] = list(scene.skipped) if rank == 0 else []
    runnable = []
    for v in mine:
        if scene.sources[v]:
            runnable.append(v)
        else:
            warnings.warn(
                f"{scene.image_paths[v]}: no source view, so no depth; skipped",
                stacklevel=2,
            )
    if not runnable:
        return _finished(written, failed)

    if device is None and model is None:
        device = _default_device()
    pred = DepthPredictor(weights=weights, model=model, device=device)
    sett = {
        "weights_sha256": _weights_hash(pred.model),
        "max_size": max_size,
        "iters": list(iters) if iters is not None else None,
        "num_src": num_src,
        "dtype": str(dtype).removeprefix("torch."),
        "refine": refine,
    }
    if geometric:  # only then: records of earlier runs stay valid
        sett["geometric"] = True
    file_digests: dict[int, bytes] = {}
    inputs = {v: _inputs_digest(scene, v, file_digests) for v in runnable}
    todo = _plan(scene, out, keys, runnable, sett, inputs, overwrite)
    if not todo:
        return _finished(written, failed)

    desc = "depth" if world == 1 else f"depth [{rank}/{world}]"
    unusable: dict[int, str] = {}  # sources that failed to load, warned about once
    first: dict[int, _FirstPass] = {}
    first_failed: dict[int, Exception] = {}
    if geometric:  # every view to do, and its sources, first
        first, first_failed = _first_passes(
            pred, scene, todo, max_size, iters, dtype, unusable, progress
        )
        desc = "depth, geometric pass"
    for v in tqdm(todo, desc=desc, unit="view", disable=not progress):
        try:
            if v in first_failed:
                raise first_failed[v]
            if geometric:
                depth, conf, seen, normals = _geometric_view(scene, v, first, max_size, unusable)
            else:
                depth, conf, seen, normals = _predict_view(
                    pred, scene, v, max_size, iters, dtype, refine, unusable
                )
        except (SceneFormatError, InputError, OSError) as exc:
            failed.append((scene.names[v], str(exc)))
            continue
        _write_view(out, keys[v], scene, v, sett, inputs[v], depth, conf, seen, normals)
        written.append(scene.names[v])
    return _finished(written, failed)


def _check_run_args(
    max_size: int | None, iters: tuple[int, int] | None, refine: str | None, geometric: bool
) -> tuple[int, int] | None:
    """:func:`estimate_scene_depths`' argument checks; ``iters`` as ints."""
    if max_size is not None and (
        isinstance(max_size, bool)
        or not isinstance(max_size, int | np.integer)
        or max_size < MIN_IMAGE_SIZE
    ):
        raise InputError("max_size", f"an int >= {MIN_IMAGE_SIZE} or None", repr(max_size))
    checked = None
    if iters is not None:
        try:
            ok = len(iters) == 2 and all(int(i) == i and i >= 0 for i in iters)
        except TypeError:
            ok = False
        if not ok:
            raise InputError("iters", "(coarse, fine) iteration counts, each >= 0", repr(iters))
        checked = (int(iters[0]), int(iters[1]))
    if refine not in REFINEMENTS:
        raise InputError("refine", "'patchmatch' or None", repr(refine))
    if geometric and refine != "patchmatch":
        raise InputError("geometric", "refine='patchmatch' with it", f"refine={refine!r}")
    return checked


def _plan(
    scene: Scene,
    out: Path,
    keys: list[str],
    runnable: list[int],
    sett: Mapping[str, object],
    inputs: dict[int, str],
    overwrite: bool,
) -> list[int]:
    """The views to (re)do: the resume rules of :func:`estimate_scene_depths`.

    A view is done when its depth and confidence exist with a record of the
    same settings and inputs (its preview, if deleted, is redrawn); one done
    with the same settings but other inputs is redone with a warning.
    """
    todo = []
    changed: list[str] = []  # done before, with these settings, but other inputs
    for v in runnable:
        depth_path, conf_path, preview_path = _paths(out, keys[v])
        if not overwrite and depth_path.is_file() and conf_path.is_file():
            meta = _meta_path(out, keys[v])
            record = json.loads(meta.read_text()) if meta.is_file() else {}
            if record.get("settings") == sett:
                if record.get("inputs") == inputs[v]:
                    if not preview_path.is_file():  # deleted by hand: cheap to redo
                        save_image(preview_path, _preview(read_pfm(depth_path)))
                    continue
                changed.append(scene.names[v])
        todo.append(v)
    if changed:
        warnings.warn(
            f"{len(changed)} view(s) redone: their cameras, images or sources changed "
            f"since they were written ({', '.join(changed[:5])}"
            f"{', ...' if len(changed) > 5 else ''})",
            stacklevel=3,
        )
    return todo


def _first_passes(
    pred: DepthPredictor,
    scene: Scene,
    todo: list[int],
    max_size: int | None,
    iters: tuple[int, int] | None,
    dtype: torch.dtype,
    unusable: dict[int, str],
    progress: bool,
) -> tuple[dict[int, _FirstPass], dict[int, Exception]]:
    """The geometric pass's first passes: every view to do and its sources (with sources)."""
    need = sorted({*todo, *(s for v in todo for s in scene.sources[v] if scene.sources[s])})
    first: dict[int, _FirstPass] = {}
    failed: dict[int, Exception] = {}
    for v in tqdm(need, desc="depth, first pass", unit="view", disable=not progress):
        try:
            first[v] = _first_pass(pred, scene, v, max_size, iters, dtype, unusable)
        except (SceneFormatError, InputError, OSError) as exc:
            failed[v] = exc
    return first, failed


def _write_view(
    out: Path,
    key: str,
    scene: Scene,
    v: int,
    sett: Mapping[str, object],
    inputs: str,
    depth: npt.NDArray[np.float32],
    conf: npt.NDArray[np.float32],
    seen: npt.NDArray[np.bool_],
    normals: npt.NDArray[np.float32] | None,
) -> None:
    """Write one view's outputs, each atomically, depth last: its presence marks the view done."""
    depth = np.where(seen, depth, 0.0).astype(np.float32)  # no source, no depth
    depth_path, conf_path, preview_path = _paths(out, key)
    save_image(preview_path, _preview(depth))
    save_image(_mask_path(out, key), np.where(seen, 255, 0).astype(np.uint8))
    record = {
        "image": scene.names[v],
        "gdmvs_version": __version__,
        "settings": sett,
        "sources": [scene.names[j] for j in scene.sources[v]],
        "inputs": inputs,
    }
    with atomic_write(_meta_path(out, key)) as tmp:
        tmp.write_text(json.dumps(record, indent=1, sort_keys=True))
    write_pfm(conf_path, conf)
    normal_path = _normal_path(out, key)
    if normals is not None:
        write_pfm(normal_path, np.where(seen[..., None], normals, 0.0))
    else:
        normal_path.unlink(missing_ok=True)  # not this run's: never mix runs
    write_pfm(depth_path, depth)


def _finished(written: list[str], failed: list[tuple[str, str]]) -> list[str]:
    """The views written, or :class:`SceneDepthError` when any failed."""
    if failed:
        raise SceneDepthError(written, failed)
    return written


# --------------------------------------------------------------------------- #
# COLMAP dense workspace
# --------------------------------------------------------------------------- #


def write_colmap_array(path: str | os.PathLike[str], array: npt.ArrayLike) -> None:
    """Write a COLMAP dense array (``<name>.geometric.bin``), atomically.

    COLMAP's format: the text header ``width&height&channels&``, then the
    float32 values little-endian with the column index fastest, then the row,
    then the channel.

    Args:
        path: the file.
        array: ``(H, W)`` or ``(H, W, C)``.

    Example:
        >>> import tempfile
        >>> f = Path(tempfile.mkdtemp()) / "a.bin"
        >>> write_colmap_array(f, np.arange(6.0).reshape(2, 3))
        >>> f.read_bytes()[:6], read_colmap_array(f).tolist()
        (b'3&2&1&', [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]])
    """
    a = np.asarray(array, dtype="<f4")
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3:
        raise InputError("array", "(H, W) or (H, W, C)", str(a.shape))
    h, w, c = a.shape
    with atomic_write(path) as tmp, tmp.open("wb") as f:
        f.write(f"{w}&{h}&{c}&".encode())
        f.write(np.ascontiguousarray(a.transpose(2, 0, 1)).tobytes())


def read_colmap_array(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a COLMAP dense array: ``(H, W)`` for one channel, else ``(H, W, C)`` float32."""
    data = Path(path).read_bytes()
    head: list[bytes] = []
    pos = 0
    for _ in range(3):
        end = data.index(b"&", pos)
        head.append(data[pos:end])
        pos = end + 1
    w, h, c = (int(x) for x in head)
    a = np.frombuffer(data, dtype="<f4", offset=pos)
    if a.size != w * h * c:
        raise SceneFormatError(path, f"{a.size} values for a {w}x{h}x{c} array")
    out: np.ndarray = a.reshape(c, h, w).transpose(1, 2, 0).astype(np.float32)
    return out[..., 0] if c == 1 else out


def _sample_points(
    depth: np.ndarray, K: np.ndarray, pose: np.ndarray, count: int = 400
) -> np.ndarray:
    """About ``count`` world points ``(P, 3)`` back-projected from a grid of valid pixels."""
    h, w = depth.shape
    step = max(1, int(np.sqrt(h * w / count)))
    grid = np.zeros((h, w), bool)
    grid[step // 2 :: step, step // 2 :: step] = True
    points, _ = world_points(depth, K, pose, mask=grid)
    return points


def write_colmap_workspace(
    scene_dir: str | os.PathLike[str],
    depth_dir: str | os.PathLike[str],
    workspace: str | os.PathLike[str],
    *,
    format: SceneFormat | None = None,
    min_confidence: float | None = None,
) -> list[str]:
    """Lay out a scene and its gdmvs depth maps as a COLMAP dense workspace.

    Writes ``workspace/images/`` (copies of the scene's images),
    ``workspace/sparse/`` (a text model of the scene's cameras, with points
    back-projected from the depth so COLMAP can tell which images overlap,
    :func:`gdmvs.io.write_colmap_text`), ``workspace/stereo/depth_maps/
    <name>.geometric.bin`` (depth, 0 where no source sees the pixel or the
    confidence is below ``min_confidence``), ``stereo/normal_maps/
    <name>.geometric.bin`` (camera axes: the refinement's normals,
    ``normal/<key>.pfm``, where the run wrote them, else normals derived
    from the depth by a plane fit, :func:`gdmvs.geometry.plane_fit_normals`
    with the workspace's window, docs/design.md#normals-for-colmap) and
    ``stereo/fusion.cfg`` / ``patch-match.cfg`` (the image list). Then, e.g.,
    ``colmap stereo_fusion --workspace_path WS --input_type geometric
    --output_path fused.ply``.

    Args:
        scene_dir: the scene :func:`estimate_scene_depths` ran on.
        depth_dir: its output folder (``depth/``, ``confidence/``, ``mask/``).
        workspace: the workspace folder to write.
        format: the scene's format, ``None`` detects it.
        min_confidence: also drop pixels below this confidence.

    Returns:
        The image names written (those with a depth map).
    """
    scene = load_scene(scene_dir, format=format)
    maps = _DepthMaps.of(depth_dir)
    ws = Path(workspace)
    keys = _scene_keys(scene)
    views = maps.views(keys)
    if not views:
        raise SceneFormatError(maps.depth, "no depth map of this scene's views")
    # Each view keeps only its size and a few hundred points for the model, not its depth.
    written = [_write_workspace_view(scene, maps, v, keys[v], ws, min_confidence) for v in views]
    _write_workspace_model(scene, views, written, ws)
    return [scene.names[v] for v in views]


def _workspace_depth(maps: _DepthMaps, key: str, min_confidence: float | None) -> np.ndarray:
    """A view's depth ``(H, W)`` float32 for COLMAP: 0 where unseen, below confidence or invalid."""
    depth = read_pfm(maps.depth / f"{key}.pfm").astype(np.float32)
    mask_path = _mask_path(maps.output, key)
    if mask_path.is_file():
        depth = np.where(load_image(mask_path)[..., 0] > 127, depth, 0.0)
    conf_path = maps.confidence / f"{key}.pfm" if maps.confidence is not None else None
    if min_confidence is not None and conf_path is not None and conf_path.is_file():
        depth = np.where(read_pfm(conf_path) >= min_confidence, depth, 0.0)
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def _workspace_normals(
    maps: _DepthMaps, key: str, depth: np.ndarray, K: npt.ArrayLike
) -> np.ndarray:
    """A view's camera-frame normals ``(H, W, 3)``: the run's, else a plane fit to ``depth``."""
    normal_path = _normal_path(maps.output, key)
    if normal_path.is_file():
        n_cam = read_pfm(normal_path).astype(np.float64)
    else:
        d64 = torch.from_numpy(depth.astype(np.float64))
        K64 = torch.from_numpy(np.array(K, np.float64))
        n_cam = plane_fit_normals(d64, K64, **WORKSPACE_NORMALS).numpy()
    return np.where(depth[..., None] > 0, n_cam, 0.0)


def _write_workspace_view(
    scene: Scene, maps: _DepthMaps, v: int, key: str, ws: Path, min_confidence: float | None
) -> tuple[tuple[int, int], np.ndarray]:
    """Write view ``v``'s depth map, normal map and image into ``ws``.

    Returns:
        ``(size (H, W), points (P, 3))``: the depth map's size and about 400 world
        points back-projected from it, for the sparse model.
    """
    import shutil

    depth = _workspace_depth(maps, key, min_confidence)
    name = scene.names[v]
    write_colmap_array(ws / "stereo" / "depth_maps" / f"{name}.geometric.bin", depth)
    normals = _workspace_normals(maps, key, depth, scene.K[v])
    write_colmap_array(ws / "stereo" / "normal_maps" / f"{name}.geometric.bin", normals)
    dest = ws / "images" / name
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(scene.image_paths[v], dest)
    points = _sample_points(depth, np.asarray(scene.K[v]), np.asarray(scene.poses[v]))
    h, w = depth.shape
    return (h, w), points


def _write_workspace_model(
    scene: Scene, views: list[int], written: list[tuple[tuple[int, int], np.ndarray]], ws: Path
) -> None:
    """The sparse text model of ``views`` and the stereo configuration files."""
    from gdmvs.io import write_colmap_text

    names = [scene.names[v] for v in views]
    # COLMAP picks each image's neighbours by the 3D points they share, so the sparse
    # model gets a few hundred points per view, back-projected from the depth.
    write_colmap_text(
        ws / "sparse",
        names,
        scene.K[views],
        scene.poses[views],
        np.concatenate([points for _, points in written]),
        image_size=[size for size, _ in written],
        pixel_offset=0.0,  # COLMAP's dense code reads depth pixel (col, row) at (col, row)
    )
    for cfg in ("fusion.cfg", "patch-match.cfg"):
        lines = names if cfg == "fusion.cfg" else [x for n in names for x in (n, "__auto__, 20")]
        with atomic_write(ws / "stereo" / cfg) as tmp:
            tmp.write_text("\n".join(lines) + "\n")


# --------------------------------------------------------------------------- #
# fusion
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class _DepthMaps:
    """Where a scene's depth maps lie: an output of :func:`estimate_scene_depths` or a folder.

    Attributes:
        depth: the folder of ``<key>.pfm`` depth maps.
        confidence: the folder of confidence maps beside it, or ``None``.
        output: the run's output folder (``mask/``, ``normal/`` inside), or ``depth``
            itself for a bare folder of depth maps.
    """

    depth: Path
    confidence: Path | None
    output: Path

    @classmethod
    def of(cls, folder: str | os.PathLike[str]) -> _DepthMaps:
        """An output folder (``depth/`` inside) or a depth folder (``confidence/`` beside)."""
        root = Path(folder)
        if not root.is_dir():
            raise FileNotFoundError(f"{os.fspath(root)}: no such depth folder")
        if (root / DEPTH_DIR).is_dir():
            conf = root / CONFIDENCE_DIR
            return cls(root / DEPTH_DIR, conf if conf.is_dir() else None, root)
        sibling = root.parent / CONFIDENCE_DIR
        inside_output = root.name == DEPTH_DIR
        return cls(
            root,
            sibling if inside_output and sibling.is_dir() else None,
            root.parent if inside_output else root,
        )

    def views(self, keys: list[str]) -> list[int]:
        """The indices of ``keys`` (a scene's view keys) that have a depth map here."""
        return [v for v, key in enumerate(keys) if (self.depth / f"{key}.pfm").is_file()]


def _pfm_size(path: Path) -> tuple[int, int]:
    """``(H, W)`` from a PFM header, without reading the samples."""
    with open(path, "rb") as f:
        m = _PFM_HEADER.match(f.read(256))
    if m is None:
        raise SceneFormatError(path, "not a PFM file (expected 'PF' or 'Pf', width, height, scale)")
    if m.group(1) != b"Pf":
        raise SceneFormatError(path, "a 3-channel PFM; a depth map has one channel")
    return int(m.group(3)), int(m.group(2))


def _image_size(path: Path) -> tuple[int, int]:
    """``(H, W)`` of an image file, from its header."""
    pil = require("PIL.Image", "reading image sizes")
    try:
        with pil.open(path) as img:
            w, h = img.size
    except (OSError, ValueError, SyntaxError) as exc:
        raise SceneFormatError(path, f"does not decode as an image ({exc})") from None
    return int(h), int(w)


def fuse_scene(
    scene_dir: str | os.PathLike[str],
    depth_dir: str | os.PathLike[str],
    out_ply: str | os.PathLike[str],
    *,
    format: SceneFormat | None = None,
    num_src: int = 10,
    min_consistent: int = 2,
    max_reproj_px: float = 2.0,
    max_rel_depth: float = 0.02,
    min_confidence: float | None = None,
    normals: bool = False,
    progress: bool = True,
) -> FusedFile:
    """Fuse a scene's depth maps into one coloured point cloud and write it as PLY.

    The cameras and view selection come from the scene folder
    (:func:`gdmvs.io.load_scene`); the depth maps from ``depth_dir``: an
    output folder of :func:`estimate_scene_depths` (``depth/`` and
    ``confidence/`` inside) or a folder of ``<key>.pfm`` files (``<key>`` from
    :func:`view_key`, e.g. an MVSNet scene's ground-truth ``depths/``). Views
    without a depth map take no part. A depth map of another size than its
    image is fused at its own size: the image and ``K`` are resized to it.
    Only the current reference view, its sources and its own points are held
    in memory; the cloud goes to the file view by view, and nothing is left at
    ``out_ply`` if the run fails.

    Args:
        scene_dir: the scene folder, as for :func:`estimate_scene_depths`.
        depth_dir: the folder of depth maps, see above.
        out_ply: the output ``.ply`` (binary; colours, and normals if asked).
        format: ``"mvsnet"`` or ``"colmap"``; ``None`` detects it.
        num_src: the most sources each depth map is checked against.
        min_consistent: least number of consistent sources per kept pixel.
        max_reproj_px: largest round-trip distance in pixels (exclusive).
        max_rel_depth: largest relative depth difference (exclusive). The
            defaults (2, 2 px, 2%) were chosen for gdmvs's refined depth on
            the held-out scenes (``benchmarks/fusion_grid.py``, the table in
            docs/performance.md); ``gdmvs.fusion``'s own defaults (3, 1 px,
            1%) are the classic ones, for depth as precise as ground truth.
        min_confidence: keep only pixels with confidence above it; needs a
            ``confidence/`` folder beside the depth maps.
        normals: estimate and write normals.
        progress: show a tqdm bar over reference views.

    Returns:
        :class:`FusedFile`: the path and the point count of each reference
        view (read the points with :func:`gdmvs.io.read_ply`; world
        coordinates).

    Raises:
        FileNotFoundError: when ``scene_dir`` or ``depth_dir`` does not exist.
        SceneFormatError: naming the file, on a malformed scene or depth map,
            or when no view has a depth map or a confidence map is missing.
        InputError: on bad thresholds.

    Example:
        >>> import tempfile
        >>> from gdmvs.data.synthetic import render_scene
        >>> from gdmvs.io import read_ply, write_mvsnet_scene
        >>> s = render_scene(0, 32, 40, num_views=4, scale=1.0)
        >>> root = Path(tempfile.mkdtemp())
        >>> images = s.images.permute(0, 2, 3, 1).numpy()
        >>> write_mvsnet_scene(root, images, s.K.numpy(), s.poses.numpy(), depths=s.depths.numpy())
        >>> fused = fuse_scene(root, root / "depths", root / "cloud.ply", min_consistent=1,
        ...                    progress=False)
        >>> len(fused) > 1000, read_ply(fused.path)["xyz"].shape == (len(fused), 3)
        (True, True)
    """
    scene = load_scene(scene_dir, format=format, num_src=num_src)
    keys = _scene_keys(scene)
    maps = _DepthMaps.of(depth_dir)
    if min_confidence is not None and maps.confidence is None:
        raise SceneFormatError(
            maps.output, f"min_confidence needs a {CONFIDENCE_DIR}/ folder beside {DEPTH_DIR}/"
        )
    have = maps.views(keys)
    if not have:
        raise SceneFormatError(
            maps.depth, f"no depth map for any view of the scene (expected e.g. {keys[0]}.pfm)"
        )
    present = set(have)
    sources = {v: [s for s in scene.sources[v] if s in present] for v in have}
    chunks = iter_fused_clouds(
        lambda view: _fusion_view(scene, maps, keys[view], view, min_confidence),
        None,
        _fusion_intrinsics(scene, maps, keys, have),
        scene.poses,
        sources,
        min_consistent=min_consistent,
        max_reproj_px=max_reproj_px,
        max_rel_depth=max_rel_depth,
        min_confidence=min_confidence,
        normals=normals,
        progress=progress,
    )
    counts: dict[int, int] = {}
    with PlyWriter(out_ply, rgb=True, normals=normals) as ply:
        for ref, chunk in zip(sources, chunks, strict=True):
            ply.write(chunk.xyz, chunk.rgb, chunk.normals)
            counts[ref] = len(chunk)
    return FusedFile(Path(out_ply), counts, normals)


def _fusion_intrinsics(
    scene: Scene, maps: _DepthMaps, keys: list[str], views: list[int]
) -> np.ndarray:
    """``(V, 3, 3)`` intrinsics of each view at its depth map's size (from the PFM header)."""
    Ks = np.array(scene.K)
    for v in views:
        size = _pfm_size(maps.depth / f"{keys[v]}.pfm")
        image_size = _image_size(scene.image_paths[v])
        if size != image_size:
            Ks[v] = scale_intrinsics(
                torch.from_numpy(np.array(scene.K[v], np.float64)),
                size[1] / image_size[1],
                size[0] / image_size[0],
            ).numpy()
    return Ks


def _fusion_view(
    scene: Scene, maps: _DepthMaps, key: str, view: int, min_confidence: float | None
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """``(depth, confidence or None, image)`` of one view, the image at the depth's size."""
    path = maps.depth / f"{key}.pfm"
    depth = read_pfm(path)
    if depth.ndim != 2:
        raise SceneFormatError(path, "a 3-channel PFM; a depth map has one channel")
    conf = None
    if min_confidence is not None and maps.confidence is not None:
        conf_path = maps.confidence / f"{key}.pfm"
        if not conf_path.is_file():
            raise SceneFormatError(conf_path, "missing: min_confidence needs it")
        conf = read_pfm(conf_path)
        if conf.shape != depth.shape:
            raise SceneFormatError(
                conf_path, f"size {conf.shape} differs from its depth map's {depth.shape}"
            )
    image = load_image(scene.image_paths[view])
    if image.shape[:2] != depth.shape:
        image = resize_with_intrinsics(image, scene.K[view], depth.shape, "bilinear")[0]
    return depth, conf, image


# --------------------------------------------------------------------------- #
# evaluation
# --------------------------------------------------------------------------- #


def _pfm_files(root: Path) -> dict[str, Path]:
    return {p.relative_to(root).with_suffix("").as_posix(): p for p in sorted(root.rglob("*.pfm"))}


def _by_index(files: dict[str, Path]) -> dict[str, Path] | None:
    """Files keyed by the integer that ends their name (``depth_map_0003`` -> ``3``).

    ``None`` when some name has no trailing integer or two names share one.
    """
    out: dict[str, Path] = {}
    for key, path in files.items():
        m = re.search(r"(\d+)$", PurePosixPath(key).name)
        if m is None:
            return None
        index = str(int(m.group(1)))
        if index in out:
            return None
        out[index] = path
    return out


def evaluate_depth_maps(
    pred_dir: str | os.PathLike[str], gt_dir: str | os.PathLike[str]
) -> dict[str, dict[str, float]]:
    """Score a folder of depth maps against a ground-truth folder, file by file.

    Files are matched by their path without extension (``<key>.pfm``,
    sub-folders included); when no name matches, by the integer that ends
    each name, so DTU-style ``depth_map_0003.pfm`` meets ``00000003.pfm``
    (keys are then the view indices, ``"3"``). ``pred_dir`` may also be an output folder of
    :func:`estimate_scene_depths` (its ``depth/`` is used). A prediction of
    another size than its ground truth is resized to it (nearest). Ground
    truth without a prediction is left out (the caller can compare counts).

    Args:
        pred_dir: folder of predicted ``.pfm`` depth maps.
        gt_dir: folder of ground-truth ``.pfm`` depth maps (``<= 0`` invalid).

    Returns:
        ``{key: depth_metrics(pred, gt)}`` for every matched file, in key order
        (see :func:`gdmvs.metrics.depth_metrics`).

    Raises:
        FileNotFoundError: when a folder does not exist.
        SceneFormatError: when no file matches, or a file is not a PFM.

    Example:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> write_pfm(root / "gt" / "a.pfm", np.full((4, 5), 2.0))
        >>> write_pfm(root / "pred" / "a.pfm", np.full((4, 5), 2.2))
        >>> round(evaluate_depth_maps(root / "pred", root / "gt")["a"]["abs_rel"], 6)
        0.1
    """
    pred_root = _DepthMaps.of(pred_dir).depth
    gt_root = Path(gt_dir)
    if not gt_root.is_dir():
        raise FileNotFoundError(f"{os.fspath(gt_root)}: no such ground-truth folder")
    preds, gts = _pfm_files(pred_root), _pfm_files(gt_root)
    common = sorted(set(preds) & set(gts))
    if not common:
        # DTU-style names: depth_map_0003.pfm against 00000003.pfm, by the view index.
        p_idx, g_idx = _by_index(preds), _by_index(gts)
        if p_idx is not None and g_idx is not None:
            preds, gts = p_idx, g_idx
            common = sorted(set(preds) & set(gts), key=int)
    if not common:
        raise SceneFormatError(
            pred_root, f"no .pfm file here has a namesake in {os.fspath(gt_root)}"
        )
    out = {}
    for key in common:
        pred, gt = read_pfm(preds[key]), read_pfm(gts[key])
        for p, a in ((preds[key], pred), (gts[key], gt)):
            if a.ndim != 2:
                raise SceneFormatError(p, "a 3-channel PFM; a depth map has one channel")
        if pred.shape != gt.shape:
            pred = resize_with_intrinsics(pred, np.eye(3), gt.shape, "nearest")[0]
        # Invalid predictions (NaN/Inf) count as misses, like zeros.
        pred = np.where(np.isfinite(pred), pred, 0.0)
        try:
            out[key] = depth_metrics(pred, gt)
        except InputError as exc:
            raise SceneFormatError(gts[key], f"cannot be scored: {exc}") from exc
    return out
