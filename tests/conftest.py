"""Test-wide settings.

Tests run on small tensors, where a second intra-op thread costs more than it
gives (up to 25x slower on a busy 2-core machine). One thread per test
process; `pytest -n 2` (pytest-xdist) uses both cores instead.
"""

import os
import shutil

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch

torch.set_num_threads(1)


import pytest  # noqa: E402

from _tiny import TINY  # noqa: E402
from gdmvs import GDPoseMVS  # noqa: E402


@pytest.fixture(scope="module")
def tiny_eval_net() -> GDPoseMVS:
    """The tiny test network, seeded and in eval mode (one per test module)."""
    torch.manual_seed(0)
    return GDPoseMVS(TINY).eval()


@pytest.fixture
def colmap() -> str:
    """Path of the ``colmap`` program: skip without it, fail on CI.

    On CI (``CI=true``, or ``GDMVS_REQUIRE_COLMAP=1``, which ``.ci/run`` sets
    after installing COLMAP) a missing program fails these tests instead.
    """
    path = shutil.which("colmap")
    if path is None:
        if os.environ.get("GDMVS_REQUIRE_COLMAP") == "1" or os.environ.get("CI") == "true":
            pytest.fail("on CI (CI=true or GDMVS_REQUIRE_COLMAP=1) but colmap is not on PATH")
        pytest.skip("the colmap program is not installed")
    return path
