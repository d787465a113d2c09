"""Procedural multi-view scenes with exact depth, rendered by analytic ray casting.

Every scene is a pure function of an integer seed: a handful of textured objects
(spheres, rotated boxes, thin slabs, discs, thick cylinders and thin poles) on a
ground plane, all inside a large background sphere seen from inside, so every
pixel has a finite positive depth. Textures are defined on the 3D surface point
in each object's own frame (value noise at several octaves, stripes, checkers, or
flat colour), so they are consistent across views; shading is Lambertian under
one directional light, and each view gets a small exposure change and optional
faint noise. Cameras follow one of two rigs: ``"ring"`` (object-centric, DTU-like
arc looking at the scene centre) or ``"forward"`` (cameras near a plane, all
looking forward, LLFF-like).

World frame (unit scale): z is up, the ground is the plane z = 0, the cameras
look at a point just above the world origin from 2 to 5 units away, and the
objects stand in a cluster around the origin or elsewhere in the reference view,
never near a camera. A global scale factor, drawn log-uniformly in [1e-2, 1e2],
then multiplies all geometry: camera translations and depths scale with it,
images do not change.

Rendering is vectorised over all pixels of all views; each object is tested only
on the pixels inside its projected bounding sphere. Textures fade out as they
approach the pixel Nyquist limit, so point sampling does not alias.

Conventions are the package's (docs/conventions.md): images (V, 3, H, W) in
[0, 1]; K in pixels with integer coordinates at pixel centres; poses
world-to-camera ``[R|t; 0 0 0 1]`` with OpenCV axes; depth is z in each view's
camera; view 0 is the reference.

Randomness comes only from local :class:`torch.Generator` objects seeded from
the scene seed, never from the global RNG. Training seeds are below
:data:`HELDOUT_FIRST_SEED`; :func:`heldout_scenes` uses seeds from there on.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import Tensor

from gdmvs.errors import InputError

__all__ = [
    "HELDOUT_FIRST_SEED",
    "RIGS",
    "SCALE_RANGE",
    "SyntheticDataset",
    "SyntheticScene",
    "heldout_scenes",
    "render_batch",
    "render_scene",
]

HELDOUT_FIRST_SEED = 1_000_000
"""Seeds at or above this value are reserved for the held-out set."""

SCALE_RANGE = (1e-2, 1e2)
"""The range the global scene scale is drawn from, log-uniformly."""

Rig = Literal["ring", "forward", "stereo", "random"]
RIGS = ("ring", "forward", "stereo")
"""The camera rigs; ``"random"`` draws ring or forward from the seed."""

_EPS_T = 1e-4  # smallest accepted ray parameter (unit scale), against self-hits
_INF = float("inf")

# Primitive type codes; per-primitive tables are ordered by type in this order.
_SPHERE, _BOX, _CYLINDER, _DISC, _GROUND, _BACKGROUND = range(6)

# Texture kinds.
_FLAT, _NOISE, _STRIPES, _CHECKER = range(4)

_MIN_CAMERAS = 10  # cameras drawn per scene at least (objects keep clear of all of them)
_NOISE_OCTAVES = 4
_NOISE_PERIOD = 64  # lattice cells before the value noise repeats


# --------------------------------------------------------------------------- public types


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


# --------------------------------------------------------------------------- randomness


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    return x ^ (x >> 31)


def _generator(seed: int, stream: int) -> torch.Generator:
    """A generator for one independent stream of a scene's randomness.

    Separate streams (geometry, cameras, ...) keep e.g. a given ``scale`` or
    ``rig`` from changing the rest of the scene. torch's CPU generator keeps
    only 32 bits of its seed, so the 64-bit mix is folded to 32 bits.
    """
    h = _splitmix64(_splitmix64(seed & 0xFFFFFFFFFFFFFFFF) ^ (stream * 0x632BE59BD9B4E019))
    return torch.Generator().manual_seed((h ^ (h >> 32)) & 0xFFFFFFFF)


class _Draw:
    """Scalar draws from one generator, buffered: one torch call serves many small draws."""

    def __init__(self, g: torch.Generator) -> None:
        self.g = g
        self._buf: list[float] = []

    def _next(self) -> float:
        if not self._buf:
            self._buf = torch.rand(256, generator=self.g, dtype=torch.float64).tolist()[::-1]
        return self._buf.pop()

    def u(self, lo: float, hi: float) -> float:
        return lo + (hi - lo) * self._next()

    def ut(self, lo: float, hi: float, *shape: int) -> Tensor:
        """Uniform float64 tensor; large ones come straight from the generator."""
        n = math.prod(shape)
        if n > 64:
            return lo + (hi - lo) * torch.rand(shape, generator=self.g, dtype=torch.float64)
        return torch.tensor([self.u(lo, hi) for _ in range(n)], dtype=torch.float64).reshape(shape)

    def i(self, lo: int, hi: int) -> int:
        """Integer in [lo, hi] inclusive."""
        return lo + min(int(self._next() * (hi - lo + 1)), hi - lo)

    def p(self, prob: float) -> bool:
        return self._next() < prob

    def choice(self, weights: Sequence[float]) -> int:
        x, acc = self._next() * sum(weights), 0.0
        for k, w in enumerate(weights):
            acc += w
            if x < acc and w > 0:
                return k
        return max(k for k, w in enumerate(weights) if w > 0)

    def unit(self) -> Tensor:
        """Uniformly distributed unit 3-vector (normalised Box-Muller normals)."""
        v = torch.tensor([self._normal() for _ in range(3)], dtype=torch.float64)
        return torch.nn.functional.normalize(v, dim=0)

    def _normal(self) -> float:
        r = math.sqrt(-2.0 * math.log(1.0 - self._next()))
        return r * math.cos(2 * math.pi * self._next())

    def rotation(self) -> Tensor:
        q = torch.tensor([self._normal() for _ in range(4)], dtype=torch.float64)
        return _quat_to_matrix(q / q.norm().clamp(min=1e-12))


def _quat_to_matrix(q: Tensor) -> Tensor:
    w, x, y, z = q.unbind()
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def _axis_rotation(axis: int, angle: float) -> Tensor:
    c, s = math.cos(angle), math.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = torch.eye(3, dtype=torch.float64)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def _small_rotation(d: _Draw, max_deg: float) -> Tensor:
    """A rotation by independent random angles of at most ``max_deg`` about x, y and z."""
    a = [math.radians(d.u(-max_deg, max_deg)) for _ in range(3)]
    return _axis_rotation(2, a[2]) @ _axis_rotation(1, a[1]) @ _axis_rotation(0, a[0])


# --------------------------------------------------------------------------- scene description


@dataclass
class _Scene:
    """Unit-scale scene: primitives grouped by type, plus per-primitive materials.

    Local frames: ``local = (p - centre) @ rot``, i.e. the columns of ``rot`` are
    the local axes in world coordinates. Per-primitive tables (``kind`` to
    ``tex_*``) are ordered spheres, boxes, cylinders, discs, ground, background.
    """

    sph_c: Tensor  # (Ms, 3)
    sph_r: Tensor  # (Ms,)
    box_c: Tensor  # (Mb, 3)
    box_rot: Tensor  # (Mb, 3, 3)
    box_h: Tensor  # (Mb, 3) half sizes
    cyl_c: Tensor  # (Mc, 3)
    cyl_rot: Tensor  # (Mc, 3, 3), axis = local z
    cyl_r: Tensor  # (Mc,)
    cyl_h: Tensor  # (Mc,) half length
    disc_c: Tensor  # (Md, 3)
    disc_n: Tensor  # (Md, 3)
    disc_r: Tensor  # (Md,)
    bg_radius: float
    ptype: Tensor  # (P,) int64 primitive type
    tex_c: Tensor  # (P, 3) texture frame origin
    tex_rot: Tensor  # (P, 3, 3) texture frame
    kind: Tensor  # (P,) int64 texture kind
    col0: Tensor  # (P, 3)
    col1: Tensor  # (P, 3)
    freq: Tensor  # (P,) cycles per unit length
    stripe_dir: Tensor  # (P, 3)
    phase: Tensor  # (P,)
    sharp: Tensor  # (P,) stripe edge sharpness
    contrast: Tensor  # (P,) noise contrast
    persist: Tensor  # (P,) noise octave persistence
    offset: Tensor  # (P, 3) noise lattice offset
    light_dir: Tensor  # (3,) unit, towards the light
    light_col: Tensor  # (3,)
    ambient: float
    bg_gain: float


def _material(
    d: _Draw, weights: Sequence[float], freq: dict[int, tuple[float, float]]
) -> dict[str, Any]:
    kind = d.choice(weights)
    col0 = d.ut(0.03, 0.97, 3)
    col1 = d.ut(0.03, 0.97, 3)
    if kind == _FLAT:
        col1 = col0.clone()
    lo, hi = freq.get(kind, (1.0, 1.0))
    return {
        "kind": kind,
        "col0": col0,
        "col1": col1,
        "freq": math.exp(d.u(math.log(lo), math.log(hi))),
        "stripe_dir": d.unit(),
        "phase": d.u(0.0, 2 * math.pi),
        "sharp": d.u(1.0, 8.0),
        "contrast": d.u(1.5, 3.0),
        "persist": d.u(0.45, 0.65),
        "offset": d.ut(-100.0, 100.0, 3),
    }


_OBJ_TEX = (0.2, 0.45, 0.15, 0.2)
_OBJ_FREQ = {_NOISE: (1.5, 8.0), _STRIPES: (2.0, 10.0), _CHECKER: (2.0, 8.0)}


def _place_xy(d: _Draw, radius: float = 1.2) -> tuple[float, float]:
    r, a = radius * math.sqrt(d.u(0.0, 1.0)), d.u(0.0, 2 * math.pi)
    return r * math.cos(a), r * math.sin(a)


def _yaw(d: _Draw) -> Tensor:
    return _axis_rotation(2, d.u(0.0, 2 * math.pi))


def _anchor_xy(d: _Draw, cams: _Cameras, bg_radius: float) -> tuple[float, float]:
    """Ground position of an object: in the central cluster, or seen by the reference camera."""
    if d.p(0.5):
        return _place_xy(d)
    k0, r0, c0 = cams.K[0], cams.R[0], cams.centres[0]
    xn = d.u(-1.1, 1.1) * float(k0[0, 2]) / float(k0[0, 0])
    yn = d.u(-0.5, 1.1) * float(k0[1, 2]) / float(k0[1, 1])
    ray = r0.T @ torch.tensor([xn, yn, 1.0], dtype=torch.float64)
    p = c0 + d.u(0.4, 1.3) * float(c0.norm()) * ray / ray.norm()
    if float(p[:2].norm()) > 0.5 * bg_radius:
        return _place_xy(d)
    return float(p[0]), float(p[1])


def _build_scene(seed: int, cams: _Cameras) -> _Scene:
    """Objects, ground, background, materials and light; objects keep clear of all cameras."""
    d = _Draw(_generator(seed, 1))
    bg_radius = d.u(7.0, 12.0)
    sph: list[tuple[Tensor, float]] = []
    box: list[tuple[Tensor, Tensor, Tensor]] = []
    cyl: list[tuple[Tensor, Tensor, float, float]] = []
    disc: list[tuple[Tensor, Tensor, float]] = []
    n_obj = d.i(6, 14)
    # 0 sphere, 1 box, 2 thin slab, 3 thin pole, 4 thick cylinder, 5 disc
    kinds = [d.choice((0.2, 0.2, 0.15, 0.2, 0.1, 0.15)) for _ in range(n_obj)]
    if not any(k in (2, 3) for k in kinds):  # always some thin parts with sharp depth edges
        kinds[0] = 3 if d.p(0.6) else 2
    for k in kinds:
        for _attempt in range(6):
            x, y = _anchor_xy(d, cams, bg_radius)
            rot = torch.eye(3, dtype=torch.float64)
            if k == 0:
                r = d.u(0.1, 0.45)
                z = r + (d.u(0.0, 0.6) if d.p(0.35) else 0.0)
                bound = r
            elif k == 1:
                h = d.ut(0.08, 0.4, 3)
                mode = d.choice((0.3, 0.4, 0.3))  # axis-aligned, yawed, fully rotated
                rot = [rot, _yaw(d), d.rotation()][mode]
                z = float(h[2]) if mode < 2 else d.u(0.2, 0.7)
                bound = float(h.norm())
            elif k == 2:
                h = d.ut(0.15, 0.5, 3)
                h[0] = d.u(0.004, 0.02)
                if d.p(0.6):  # upright board
                    rot = _yaw(d) @ _axis_rotation(1, math.radians(d.u(-15.0, 15.0)))
                    z = float(h[2]) * d.u(0.7, 1.3)
                else:  # table-top like, floating
                    rot = _yaw(d) @ _axis_rotation(1, math.pi / 2 + math.radians(d.u(-20.0, 20.0)))
                    z = d.u(0.2, 0.8)
                bound = float(h.norm())
            elif k in (3, 4):
                if k == 3:
                    r, hl = d.u(0.008, 0.04), d.u(0.3, 0.65)
                    tilt = math.radians(d.u(0.0, 30.0)) if d.p(0.4) else 0.0
                else:
                    r, hl = d.u(0.1, 0.35), d.u(0.1, 0.5)
                    tilt = math.radians(d.u(0.0, 90.0)) if d.p(0.3) else 0.0
                rot = _yaw(d) @ _axis_rotation(0, tilt)
                z = hl * math.cos(tilt) + r * math.sin(tilt)
                bound = math.hypot(r, hl)
            else:
                r = d.u(0.15, 0.5)
                n = d.unit()
                z, bound = d.u(0.1, 0.9), r
            c = torch.tensor([x, y, z], dtype=torch.float64)
            # Keep every camera outside the object and the object from filling a view.
            if float((cams.centres - c).norm(dim=-1).min()) < 2 * bound + 0.2:
                continue
            if k == 0:
                sph.append((c, r))
            elif k in (1, 2):
                box.append((c, rot, h))
            elif k in (3, 4):
                cyl.append((c, rot, r, hl))
            else:
                disc.append((c, n, r))
            break

    eye = torch.eye(3, dtype=torch.float64)
    frames: list[tuple[Tensor, Tensor]] = []
    frames += [(c, d.rotation()) for c, _ in sph]
    frames += [(c, rot) for c, rot, _ in box]
    frames += [(c, rot) for c, rot, _, _ in cyl]
    frames += [(c, d.rotation()) for c, _, _ in disc]
    zero = torch.zeros(3, dtype=torch.float64)
    frames += [(zero, _yaw(d)), (zero, eye)]
    ptype = [_SPHERE] * len(sph) + [_BOX] * len(box) + [_CYLINDER] * len(cyl)
    ptype += [_DISC] * len(disc) + [_GROUND, _BACKGROUND]

    mats = [_material(d, _OBJ_TEX, _OBJ_FREQ) for _ in range(len(ptype) - 2)]
    mats.append(
        _material(
            d,
            (0.25, 0.45, 0.15, 0.15),
            {_NOISE: (1.0, 6.0), _STRIPES: (1.0, 5.0), _CHECKER: (1.0, 4.0)},
        )
    )
    mats.append(_material(d, (0.35, 0.65, 0.0, 0.0), {_NOISE: (0.3, 1.5)}))

    light_el, light_az = math.radians(d.u(25.0, 80.0)), d.u(0.0, 2 * math.pi)
    light = torch.tensor(
        [
            math.cos(light_el) * math.cos(light_az),
            math.cos(light_el) * math.sin(light_az),
            math.sin(light_el),
        ],
        dtype=torch.float64,
    )

    def stack(xs: list[Tensor], *shape: int) -> Tensor:
        return torch.stack(xs).float() if xs else torch.zeros(0, *shape)

    def scalars(xs: list[float]) -> Tensor:
        return torch.tensor(xs, dtype=torch.float32)

    def mat(key: str) -> Tensor:
        vals = [m[key] for m in mats]
        return torch.stack(vals).float() if isinstance(vals[0], Tensor) else scalars(vals)

    return _Scene(
        sph_c=stack([c for c, _ in sph], 3),
        sph_r=scalars([r for _, r in sph]),
        box_c=stack([c for c, _, _ in box], 3),
        box_rot=stack([rot for _, rot, _ in box], 3, 3),
        box_h=stack([h for _, _, h in box], 3),
        cyl_c=stack([c for c, _, _, _ in cyl], 3),
        cyl_rot=stack([rot for _, rot, _, _ in cyl], 3, 3),
        cyl_r=scalars([r for _, _, r, _ in cyl]),
        cyl_h=scalars([h for _, _, _, h in cyl]),
        disc_c=stack([c for c, _, _ in disc], 3),
        disc_n=stack([n for _, n, _ in disc], 3),
        disc_r=scalars([r for _, _, r in disc]),
        bg_radius=bg_radius,
        ptype=torch.tensor(ptype, dtype=torch.int64),
        tex_c=stack([c for c, _ in frames], 3),
        tex_rot=stack([rot for _, rot in frames], 3, 3),
        kind=torch.tensor([m["kind"] for m in mats], dtype=torch.int64),
        col0=mat("col0"),
        col1=mat("col1"),
        freq=mat("freq"),
        stripe_dir=mat("stripe_dir"),
        phase=mat("phase"),
        sharp=mat("sharp"),
        contrast=mat("contrast"),
        persist=mat("persist"),
        offset=mat("offset"),
        light_dir=light.float(),
        light_col=(1.0 + d.ut(-0.05, 0.05, 3)).float(),
        ambient=d.u(0.25, 0.5),
        bg_gain=d.u(0.6, 1.0),
    )


# --------------------------------------------------------------------------- cameras


def _look_at(centre: Tensor, target: Tensor) -> Tensor:
    """World-to-camera rotation (OpenCV axes) for a camera at ``centre`` facing ``target``."""
    fwd = target - centre
    fwd = fwd / fwd.norm()
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    right = torch.linalg.cross(fwd, up)
    right = right / right.norm()
    down = torch.linalg.cross(fwd, right)
    return torch.stack([right, down, fwd])


def _direction(az: float, el: float) -> Tensor:
    return torch.tensor(
        [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)],
        dtype=torch.float64,
    )


@dataclass
class _Cameras:
    """Unit-scale cameras, float64: K (V, 3, 3), R (V, 3, 3) world-to-camera, centres (V, 3)."""

    K: Tensor
    R: Tensor
    centres: Tensor


def _cameras(seed: int, rig: str, height: int, width: int, num_views: int) -> _Cameras:
    """Draw the cameras of one rig (see the module docstring for the two kinds)."""
    d = _Draw(_generator(seed, 2 if rig == "ring" else 3))
    target = torch.tensor([0.0, 0.0, d.u(0.2, 0.45)], dtype=torch.float64)
    rots: list[Tensor] = []
    centres: list[Tensor] = []
    if rig == "ring":
        dist0, el0 = d.u(2.6, 4.2), math.radians(d.u(12.0, 45.0))
        az0, span = d.u(0.0, 2 * math.pi), math.radians(d.u(10.0, 45.0))
        for v in range(num_views):
            az, el, dist = az0, el0, dist0
            if v > 0:
                az = az0 + d.u(-span, span)
                el = min(
                    max(el0 + math.radians(d.u(-12.0, 12.0)), math.radians(8.0)), math.radians(70.0)
                )
                dist = dist0 * d.u(0.85, 1.15)
            c = target + dist * _direction(az, el)
            look = target + d.ut(-0.15, 0.15, 3)
            rots.append(_small_rotation(d, 3.0) @ _look_at(c, look))
            centres.append(c)
    elif rig == "stereo":
        # Rectified: one rotation, centres on the camera's x axis (ref, +b, -b, +2b, ...),
        # disparities up to about a quarter of the image width.
        dist0, el0 = d.u(2.8, 4.5), math.radians(d.u(4.0, 25.0))
        c0 = target + dist0 * _direction(d.u(0.0, 2 * math.pi), el0)
        yaw, pitch = math.radians(d.u(-12.0, 12.0)), math.radians(d.u(-5.0, 5.0))
        r0 = _axis_rotation(0, pitch) @ _axis_rotation(1, yaw) @ _look_at(c0, target)
        base = dist0 * math.exp(d.u(math.log(0.02), math.log(0.15)))
        for v in range(num_views):
            k = (v + 1) // 2 * (1 if v % 2 else -1)
            c = c0 + r0.T @ torch.tensor([base * k, 0.0, 0.0], dtype=torch.float64)
            rots.append(r0)
            centres.append(c)
    else:
        dist0, el0 = d.u(2.8, 4.5), math.radians(d.u(4.0, 25.0))
        c0 = target + dist0 * _direction(d.u(0.0, 2 * math.pi), el0)
        yaw, pitch = math.radians(d.u(-12.0, 12.0)), math.radians(d.u(-5.0, 5.0))
        r0 = _axis_rotation(0, pitch) @ _axis_rotation(1, yaw) @ _look_at(c0, target)
        base = dist0 * d.u(0.03, 0.2)
        for v in range(num_views):
            c = c0.clone()
            r = r0
            if v > 0:
                off = base * torch.stack([d.ut(-1.0, 1.0), d.ut(-0.5, 0.5), d.ut(-0.7, 0.7)])
                c = c0 + r0.T @ off
                c[2] = max(float(c[2]), 0.15)  # stay above the ground
                r = _small_rotation(d, 3.0) @ r0
            rots.append(r)
            centres.append(c)

    hfov = math.radians(d.u(40.0, 75.0))
    f0 = (width / 2) / math.tan(hfov / 2)
    vary_f = d.p(0.5)
    ks: list[Tensor] = []
    cy0 = 0.0
    for v in range(num_views):
        fx = f0 * (d.u(0.9, 1.1) if vary_f and v > 0 else 1.0)
        fy = fx * d.u(0.98, 1.02)
        cx = (width - 1) / 2 + d.u(-0.03, 0.03) * width
        cy = (height - 1) / 2 + d.u(-0.03, 0.03) * height
        if rig == "stereo":  # rectified: shared focal lengths and row; cx may differ
            fx, fy = f0, f0
            cy = cy0 = cy if v == 0 else cy0
        ks.append(
            torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)
        )
    return _Cameras(torch.stack(ks), torch.stack(rots), torch.stack(centres))


# --------------------------------------------------------------------------- ray casting
# Rays: origins o (V, 3), directions d (V, S, 3) with unit z in the camera, so the
# ray parameter t of a hit is its z-depth. Every intersector returns t (M, V, S),
# +inf where there is no hit.


def _safe(x: Tensor) -> Tensor:
    return torch.where(x.abs() < 1e-12, torch.full_like(x, 1e-12), x)


def _hit_spheres(o: Tensor, d: Tensor, c: Tensor, r: Tensor, inside: bool = False) -> Tensor:
    oc = o[None] - c[:, None]  # (M, V, 3)
    a = (d * d).sum(-1)  # (V, S)
    # Solve about the point of closest approach: r^2 - |q|^2 does not cancel
    # catastrophically the way b^2 - a c does for small, distant spheres.
    t_mid = -torch.einsum("vsk,mvk->mvs", d, oc) / a
    q = oc[:, :, None] + t_mid[..., None] * d[None]
    disc = (r * r)[:, None, None] - (q * q).sum(-1)
    half = (disc.clamp(min=0) / a).sqrt()
    t_far = t_mid + half
    if inside:
        t = t_far
    else:
        t_near = t_mid - half
        t = torch.where(t_near > _EPS_T, t_near, t_far)
    return torch.where((disc >= 0) & (t > _EPS_T), t, _INF)


def _local(o: Tensor, d: Tensor, c: Tensor, rot: Tensor) -> tuple[Tensor, Tensor]:
    ol = torch.einsum("mvk,mkj->mvj", o[None] - c[:, None], rot)  # (M, V, 3)
    dl = torch.einsum("vsk,mkj->mvsj", d, rot)  # (M, V, S, 3)
    return ol, dl


def _hit_boxes(o: Tensor, d: Tensor, c: Tensor, rot: Tensor, h: Tensor) -> Tensor:
    ol, dl = _local(o, d, c, rot)
    inv = 1.0 / _safe(dl)
    hh = h[:, None, None, :]
    t1 = (-hh - ol[:, :, None]) * inv
    t2 = (hh - ol[:, :, None]) * inv
    t_in = torch.minimum(t1, t2).amax(-1)
    t_out = torch.maximum(t1, t2).amin(-1)
    t = torch.where(t_in > _EPS_T, t_in, t_out)
    return torch.where((t_out >= t_in) & (t > _EPS_T), t, _INF)


def _hit_cylinders(o: Tensor, d: Tensor, c: Tensor, rot: Tensor, r: Tensor, h: Tensor) -> Tensor:
    ol, dl = _local(o, d, c, rot)
    ox, oy, oz = (x[..., None] for x in ol.unbind(-1))  # (M, V, 1)
    dx, dy, dz = dl.unbind(-1)  # (M, V, S)
    rr, hh = r[:, None, None], h[:, None, None]
    a = (dx * dx + dy * dy).clamp(min=1e-12)
    t_mid = -(ox * dx + oy * dy) / a  # closest approach to the axis, as in _hit_spheres
    qx, qy = ox + t_mid * dx, oy + t_mid * dy
    disc = rr * rr - qx * qx - qy * qy
    half = (disc.clamp(min=0) / a).sqrt()
    t = torch.full_like(dx, _INF)
    for ts in (t_mid - half, t_mid + half):
        ok = (disc >= 0) & (ts > _EPS_T) & ((oz + ts * dz).abs() <= hh)
        t = torch.where(ok & (ts < t), ts, t)
    dz_safe = _safe(dz)
    for zc in (-hh, hh):
        tc = (zc - oz) / dz_safe
        x, y = ox + tc * dx, oy + tc * dy
        ok = (tc > _EPS_T) & (x * x + y * y <= rr * rr)
        t = torch.where(ok & (tc < t), tc, t)
    return t


def _hit_discs(o: Tensor, d: Tensor, c: Tensor, n: Tensor, r: Tensor) -> Tensor:
    oc = o[None] - c[:, None]  # (M, V, 3)
    denom = _safe(torch.einsum("vsk,mk->mvs", d, n))
    t = -(oc * n[:, None]).sum(-1)[..., None] / denom
    p = oc[:, :, None] + t[..., None] * d[None]
    ok = (t > _EPS_T) & ((p * p).sum(-1) <= (r * r)[:, None, None])
    return torch.where(ok, t, _INF)


def _hit_ground(o: Tensor, d: Tensor) -> Tensor:
    t = -o[:, 2:3] / _safe(d[..., 2])
    return torch.where(t > _EPS_T, t, _INF)[None]


def _cast_brute(scene: _Scene, o: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
    """Nearest hit of every ray against every primitive: t (V, S) and primitive index (V, S).

    The reference for :func:`_cast`, which gives the same answer faster.
    """
    ts: list[Tensor] = []
    if len(scene.sph_r):
        ts.append(_hit_spheres(o, d, scene.sph_c, scene.sph_r))
    if len(scene.box_h):
        ts.append(_hit_boxes(o, d, scene.box_c, scene.box_rot, scene.box_h))
    if len(scene.cyl_r):
        ts.append(_hit_cylinders(o, d, scene.cyl_c, scene.cyl_rot, scene.cyl_r, scene.cyl_h))
    if len(scene.disc_r):
        ts.append(_hit_discs(o, d, scene.disc_c, scene.disc_n, scene.disc_r))
    ts.append(_hit_ground(o, d))
    bg = torch.tensor([scene.bg_radius], dtype=torch.float32)
    ts.append(_hit_spheres(o, d, torch.zeros(1, 3), bg, inside=True))
    t, idx = torch.cat(ts).min(dim=0)
    return t, idx


def _bounding_spheres(scene: _Scene) -> tuple[Tensor, Tensor]:
    """Centres (M, 3) and radii (M,) enclosing each object, in primitive order."""
    centres = torch.cat([scene.sph_c, scene.box_c, scene.cyl_c, scene.disc_c])
    radii = torch.cat(
        [scene.sph_r, scene.box_h.norm(dim=-1), torch.hypot(scene.cyl_r, scene.cyl_h), scene.disc_r]
    )
    return centres.double(), radii.double()


def _pixel_box(
    centre_cam: Sequence[float],
    radius: float,
    k: Sequence[Sequence[float]],
    height: int,
    width: int,
) -> tuple[int, int, int, int] | None:
    """Pixel rows ``[y0, y1)`` and columns ``[x0, x1)`` that can see a sphere; None if none can.

    Conservative: bounds x/z and y/z over the sphere's bounding box in the camera.
    """
    x, y, z = centre_cam
    if z + radius <= 0:
        return None
    if z - radius <= 1e-6:
        return 0, height, 0, width
    near, far = z - radius, z + radius

    def span(a: float) -> tuple[float, float]:
        lo = (a - radius) / (near if a - radius <= 0 else far)
        hi = (a + radius) / (near if a + radius >= 0 else far)
        return lo, hi

    (ulo, uhi), (vlo, vhi) = span(x), span(y)
    x0 = max(0, math.floor(k[0][0] * ulo + k[0][2]) - 1)
    x1 = min(width, math.ceil(k[0][0] * uhi + k[0][2]) + 2)
    y0 = max(0, math.floor(k[1][1] * vlo + k[1][2]) - 1)
    y1 = min(height, math.ceil(k[1][1] * vhi + k[1][2]) + 2)
    if x0 >= x1 or y0 >= y1:
        return None
    return y0, y1, x0, x1


def _hit_one(scene: _Scene, p: int, o: Tensor, d: Tensor) -> Tensor:
    """Ray parameters (1, V, S) of object ``p`` (an index into the primitive tables)."""
    counts = [len(scene.sph_r), len(scene.box_h), len(scene.cyl_r)]
    j = slice(p, p + 1)
    if p < counts[0]:
        return _hit_spheres(o, d, scene.sph_c[j], scene.sph_r[j])
    p -= counts[0]
    j = slice(p, p + 1)
    if p < counts[1]:
        return _hit_boxes(o, d, scene.box_c[j], scene.box_rot[j], scene.box_h[j])
    p -= counts[1]
    j = slice(p, p + 1)
    if p < counts[2]:
        return _hit_cylinders(
            o, d, scene.cyl_c[j], scene.cyl_rot[j], scene.cyl_r[j], scene.cyl_h[j]
        )
    p -= counts[2]
    j = slice(p, p + 1)
    return _hit_discs(o, d, scene.disc_c[j], scene.disc_n[j], scene.disc_r[j])


def _cast(scene: _Scene, o: Tensor, d: Tensor, cams: _Cameras) -> tuple[Tensor, Tensor]:
    """Nearest hit of every ray: t (V, H, W) and primitive index (V, H, W).

    Rays d (V, H, W, 3) from origins o (V, 3) of cameras ``cams``. Each object is
    tested only on the pixels inside its projected bounding sphere, which keeps
    the cost near one pass over the image however many objects there are.
    """
    num_views, height, width, _ = d.shape
    flat = d.reshape(num_views, -1, 3)
    n_obj = len(scene.ptype) - 2
    t_ground = _hit_ground(o, flat)[0]
    bg = torch.tensor([scene.bg_radius], dtype=torch.float32)
    t_bg = _hit_spheres(o, flat, torch.zeros(1, 3), bg, inside=True)[0]
    ground_first = t_ground < t_bg
    t = torch.where(ground_first, t_ground, t_bg).reshape(num_views, height, width)
    idx = torch.where(ground_first, n_obj, n_obj + 1).reshape(num_views, height, width)
    if n_obj == 0:
        return t, idx
    centres, radii = _bounding_spheres(scene)
    centres_cam = torch.einsum("vij,vmj->vmi", cams.R, centres[None] - cams.centres[:, None])
    cam_list, radius_list, k_list = centres_cam.tolist(), radii.tolist(), cams.K.tolist()
    for p in range(n_obj):
        for v in range(num_views):
            box = _pixel_box(cam_list[v][p], radius_list[p], k_list[v], height, width)
            if box is None:
                continue
            y0, y1, x0, x1 = box
            rays = d[v, y0:y1, x0:x1].reshape(1, -1, 3)
            t_p = _hit_one(scene, p, o[v : v + 1], rays).reshape(y1 - y0, x1 - x0)
            t_crop = t[v, y0:y1, x0:x1]
            nearer = t_p < t_crop
            t[v, y0:y1, x0:x1] = torch.where(nearer, t_p, t_crop)
            idx[v, y0:y1, x0:x1] = torch.where(nearer, p, idx[v, y0:y1, x0:x1])
    return t, idx


def _normals(scene: _Scene, p: Tensor, idx: Tensor) -> Tensor:
    """Outward (geometric) normals (N, 3) at hit points p (N, 3) of primitives idx (N,)."""
    n = torch.zeros_like(p)
    ptype = scene.ptype[idx]
    start = 0
    for code, count in (
        (_SPHERE, len(scene.sph_r)),
        (_BOX, len(scene.box_h)),
        (_CYLINDER, len(scene.cyl_r)),
        (_DISC, len(scene.disc_r)),
    ):
        m = ptype == code
        if count == 0 or not bool(m.any()):
            start += count
            continue
        j = idx[m] - start
        pm = p[m]
        if code == _SPHERE:
            nm = (pm - scene.sph_c[j]) / scene.sph_r[j, None]
        elif code == _DISC:
            nm = scene.disc_n[j]
        else:
            c, rot = (scene.box_c, scene.box_rot) if code == _BOX else (scene.cyl_c, scene.cyl_rot)
            rot_j = rot[j]
            pl = torch.einsum("nk,nkj->nj", pm - c[j], rot_j)
            if code == _BOX:
                axis = (pl.abs() / scene.box_h[j]).argmax(-1, keepdim=True)
                nl = torch.zeros_like(pl).scatter_(-1, axis, pl.gather(-1, axis).sign())
            else:
                radial = pl[:, :2].norm(dim=-1)
                cap = pl[:, 2].abs() / scene.cyl_h[j] > radial / scene.cyl_r[j]
                side = torch.cat(
                    [
                        pl[:, :2] / radial.clamp(min=1e-12)[:, None],
                        torch.zeros_like(radial)[:, None],
                    ],
                    dim=-1,
                )
                top = torch.zeros_like(pl)
                top[:, 2] = pl[:, 2].sign()
                nl = torch.where(cap[:, None], top, side)
            nm = torch.einsum("nj,nkj->nk", nl, rot_j)
        n[m] = nm
        start += count
    n[ptype == _GROUND] = torch.tensor([0.0, 0.0, 1.0])
    bgm = ptype == _BACKGROUND
    n[bgm] = -p[bgm] / p[bgm].norm(dim=-1, keepdim=True)
    return n


# --------------------------------------------------------------------------- textures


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
            (:mod:`gdmvs.data.textures`), drawn from a separate stream of the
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
    scale_draw = _Draw(_generator(seed, 0))
    drawn_scale = math.exp(scale_draw.u(math.log(SCALE_RANGE[0]), math.log(SCALE_RANGE[1])))
    if scale is None:
        scale = drawn_scale
    elif not (math.isfinite(scale) and scale > 0):
        raise InputError("scale", "a finite positive float", repr(scale))
    if rig == "random":
        rig = "ring" if _Draw(_generator(seed, 4)).p(0.5) else "forward"

    # Draw a fixed number of cameras, so that fewer views give a prefix of the same scene.
    cams = _cameras(seed, rig, height, width, max(num_views, _MIN_CAMERAS))
    scene = _build_scene(seed, cams)
    if one_camera:
        cams = _Cameras(cams.K[:1].expand_as(cams.K).clone(), cams.R, cams.centres)
    cams_v = _Cameras(*(x[:num_views] for x in (cams.K, cams.R, cams.centres)))
    k64, rot64, centre64 = cams_v.K, cams_v.R, cams_v.centres

    # Rays with unit camera z, so that the hit parameter is the z-depth.
    v_px, u_px = torch.meshgrid(
        torch.arange(height, dtype=torch.float64),
        torch.arange(width, dtype=torch.float64),
        indexing="ij",
    )
    pix = torch.stack([u_px, v_px, torch.ones_like(u_px)], dim=-1).reshape(1, -1, 3)
    rays_cam = pix @ torch.linalg.inv(k64).transpose(1, 2)  # (V, S, 3)
    dirs = (rays_cam @ rot64).float()  # R^T applied to row vectors
    origins = centre64.float()

    t, idx = _cast(scene, origins, dirs.reshape(num_views, height, width, 3), cams_v)
    t, idx = t.reshape(num_views, -1), idx.reshape(num_views, -1)
    num_rays = t.numel()
    hit = (origins[:, None] + t[..., None] * dirs).reshape(num_rays, 3)
    flat_idx = idx.reshape(num_rays)
    flat_dirs = dirs.reshape(num_rays, 3)

    normals = _normals(scene, hit, flat_idx)
    normals = torch.where(((normals * flat_dirs).sum(-1, keepdim=True) > 0), -normals, normals)
    local = torch.einsum("nk,nkj->nj", hit - scene.tex_c[flat_idx], scene.tex_rot[flat_idx])

    look = _Draw(_generator(seed, 5))
    lattice = look.ut(0.0, 1.0, _NOISE_PERIOD, _NOISE_PERIOD, _NOISE_PERIOD).float()
    lattice = torch.cat([lattice, lattice[:1]], 0)
    lattice = torch.cat([lattice, lattice[:, :1]], 1)
    lattice = torch.cat([lattice, lattice[:, :, :1]], 2)
    # One pixel spans depth / f along the image plane, more on surfaces seen at a slant.
    slant = ((normals * flat_dirs).sum(-1).abs() / flat_dirs.norm(dim=-1)).clamp(min=0.2)
    footprint = (t / k64[:num_views, 0, 0, None].float()).reshape(num_rays) * (
        flat_dirs.norm(dim=-1) / slant
    )
    w = _pattern(scene, local, flat_idx, footprint, lattice)[:, None]
    albedo = scene.col0[flat_idx] + (scene.col1[flat_idx] - scene.col0[flat_idx]) * w
    if photo_textures:
        albedo = _photo_albedo(seed, scene, albedo, local, normals, footprint, flat_idx)
    lambert = (normals @ scene.light_dir).clamp(min=0.0)
    shade = scene.ambient + (1.0 - scene.ambient) * lambert
    shade = torch.where(scene.ptype[flat_idx] == _BACKGROUND, scene.bg_gain, shade)
    colour = albedo * shade[:, None] * scene.light_col

    # Per-view exposure (gain, slight white balance, offset) and optional faint noise.
    n_cam = max(num_views, _MIN_CAMERAS)
    gain = torch.exp(look.ut(-0.1, 0.1, n_cam, 1, 1)) * (1 + look.ut(-0.02, 0.02, n_cam, 1, 3))
    bias = look.ut(-0.02, 0.02, n_cam, 1, 1)
    img = colour.reshape(num_views, -1, 3) * gain[:num_views].float() + bias[:num_views].float()
    noise_std = look.u(0.001, 0.006) if look.p(0.5) else 0.0
    if noise_std > 0:
        noise = [torch.randn(img.shape[1:], generator=look.g) for _ in range(num_views)]
        img = img + noise_std * torch.stack(noise)
    images = img.clamp(0.0, 1.0).reshape(num_views, height, width, 3).permute(0, 3, 1, 2)

    poses = torch.eye(4, dtype=torch.float64).repeat(num_views, 1, 1)
    poses[:, :3, :3] = rot64
    poses[:, :3, 3] = -(rot64 @ centre64[..., None])[..., 0] * scale
    return SyntheticScene(
        images=images.contiguous(),
        depths=(t * scale).reshape(num_views, height, width).contiguous(),
        K=k64.float(),
        poses=poses.float(),
        scale=float(scale),
        rig=rig,
    )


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
    from gdmvs.data.textures import PHOTO_NAMES, photo_colour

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


@functools.lru_cache(maxsize=1)
def _augmenter() -> torch.nn.Module:
    """The kornia pipeline of :func:`photometric_augment`, built once (it keeps no state)."""
    import kornia.augmentation as KA

    return torch.nn.Sequential(
        KA.ColorJiggle(0.15, 0.15, 0.15, 0.02, p=0.8),
        KA.RandomGamma((0.85, 1.2), p=0.5),
        KA.RandomGaussianBlur((5, 5), (0.1, 1.2), p=0.3),
        KA.RandomGaussianNoise(std=0.015, p=0.4),
        KA.RandomJPEG(jpeg_quality=(40.0, 95.0), p=0.3),
    )


def photometric_augment(images: Tensor, seed: int) -> Tensor:
    """Per-view photometric changes a real camera makes, reproducible from ``seed``.

    Brightness, contrast, saturation and hue jitter, gamma, blur, noise and
    JPEG artefacts, drawn independently for every view with
    ``kornia.augmentation``; geometry (and so the depth) is untouched.

    Args:
        images: ``(V, 3, H, W)`` in [0, 1].
        seed: seeds the draws (the global RNG is left as it was).

    Returns:
        ``(V, 3, H, W)`` in [0, 1].
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        out: Tensor = _augmenter()(images)
    return out.clamp(0.0, 1.0).contiguous()


