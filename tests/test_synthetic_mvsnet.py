"""A procedural scene written in the MVSNet layout reads back exactly through the datasets."""

from __future__ import annotations

import numpy as np
import torch

from gdmvs.data.datasets import MVSDataset
from gdmvs.data.synthetic import render_scene
from gdmvs.io import write_mvsnet_scene


def test_synthetic_scene_round_trips_through_the_mvsnet_layout(tmp_path):
    s = render_scene(7, 48, 64, num_views=4)
    images = (s.images.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
    pairs = [[v for v in range(4) if v != r] for r in range(4)]
    write_mvsnet_scene(
        tmp_path / "scan1", images, s.K.numpy(), s.poses.numpy(), s.depths.numpy(), pairs
    )
    ds = MVSDataset(tmp_path, num_views=4)
    assert len(ds) == 4
    item = ds[0]
    assert torch.equal(
        (item["images"] * 255).round().to(torch.uint8), torch.from_numpy(images).permute(0, 3, 1, 2)
    )
    assert torch.allclose(item["K"], s.K, atol=1e-5)
    assert torch.allclose(item["poses"], s.poses, atol=1e-6)
    assert torch.allclose(item["depths"], s.depths, rtol=1e-6)
    # Halving the size rescales K under the pixel-centre convention and keeps depth consistent.
    half = MVSDataset(tmp_path, num_views=4, image_size=(24, 32))[0]
    assert half["images"].shape == (4, 3, 24, 32)
    K = s.K[0].double()
    want = torch.tensor([[0.5, 0, -0.25], [0, 0.5, -0.25], [0, 0, 1]], dtype=torch.float64) @ K
    assert torch.allclose(half["K"][0].double(), want, atol=1e-4)
