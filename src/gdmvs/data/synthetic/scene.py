"""The scene description: primitives, materials and their layout around the cameras."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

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
