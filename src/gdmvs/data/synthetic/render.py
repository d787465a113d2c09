"""Rendering: procedural textures, shading, and the public scene renderers."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from gdmvs.data.synthetic._common import (
    _BACKGROUND,
    _CHECKER,
    _FLAT,
    _MIN_CAMERAS,
    _NOISE,
    _NOISE_OCTAVES,
    _NOISE_PERIOD,
    _STRIPES,
    HELDOUT_FIRST_SEED,
    RIGS,
    SCALE_RANGE,
    Rig,
)
from gdmvs.data.synthetic._random import _Draw, _generator
from gdmvs.data.synthetic.cameras import _Cameras, _cameras
from gdmvs.data.synthetic.raycast import _cast, _normals
from gdmvs.data.synthetic.scene import _build_scene, _Scene
from gdmvs.errors import InputError


@dataclass(frozen=True)
class SyntheticScene:
    """One rendered scene; view 0 is the reference.

    Attributes:
        images: (V, 3, H, W) float32 in [0, 1].
        depths: (V, H, W) float32 z-depth in each camera, > 0 at every pixel.
        K: (V, 3, 3) float32 intrinsics in pixels (pixel centres at integers).
        poses: (V, 4, 4) float32 world-to-camera, OpenCV axes.
        scale: the global scale factor applied to geometry and translations.
        rig: ``"ring"`` or ``"forward"``.
    """

    images: Tensor
    depths: Tensor
    K: Tensor
    poses: Tensor
    scale: float
    rig: str

    def to_dict(self) -> dict[str, Tensor]:
        """Return the tensors as a dict with keys ``images, depths, K, poses``.

        Example:
            >>> sorted(render_scene(0, 16, 20, 2).to_dict())
            ['K', 'depths', 'images', 'poses']
        """
        return {"images": self.images, "depths": self.depths, "K": self.K, "poses": self.poses}


def _value_noise(x: Tensor, lattice: Tensor) -> Tensor:
    """Smooth value noise (N,) in [0, 1] at points x (N, 3).

    Args:
        x: (N, 3) points, in lattice cells.
        lattice: (L + 1, L + 1, L + 1) random values, periodic (last slice equals
            the first), so the noise repeats every L cells.

    Warping each coordinate's fraction by the smoothstep ``3f^2 - 2f^3`` before
    trilinear interpolation gives smoothstep-interpolated value noise in a single
    ``grid_sample`` call.
    """
    period = lattice.shape[0] - 1
    cell = torch.floor(x)
    f = x - cell
    warped = torch.remainder(cell, period) + f * f * (3 - 2 * f)
    grid = (warped * (2.0 / period) - 1.0).reshape(1, 1, 1, -1, 3)
    out = torch.nn.functional.grid_sample(
        lattice[None, None], grid, mode="bilinear", padding_mode="border", align_corners=True
    )
    return out.reshape(-1)


def _fade(cycles_per_px: Tensor) -> Tensor:
    """Contrast kept for a pattern component: 1 up to 4 px per cycle, 0 from 2 px per cycle.

    Point-sampled textures alias; fading components near the Nyquist limit keeps
    colours consistent across views that see a surface at different sizes.
    """
    return (2.0 - 4.0 * cycles_per_px).clamp(0.0, 1.0)


def _pattern(
    scene: _Scene, local: Tensor, idx: Tensor, footprint: Tensor, lattice: Tensor
) -> Tensor:
    """Blend weight (N,) in [0, 1] between the two colours of each hit's material.

    Args:
        scene: the scene.
        local: (N, 3) hit points in their texture frames.
        idx: (N,) primitive of each hit.
        footprint: (N,) surface length covered by one pixel at each hit.
        lattice: the value-noise lattice, see :func:`_value_noise`.
    """
    kind = scene.kind[idx]
    w = torch.full((len(idx),), 0.5)
    freq = scene.freq[idx]
    x = local * freq[:, None]
    cpp = freq * footprint  # cycles per pixel at the base frequency
    m = kind == _NOISE
    if bool(m.any()):
        xm, jm, cm = x[m], idx[m], cpp[m]
        persist = scene.persist[jm]
        octaves = torch.arange(_NOISE_OCTAVES, dtype=torch.float32)[:, None]  # (O, 1)
        points = xm[None] * 2.0 ** octaves[..., None] + scene.offset[jm] * (octaves[..., None] + 1)
        noise = _value_noise(points.reshape(-1, 3), lattice).reshape(_NOISE_OCTAVES, -1)
        amp = persist[None] ** octaves  # (O, n)
        fade = _fade(cm[None] * 2.0**octaves)
        acc = (amp * fade * (noise - 0.5)).sum(0) / amp.sum(0)
        w[m] = (0.5 + acc * scene.contrast[jm]).clamp(0.0, 1.0)
    m = kind == _STRIPES
    if bool(m.any()):
        jm = idx[m]
        arg = 2 * math.pi * (x[m] * scene.stripe_dir[jm]).sum(-1) + scene.phase[jm]
        fade = _fade(cpp[m] * (1.0 + scene.sharp[jm] / 4.0))  # sharp edges carry harmonics
        w[m] = 0.5 + fade * (torch.sigmoid(scene.sharp[jm] * torch.sin(arg)) - 0.5)
    m = kind == _CHECKER
    if bool(m.any()):
        square = torch.remainder(torch.floor(x[m] + 0.5 * scene.offset[idx[m]]).sum(-1), 2.0)
        w[m] = 0.5 + _fade(cpp[m]) * (square - 0.5)
    return torch.where(kind == _FLAT, 0.0, w)


# --------------------------------------------------------------------------- rendering


def _check_args(height: int, width: int, num_views: int, rig: str) -> None:
    if height < 2 or width < 2:
        raise InputError("height, width", "image sizes >= 2", f"{height} x {width}")
    if num_views < 1:
        raise InputError("num_views", "at least 1 view", str(num_views))
    if rig not in (*RIGS, "random"):
        raise InputError("rig", "'ring', 'forward', 'stereo' or 'random'", repr(rig))


def render_scene(
    seed: int,
    height: int = 128,
    width: int = 160,
    num_views: int = 5,
    rig: Rig = "random",
    scale: float | None = None,
    photo_textures: bool = False,
    one_camera: bool = False,
) -> SyntheticScene:
    """Render one procedural scene with exact depth, deterministically from ``seed``.

    Geometry, cameras, materials, exposure and the scale are drawn from separate
    streams of the seed, so overriding ``scale`` (or fixing ``rig``) leaves the
    rest of the scene unchanged.

    Args:
        seed: the scene's seed; training uses seeds below :data:`HELDOUT_FIRST_SEED`.
        height: image height H in pixels.
        width: image width W in pixels.
        num_views: number of views V; view 0 is the reference.
        rig: ``"ring"`` (object-centric arc), ``"forward"`` (forward-facing, on a
            plane), ``"stereo"`` (rectified cameras on a line, sideways
            baselines) or ``"random"`` (ring or forward, drawn from the seed).
        scale: global scale of geometry and translations; ``None`` draws it
            log-uniformly from :data:`SCALE_RANGE`.
        photo_textures: texture about half of the surfaces with photographs
            (:mod:`gdmvs.data.synthetic.textures`), drawn from a separate stream of the
            seed, so ``False`` renders exactly the scene it always did.
        one_camera: every view gets view 0's intrinsics, as photos of one
            camera at one zoom do (what ``colmap feature_extractor
            --ImageReader.single_camera 1`` assumes); the scene, the poses and
            view 0 stay as they are without it.

    Returns:
        The scene: images (V, 3, H, W), depths (V, H, W), K (V, 3, 3), poses
        (V, 4, 4), all float32.

    Raises:
        InputError: for sizes below 2, no views, an unknown rig or a scale that is
            not finite and positive.

    Example:
        >>> s = render_scene(7, height=16, width=20, num_views=3)
        >>> tuple(s.images.shape), tuple(s.depths.shape), s.rig in ("ring", "forward")
        ((3, 3, 16, 20), (3, 16, 20), True)
        >>> bool((s.depths > 0).all()), 0.0 <= float(s.images.min()) <= float(s.images.max()) <= 1.0
        (True, True)
        >>> t = render_scene(7, height=16, width=20, num_views=3, scale=2 * s.scale)
        >>> bool(torch.allclose(t.depths, 2 * s.depths))
        True
    """
    _check_args(height, width, num_views, rig)
    scale = _scene_scale(seed, scale)
    if rig == "random":
        rig = "ring" if _Draw(_generator(seed, 4)).p(0.5) else "forward"
    # Draw a fixed number of cameras, so that fewer views give a prefix of the same scene.
    cams = _cameras(seed, rig, height, width, max(num_views, _MIN_CAMERAS))
    scene = _build_scene(seed, cams)
    if one_camera:
        cams = _Cameras(cams.K[:1].expand_as(cams.K).clone(), cams.R, cams.centres)
    views = _Cameras(*(x[:num_views] for x in (cams.K, cams.R, cams.centres)))
    origins, dirs = _view_rays(views, height, width)
    t, idx = _cast(scene, origins, dirs.reshape(num_views, height, width, 3), views)
    t = t.reshape(num_views, -1)
    look = _Draw(_generator(seed, 5))  # the lattice of the noise, then the exposure
    albedo, normals, idx = _albedo(seed, scene, views, origins, dirs, t, idx, look, photo_textures)
    colour = _shade(scene, albedo, normals, idx)
    images = _expose(look, colour, num_views, max(num_views, _MIN_CAMERAS))
    return SyntheticScene(
        images=images.reshape(num_views, height, width, 3).permute(0, 3, 1, 2).contiguous(),
        depths=(t * scale).reshape(num_views, height, width).contiguous(),
        K=views.K.float(),
        poses=_poses(views, scale).float(),
        scale=float(scale),
        rig=rig,
    )


def _scene_scale(seed: int, scale: float | None) -> float:
    """``scale``, checked, or drawn log-uniformly from ``SCALE_RANGE`` (stream 0 of the seed)."""
    scale_draw = _Draw(_generator(seed, 0))
    drawn_scale = math.exp(scale_draw.u(math.log(SCALE_RANGE[0]), math.log(SCALE_RANGE[1])))
    if scale is None:
        return drawn_scale
    if not (math.isfinite(scale) and scale > 0):
        raise InputError("scale", "a finite positive float", repr(scale))
    return scale


def _view_rays(views: _Cameras, height: int, width: int) -> tuple[Tensor, Tensor]:
    """``(origins (V, 3), directions (V, H W, 3))`` float32, world frame, unit camera z.

    With unit camera z, a ray's hit parameter is the z-depth.
    """
    v_px, u_px = torch.meshgrid(
        torch.arange(height, dtype=torch.float64),
        torch.arange(width, dtype=torch.float64),
        indexing="ij",
    )
    pix = torch.stack([u_px, v_px, torch.ones_like(u_px)], dim=-1).reshape(1, -1, 3)
    rays_cam = pix @ torch.linalg.inv(views.K).transpose(1, 2)  # (V, S, 3)
    return views.centres.float(), (rays_cam @ views.R).float()  # R^T applied to row vectors


def _noise_lattice(look: _Draw) -> Tensor:
    """The value-noise lattice, periodic: ``(P + 1, P + 1, P + 1)``, P = ``_NOISE_PERIOD``."""
    lattice = look.ut(0.0, 1.0, _NOISE_PERIOD, _NOISE_PERIOD, _NOISE_PERIOD).float()
    lattice = torch.cat([lattice, lattice[:1]], 0)
    lattice = torch.cat([lattice, lattice[:, :1]], 1)
    return torch.cat([lattice, lattice[:, :, :1]], 2)


def _albedo(
    seed: int,
    scene: _Scene,
    views: _Cameras,
    origins: Tensor,
    dirs: Tensor,
    t: Tensor,
    idx: Tensor,
    look: _Draw,
    photo_textures: bool,
) -> tuple[Tensor, Tensor, Tensor]:
    """Each ray's surface colour before shading, and its normal (facing the camera).

    Args:
        seed: the scene's seed (its photo textures' stream).
        scene: the scene the rays hit.
        views: the cameras, unit scale.
        origins: ``(V, 3)`` ray origins; ``dirs``: ``(V, S, 3)`` directions (unit camera z).
        dirs: see ``origins``.
        t: ``(V, S)`` hit depths.
        idx: the primitive each ray hits, ``V S`` items.
        look: the scene's stream of looks (the noise lattice is drawn from it here).
        photo_textures: texture about half of the primitives with photographs.

    Returns:
        ``(albedo (V S, 3), normals (V S, 3), primitive (V S,))``.
    """
    num_views = t.shape[0]
    num_rays = t.numel()
    hit = (origins[:, None] + t[..., None] * dirs).reshape(num_rays, 3)
    flat_idx = idx.reshape(num_rays)
    flat_dirs = dirs.reshape(num_rays, 3)
    normals = _normals(scene, hit, flat_idx)
    normals = torch.where(((normals * flat_dirs).sum(-1, keepdim=True) > 0), -normals, normals)
    local = torch.einsum("nk,nkj->nj", hit - scene.tex_c[flat_idx], scene.tex_rot[flat_idx])
    lattice = _noise_lattice(look)
    # One pixel spans depth / f along the image plane, more on surfaces seen at a slant.
    slant = ((normals * flat_dirs).sum(-1).abs() / flat_dirs.norm(dim=-1)).clamp(min=0.2)
    footprint = (t / views.K[:num_views, 0, 0, None].float()).reshape(num_rays) * (
        flat_dirs.norm(dim=-1) / slant
    )
    w = _pattern(scene, local, flat_idx, footprint, lattice)[:, None]
    albedo = scene.col0[flat_idx] + (scene.col1[flat_idx] - scene.col0[flat_idx]) * w
    if photo_textures:
        albedo = _photo_albedo(seed, scene, albedo, local, normals, footprint, flat_idx)
    return albedo, normals, flat_idx


def _shade(scene: _Scene, albedo: Tensor, normals: Tensor, idx: Tensor) -> Tensor:
    """Lambert shading with ambient light (the background unlit, at its gain): ``(N, 3)``."""
    lambert = (normals @ scene.light_dir).clamp(min=0.0)
    shade = scene.ambient + (1.0 - scene.ambient) * lambert
    shade = torch.where(scene.ptype[idx] == _BACKGROUND, scene.bg_gain, shade)
    return albedo * shade[:, None] * scene.light_col


def _expose(look: _Draw, colour: Tensor, num_views: int, n_cam: int) -> Tensor:
    """Per-view exposure (gain, slight white balance, offset), faint noise, clipping.

    ``n_cam`` exposures are drawn whatever ``num_views`` is (fewer views, a prefix).
    Returns ``(V, H W, 3)`` in [0, 1].
    """
    gain = torch.exp(look.ut(-0.1, 0.1, n_cam, 1, 1)) * (1 + look.ut(-0.02, 0.02, n_cam, 1, 3))
    bias = look.ut(-0.02, 0.02, n_cam, 1, 1)
    img = colour.reshape(num_views, -1, 3) * gain[:num_views].float() + bias[:num_views].float()
    noise_std = look.u(0.001, 0.006) if look.p(0.5) else 0.0
    if noise_std > 0:
        noise = [torch.randn(img.shape[1:], generator=look.g) for _ in range(num_views)]
        img = img + noise_std * torch.stack(noise)
    return img.clamp(0.0, 1.0)


def _poses(views: _Cameras, scale: float) -> Tensor:
    """``(V, 4, 4)`` float64 world-to-camera poses of unit-scale cameras, scaled by ``scale``."""
    poses = torch.eye(4, dtype=torch.float64).repeat(len(views.R), 1, 1)
    poses[:, :3, :3] = views.R
    poses[:, :3, 3] = -(views.R @ views.centres[..., None])[..., 0] * scale
    return poses


def _photo_albedo(
    seed: int,
    scene: _Scene,
    albedo: Tensor,
    local: Tensor,
    normals: Tensor,
    footprint: Tensor,
    idx: Tensor,
) -> Tensor:
    """Replace the albedo of photo-textured primitives (stream 7 of the seed)."""
    from gdmvs.data.synthetic.textures import PHOTO_NAMES, photo_colour

    d = _Draw(_generator(seed, 7))
    P = len(scene.kind)
    use = torch.tensor([d.p(0.5) for _ in range(P)])
    photo = torch.tensor([d.i(0, len(PHOTO_NAMES) - 1) for _ in range(P)])
    density = torch.tensor([math.exp(d.u(math.log(30.0), math.log(300.0))) for _ in range(P)])
    angle = torch.tensor([d.u(0.0, 2 * math.pi) for _ in range(P)])
    gain = torch.exp(d.ut(-0.3, 0.3, P, 1)) * (1 + d.ut(-0.2, 0.2, P, 3))
    m = use[idx]
    if not bool(m.any()):
        return albedo
    j = idx[m]
    n_local = torch.einsum("nk,nkj->nj", normals[m], scene.tex_rot[j])
    col = photo_colour(
        local[m],
        n_local,
        footprint[m],
        photo[j],
        density[j].float(),
        angle[j].float(),
        gain[j].float(),
    )
    out = albedo.clone()
    out[m] = col
    return out


def render_batch(
    seeds: Sequence[int],
    height: int = 128,
    width: int = 160,
    num_views: int = 5,
    rig: Rig = "random",
) -> dict[str, Tensor]:
    """Render several scenes and stack them.

    Args:
        seeds: one seed per scene (B of them).
        height: image height H.
        width: image width W.
        num_views: views per scene V.
        rig: as in :func:`render_scene`.

    Returns:
        ``images`` (B, V, 3, H, W), ``depths`` (B, V, H, W), ``K`` (B, V, 3, 3)
        and ``poses`` (B, V, 4, 4), all float32.

    Raises:
        InputError: for an empty ``seeds`` or the errors of :func:`render_scene`.

    Example:
        >>> b = render_batch([1, 2], height=16, width=20, num_views=2)
        >>> tuple(b["images"].shape), tuple(b["poses"].shape)
        ((2, 2, 3, 16, 20), (2, 2, 4, 4))
    """
    if len(seeds) == 0:
        raise InputError("seeds", "at least one seed", "an empty sequence")
    scenes = [render_scene(s, height, width, num_views, rig).to_dict() for s in seeds]
    return {key: torch.stack([s[key] for s in scenes]) for key in scenes[0]}


def heldout_scenes(
    n: int = 50,
    height: int = 256,
    width: int = 320,
    num_views: int = 5,
    first_seed: int = HELDOUT_FIRST_SEED,
) -> list[SyntheticScene]:
    """The fixed held-out set: scenes of seeds ``first_seed .. first_seed + n - 1``.

    Args:
        n: number of scenes.
        height: image height H.
        width: image width W.
        num_views: views per scene V.
        first_seed: first seed, at least :data:`HELDOUT_FIRST_SEED` so the set is
            disjoint from training seeds.

    Returns:
        ``n`` scenes, rig drawn per seed.

    Raises:
        InputError: if ``first_seed`` is below :data:`HELDOUT_FIRST_SEED`.

    Example:
        >>> scenes = heldout_scenes(2, height=16, width=20, num_views=2)
        >>> len(scenes), tuple(scenes[0].images.shape)
        (2, (2, 3, 16, 20))
    """
    if first_seed < HELDOUT_FIRST_SEED:
        raise InputError("first_seed", f">= {HELDOUT_FIRST_SEED} (held-out seeds)", str(first_seed))
    return [render_scene(first_seed + i, height, width, num_views) for i in range(n)]
