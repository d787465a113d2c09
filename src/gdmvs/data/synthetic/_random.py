"""Seeded randomness and rotations of the procedural scenes: local generators only."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor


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
