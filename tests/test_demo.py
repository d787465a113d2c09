"""`gdmvs demo`: the README's first command, run for real on a small scene."""

from __future__ import annotations

import re

import numpy as np
from PIL import Image

from gdmvs.cli import main
from gdmvs.io import read_ply


def test_demo_writes_depth_picture_and_cloud(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--size", "64", "80", "--views", "3"]) == 0
    printed = capsys.readouterr().out
    m = re.search(r"AbsRel (\d+\.\d+)\s+delta<1\.05 (\d\.\d+)\s+time (\d+\.\d+) s", printed)
    assert m is not None, printed
    abs_rel, delta, seconds = (float(x) for x in m.groups())
    assert 0 < abs_rel < 1 and 0 <= delta <= 1 and seconds > 0
    depth = np.load(out / "depth.npy")
    assert depth.shape == (64, 80) and depth.dtype == np.float32
    assert np.isfinite(depth).all() and (depth > 0).all()
    with Image.open(out / "depth.png") as im:
        assert im.size[0] > 3 * im.size[1]  # four panels side by side
    cloud = read_ply(out / "points.ply")
    assert cloud["xyz"].shape == (64 * 80, 3) and cloud["rgb"].dtype == np.uint8
    assert not any(p.name.endswith(".tmp") for p in out.iterdir())
