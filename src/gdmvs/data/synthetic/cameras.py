"""Camera rigs of the procedural scenes: ring, forward and stereo."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from gdmvs.data.synthetic._random import _axis_rotation, _Draw, _generator, _small_rotation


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
    rigs = {"ring": _ring_rig, "stereo": _stereo_rig}
    rots, centres = rigs.get(rig, _forward_rig)(d, target, num_views)
    K = _intrinsics(d, rig == "stereo", height, width, num_views)
    return _Cameras(K, torch.stack(rots), torch.stack(centres))


_Rig = tuple[list[Tensor], list[Tensor]]  # world-to-camera rotations (3, 3), centres (3,)


def _ring_rig(d: _Draw, target: Tensor, num_views: int) -> _Rig:
    """Views on a ring around ``target``, each looking near it."""
    rots: list[Tensor] = []
    centres: list[Tensor] = []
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
    return rots, centres


def _forward_frame(d: _Draw, target: Tensor) -> tuple[float, Tensor, Tensor]:
    """The reference camera of the forward-facing rigs: ``(distance, centre, rotation)``."""
    dist0, el0 = d.u(2.8, 4.5), math.radians(d.u(4.0, 25.0))
    c0 = target + dist0 * _direction(d.u(0.0, 2 * math.pi), el0)
    yaw, pitch = math.radians(d.u(-12.0, 12.0)), math.radians(d.u(-5.0, 5.0))
    r0 = _axis_rotation(0, pitch) @ _axis_rotation(1, yaw) @ _look_at(c0, target)
    return dist0, c0, r0


def _stereo_rig(d: _Draw, target: Tensor, num_views: int) -> _Rig:
    """Rectified: one rotation, centres on the camera's x axis (ref, +b, -b, +2b, ...).

    Disparities reach about a quarter of the image width.
    """
    dist0, c0, r0 = _forward_frame(d, target)
    base = dist0 * math.exp(d.u(math.log(0.02), math.log(0.15)))
    centres = []
    for v in range(num_views):
        k = (v + 1) // 2 * (1 if v % 2 else -1)
        centres.append(c0 + r0.T @ torch.tensor([base * k, 0.0, 0.0], dtype=torch.float64))
    return [r0] * num_views, centres


def _forward_rig(d: _Draw, target: Tensor, num_views: int) -> _Rig:
    """Sources offset from a forward-facing reference (mostly sideways), slightly turned."""
    dist0, c0, r0 = _forward_frame(d, target)
    base = dist0 * d.u(0.03, 0.2)
    rots, centres = [r0], [c0.clone()]
    for _ in range(1, num_views):
        off = base * torch.stack([d.ut(-1.0, 1.0), d.ut(-0.5, 0.5), d.ut(-0.7, 0.7)])
        c = c0 + r0.T @ off
        c[2] = max(float(c[2]), 0.15)  # stay above the ground
        rots.append(_small_rotation(d, 3.0) @ r0)
        centres.append(c)
    return rots, centres


def _intrinsics(d: _Draw, rectified: bool, height: int, width: int, num_views: int) -> Tensor:
    """``(V, 3, 3)`` float64: one field of view, focal lengths varying by up to 10% or not.

    ``rectified`` (the stereo rig): shared focal lengths and principal row; ``cx`` may differ.
    """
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
        if rectified:
            fx, fy = f0, f0
            cy = cy0 = cy if v == 0 else cy0
        ks.append(
            torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)
        )
    return torch.stack(ks)
