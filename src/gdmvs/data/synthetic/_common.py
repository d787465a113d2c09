"""Constants shared by the procedural scene modules (see :mod:`gdmvs.data.synthetic`)."""

from __future__ import annotations

from typing import Literal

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
