"""The scene description: primitives, materials and their layout around the cameras."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from torch import Tensor

from gdmvs.data.synthetic._common import (
    _BACKGROUND,
    _BOX,
    _CHECKER,
    _CYLINDER,
    _DISC,
    _FLAT,
    _GROUND,
    _NOISE,
    _SPHERE,
    _STRIPES,
)
from gdmvs.data.synthetic._random import _axis_rotation, _Draw, _generator
from gdmvs.data.synthetic.cameras import _Cameras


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


# Object kinds, drawn with these weights: sphere, box, thin slab, thin pole, thick
# cylinder, disc. Slabs and poles give the sharp depth edges every scene has.
_SPHERE_KIND, _BOX_KIND, _SLAB_KIND, _POLE_KIND, _CYLINDER_KIND, _DISC_KIND = range(6)
_KIND_WEIGHTS = (0.2, 0.2, 0.15, 0.2, 0.1, 0.15)


@dataclass
class _Object:
    """One placed object: its kind, centre and frame (float64), and its size parameters.

    ``size``: sphere ``(r,)``; box or slab ``(half sizes (3,),)``; pole or cylinder
    ``(r, half length)``; disc ``(normal (3,), r)``.
    """

    kind: int
    centre: Tensor
    rot: Tensor
    size: tuple[Any, ...]


_Shape = tuple[float, float, Tensor, tuple[Any, ...]]  # height z, bounding radius, frame, size


def _sphere_shape(d: _Draw) -> _Shape:
    r = d.u(0.1, 0.45)
    z = r + (d.u(0.0, 0.6) if d.p(0.35) else 0.0)  # on the ground or floating
    return z, r, torch.eye(3, dtype=torch.float64), (r,)


def _box_shape(d: _Draw) -> _Shape:
    h = d.ut(0.08, 0.4, 3)
    mode = d.choice((0.3, 0.4, 0.3))  # axis-aligned, yawed, fully rotated
    rot = [torch.eye(3, dtype=torch.float64), _yaw(d), d.rotation()][mode]  # draws both
    z = float(h[2]) if mode < 2 else d.u(0.2, 0.7)
    return z, float(h.norm()), rot, (h,)


def _slab_shape(d: _Draw) -> _Shape:
    h = d.ut(0.15, 0.5, 3)
    h[0] = d.u(0.004, 0.02)
    if d.p(0.6):  # upright board
        rot = _yaw(d) @ _axis_rotation(1, math.radians(d.u(-15.0, 15.0)))
        z = float(h[2]) * d.u(0.7, 1.3)
    else:  # table-top like, floating
        rot = _yaw(d) @ _axis_rotation(1, math.pi / 2 + math.radians(d.u(-20.0, 20.0)))
        z = d.u(0.2, 0.8)
    return z, float(h.norm()), rot, (h,)


def _tilted_cylinder(d: _Draw, r: float, hl: float, tilt: float) -> _Shape:
    rot = _yaw(d) @ _axis_rotation(0, tilt)
    return hl * math.cos(tilt) + r * math.sin(tilt), math.hypot(r, hl), rot, (r, hl)


def _pole_shape(d: _Draw) -> _Shape:
    r, hl = d.u(0.008, 0.04), d.u(0.3, 0.65)
    return _tilted_cylinder(d, r, hl, math.radians(d.u(0.0, 30.0)) if d.p(0.4) else 0.0)


def _cylinder_shape(d: _Draw) -> _Shape:
    r, hl = d.u(0.1, 0.35), d.u(0.1, 0.5)
    return _tilted_cylinder(d, r, hl, math.radians(d.u(0.0, 90.0)) if d.p(0.3) else 0.0)


def _disc_shape(d: _Draw) -> _Shape:
    r = d.u(0.15, 0.5)
    n = d.unit()
    return d.u(0.1, 0.9), r, torch.eye(3, dtype=torch.float64), (n, r)


_SHAPES = (_sphere_shape, _box_shape, _slab_shape, _pole_shape, _cylinder_shape, _disc_shape)


def _object_kinds(d: _Draw) -> list[int]:
    """6 to 13 object kinds, at least one slab or pole among them."""
    kinds = [d.choice(_KIND_WEIGHTS) for _ in range(d.i(6, 14))]
    if not any(k in (_SLAB_KIND, _POLE_KIND) for k in kinds):
        kinds[0] = _POLE_KIND if d.p(0.6) else _SLAB_KIND
    return kinds


def _place(d: _Draw, kind: int, cams: _Cameras, bg_radius: float) -> _Object | None:
    """An object of ``kind`` placed clear of every camera, in at most 6 tries (else ``None``)."""
    for _attempt in range(6):
        x, y = _anchor_xy(d, cams, bg_radius)
        z, bound, rot, size = _SHAPES[kind](d)
        c = torch.tensor([x, y, z], dtype=torch.float64)
        # Keep every camera outside the object and the object from filling a view.
        if float((cams.centres - c).norm(dim=-1).min()) >= 2 * bound + 0.2:
            return _Object(kind, c, rot, size)
    return None


def _materials(d: _Draw, n_objects: int) -> list[dict[str, Any]]:
    """Materials of the objects, the ground and the background, in that order."""
    mats = [_material(d, _OBJ_TEX, _OBJ_FREQ) for _ in range(n_objects)]
    ground_freq = {_NOISE: (1.0, 6.0), _STRIPES: (1.0, 5.0), _CHECKER: (1.0, 4.0)}
    mats.append(_material(d, (0.25, 0.45, 0.15, 0.15), ground_freq))
    mats.append(_material(d, (0.35, 0.65, 0.0, 0.0), {_NOISE: (0.3, 1.5)}))
    return mats


class _Lighting(NamedTuple):
    direction: Tensor  # (3,) float64, unit, towards the light
    colour: Tensor  # (3,) float64
    ambient: float
    bg_gain: float  # the unlit background's brightness


def _lighting(d: _Draw) -> _Lighting:
    """A light 25-80 degrees above the horizon, slightly tinted, and the ambient level."""
    light_el, light_az = math.radians(d.u(25.0, 80.0)), d.u(0.0, 2 * math.pi)
    direction = torch.tensor(
        [
            math.cos(light_el) * math.cos(light_az),
            math.cos(light_el) * math.sin(light_az),
            math.sin(light_el),
        ],
        dtype=torch.float64,
    )
    colour = 1.0 + d.ut(-0.05, 0.05, 3)
    return _Lighting(direction, colour, d.u(0.25, 0.5), d.u(0.6, 1.0))


def _stack(xs: Sequence[Tensor], *shape: int) -> Tensor:
    return torch.stack(list(xs)).float() if xs else torch.zeros(0, *shape)


def _scalars(xs: Sequence[float]) -> Tensor:
    return torch.tensor(list(xs), dtype=torch.float32)


def _build_scene(seed: int, cams: _Cameras) -> _Scene:
    """Objects, ground, background, materials and light; objects keep clear of all cameras."""
    d = _Draw(_generator(seed, 1))
    bg_radius = d.u(7.0, 12.0)
    placed = [_place(d, k, cams, bg_radius) for k in _object_kinds(d)]
    objects = [o for o in placed if o is not None]
    sph = [o for o in objects if o.kind == _SPHERE_KIND]
    box = [o for o in objects if o.kind in (_BOX_KIND, _SLAB_KIND)]
    cyl = [o for o in objects if o.kind in (_POLE_KIND, _CYLINDER_KIND)]
    disc = [o for o in objects if o.kind == _DISC_KIND]
    # Texture frames: spheres and discs get a random one, the rest their own.
    zero, eye = torch.zeros(3, dtype=torch.float64), torch.eye(3, dtype=torch.float64)
    frames = [(o.centre, d.rotation()) for o in sph]
    frames += [(o.centre, o.rot) for o in box + cyl]
    frames += [(o.centre, d.rotation()) for o in disc]
    frames += [(zero, _yaw(d)), (zero, eye)]
    ptype = [_SPHERE] * len(sph) + [_BOX] * len(box) + [_CYLINDER] * len(cyl)
    ptype += [_DISC] * len(disc) + [_GROUND, _BACKGROUND]
    mats = _materials(d, len(ptype) - 2)
    return _pack(sph, box, cyl, disc, bg_radius, ptype, frames, mats, _lighting(d))


def _pack(
    sph: list[_Object],
    box: list[_Object],
    cyl: list[_Object],
    disc: list[_Object],
    bg_radius: float,
    ptype: list[int],
    frames: list[tuple[Tensor, Tensor]],
    mats: list[dict[str, Any]],
    light: _Lighting,
) -> _Scene:
    """The drawn scene as :class:`_Scene`'s float32 tables."""

    def mat(key: str) -> Tensor:
        vals = [m[key] for m in mats]
        return torch.stack(vals).float() if isinstance(vals[0], Tensor) else _scalars(vals)

    return _Scene(
        sph_c=_stack([o.centre for o in sph], 3),
        sph_r=_scalars([o.size[0] for o in sph]),
        box_c=_stack([o.centre for o in box], 3),
        box_rot=_stack([o.rot for o in box], 3, 3),
        box_h=_stack([o.size[0] for o in box], 3),
        cyl_c=_stack([o.centre for o in cyl], 3),
        cyl_rot=_stack([o.rot for o in cyl], 3, 3),
        cyl_r=_scalars([o.size[0] for o in cyl]),
        cyl_h=_scalars([o.size[1] for o in cyl]),
        disc_c=_stack([o.centre for o in disc], 3),
        disc_n=_stack([o.size[0] for o in disc], 3),
        disc_r=_scalars([o.size[1] for o in disc]),
        bg_radius=bg_radius,
        ptype=torch.tensor(ptype, dtype=torch.int64),
        tex_c=_stack([c for c, _ in frames], 3),
        tex_rot=_stack([rot for _, rot in frames], 3, 3),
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
        light_dir=light.direction.float(),
        light_col=light.colour.float(),
        ambient=light.ambient,
        bg_gain=light.bg_gain,
    )