class SyntheticDataset(torch.utils.data.Dataset[dict[str, Tensor]]):
    """Map-style dataset of procedural scenes; item ``i`` renders seed ``seed_offset + i``.

    Scenes are rendered on the fly (a few tens of milliseconds at 128 x 160), so
    use DataLoader workers for throughput.

    Args:
        length: number of scenes.
        height: image height H.
        width: image width W.
        num_views: views per scene V.
        rig: as in :func:`render_scene` (ignored when ``rigs`` is given).
        seed_offset: seed of item 0; all seeds must stay below
            :data:`HELDOUT_FIRST_SEED`.
        rigs: draw each item's rig from these (stream 6 of its seed).
        photo_textures: as in :func:`render_scene`.
        augment: apply :func:`photometric_augment` to each item.

    Raises:
        InputError: if the seeds reach into the held-out range, or for bad sizes.

    Example:
        >>> ds = SyntheticDataset(4, height=16, width=20, num_views=2)
        >>> len(ds), tuple(ds[3]["depths"].shape)
        (4, (2, 16, 20))
    """

    def __init__(
        self,
        length: int,
        height: int = 128,
        width: int = 160,
        num_views: int = 5,
        rig: Rig = "random",
        seed_offset: int = 0,
        rigs: Sequence[str] | None = None,
        photo_textures: bool = False,
        augment: bool = False,
    ) -> None:
        _check_args(height, width, num_views, rig)
        for r in rigs or ():
            _check_args(height, width, num_views, r)
        if rigs is not None and len(rigs) == 0:
            raise InputError("rigs", f"at least one of {RIGS}", "an empty sequence")
        if length < 0 or seed_offset < 0 or seed_offset + length > HELDOUT_FIRST_SEED:
            raise InputError(
                "length, seed_offset",
                f"0 <= seed_offset and seed_offset + length <= {HELDOUT_FIRST_SEED}",
                f"length={length}, seed_offset={seed_offset}",
            )
        self.length, self.height, self.width = length, height, width
        self.num_views, self.rig, self.seed_offset = num_views, rig, seed_offset
        self.rigs = tuple(rigs) if rigs is not None else None
        self.photo_textures, self.augment = photo_textures, augment

    def __len__(self) -> int:
        return self.length

    def rig_of(self, seed: int) -> str:
        """The rig item ``seed`` is rendered with."""
        if self.rigs is None:
            return self.rig
        return self.rigs[_Draw(_generator(seed, 6)).i(0, len(self.rigs) - 1)]

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        """Render item ``i``: ``images`` (V, 3, H, W), ``depths`` (V, H, W), ``K``, ``poses``."""
        if not -self.length <= i < self.length:
            raise IndexError(f"index {i} out of range for {self.length} scenes")
        seed = self.seed_offset + (i % self.length)
        rig: Any = self.rig_of(seed)
        scene = render_scene(
            seed, self.height, self.width, self.num_views, rig, photo_textures=self.photo_textures
        )
        item = scene.to_dict()
        if self.augment:
            item["images"] = photometric_augment(item["images"], _splitmix64(seed) % 2**62)
        return item
