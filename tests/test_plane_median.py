"""The plane median against a float64 brute force and exact planes."""

from __future__ import annotations

import math

import pytest
import torch

from gdmvs.errors import InputError
from gdmvs.plane_median import median_offsets, plane_median

K = torch.tensor([[40.0, 0.0, 9.5], [0.0, 42.0, 7.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def rays_of(H: int, W: int) -> torch.Tensor:
    """``(H, W, 3)`` K^-1 [u, v, 1], float64."""
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    return torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(K).T


def plane_inv(normal, offset, H: int, W: int) -> torch.Tensor:
    """Inverse z-depth of the plane ``n . X = offset`` along each pixel's ray."""
    n = torch.tensor(normal, dtype=torch.float64)
    return (rays_of(H, W) @ n) / offset


def brute_force(inv, normals, image, radius, step, sigma, votes=None):
    """Per-pixel loops in float64: ray-plane intersection and a sorted weighted median."""
    H, W = inv.shape
    rays = rays_of(H, W)
    out = torch.empty_like(inv)
    for y in range(H):
        for x in range(W):
            vals, wts = [], []
            for a in range(-radius, radius + 1):
                for b in range(-radius, radius + 1):
                    if (a + b) % 2:
                        continue
                    yy, xx = y + a * step, x + b * step
                    if not (0 <= yy < H and 0 <= xx < W):
                        continue
                    n = normals[yy, xx]
                    X = rays[yy, xx] / inv[yy, xx]  # the neighbour's point
                    t = (n @ X) / (n @ rays[y, x])  # its plane along this pixel's ray
                    cont = 1 / t
                    ok = 0.5 * inv[yy, xx] < cont < 2 * inv[yy, xx]
                    vals.append(float(cont) if ok else float(inv[yy, xx]))
                    d2 = float(((image[:, yy, xx] - image[:, y, x]) ** 2).sum())
                    vote = 1.0 if votes is None else float(votes[yy, xx])
                    wts.append(math.exp(-d2 / (2 * sigma**2)) * vote)
            pairs = sorted(zip(vals, wts, strict=True))
            total, acc = sum(wts), 0.0
            out[y, x] = inv[y, x]  # no votes: the pixel keeps its own
            for v, w in pairs if total > 0 else ():
                acc += w
                if acc >= 0.5 * total:
                    out[y, x] = v
                    break
    return out


def random_planes(H: int, W: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    inv = 0.3 + torch.rand(H, W, generator=g, dtype=torch.float64)
    n = torch.randn(H, W, 3, generator=g, dtype=torch.float64) * 0.3
    n[..., 2] = -1.0
    n = n / n.norm(dim=-1, keepdim=True)
    image = torch.rand(3, H, W, generator=g, dtype=torch.float64)
    return inv, n, image


def test_offsets_are_a_checkerboard_with_the_centre():
    off = median_offsets(3, 2)
    assert off.shape == (25, 2)
    assert [0, 0] in off.tolist()
    assert bool(((off // 2).sum(1) % 2 == 0).all())
    assert int(off.abs().max()) == 6


@pytest.mark.parametrize(("radius", "step", "sigma"), [(1, 1, 0.3), (2, 2, 0.5), (3, 1, 0.2)])
def test_matches_a_float64_brute_force(radius, step, sigma):
    inv, n, image = random_planes(9, 11, seed=radius)
    got, _ = plane_median(inv, n, K, image, radius, step, sigma)
    want = brute_force(inv, n, image, radius, step, sigma)
    torch.testing.assert_close(got, want, rtol=1e-9, atol=0)


def test_vote_weights_match_the_brute_force_and_a_voteless_pixel_keeps_its_plane():
    inv, n, image = random_planes(9, 11, seed=7)
    votes = torch.rand(9, 11, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    votes[4, 5] = 0.0  # the centre of a window with votes left
    votes[:3, :3] = 0.0  # a corner whose 1 x 1-step windows have none at all
    got, _ = plane_median(inv, n, K, image, 1, 1, 0.3, vote_weight=votes)
    want = brute_force(inv, n, image, 1, 1, 0.3, votes)
    torch.testing.assert_close(got, want, rtol=1e-9, atol=0)
    assert float(got[0, 0]) == float(inv[0, 0])  # no vote reaches it: kept
    plain, _ = plane_median(inv, n, K, image, 1, 1, 0.3)
    assert not torch.equal(got, plain)  # the votes change the result
    ones, _ = plane_median(inv, n, K, image, 1, 1, 0.3, vote_weight=torch.ones_like(inv))
    assert torch.equal(ones, plain)


def test_a_slanted_plane_is_left_as_it_is_and_outliers_on_it_are_voted_out():
    H, W = 20, 24
    normal = (0.4, -0.3, -1.0)
    inv = plane_inv(normal, -2.0, H, W)
    n = torch.tensor(normal, dtype=torch.float64)
    n = (n / n.norm()).expand(H, W, 3).clone()
    image = torch.rand(3, H, W, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    out, out_n = plane_median(inv, n, K, image)
    torch.testing.assert_close(out, inv, rtol=1e-12, atol=0)  # any weights: exact on a plane
    torch.testing.assert_close(out_n, n)
    noisy = inv.clone()
    noisy[::3, ::4] *= 1.5  # 1 pixel in 12 off by half
    fixed, _ = plane_median(noisy, n, K, torch.full((3, H, W), 0.5, dtype=torch.float64))
    torch.testing.assert_close(fixed, inv, rtol=1e-12, atol=0)


def test_a_colour_edge_keeps_a_depth_edge():
    H, W = 16, 20
    inv = torch.full((H, W), 0.25, dtype=torch.float64)
    inv[5:11, 6:14] = 0.5  # a box in front; a plain median would round its corners
    image = torch.full((3, H, W), 0.8, dtype=torch.float64)
    image[:, 5:11, 6:14] = 0.2
    n = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).expand(H, W, 3)
    out, _ = plane_median(inv, n, K, image)
    assert torch.equal(out, inv)
    blind, _ = plane_median(inv, n, K, torch.full_like(image, 0.5))  # no edge to follow
    assert not torch.equal(blind, inv)


def test_scale_equivariant_chunk_free_and_unchanged_inputs():
    inv, n, image = random_planes(14, 17, seed=5)
    inv, n, image = inv.float(), n.float(), image.float()
    before = inv.clone()
    out, out_n = plane_median(inv, n, K.float(), image)
    assert torch.equal(inv, before)
    scaled, scaled_n = plane_median(inv * 3.0, n, K.float(), image)
    torch.testing.assert_close(scaled, out * 3.0, rtol=1e-6, atol=0)
    assert torch.equal(scaled_n, out_n)
    small, small_n = plane_median(inv, n, K.float(), image, chunk=1)  # a row at a time
    assert torch.equal(small, out) and torch.equal(small_n, out_n)


def test_invalid_pixels_are_kept_and_have_no_say():
    H, W = 12, 14
    inv = torch.full((H, W), 0.5, dtype=torch.float64)
    n = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).expand(H, W, 3).clone()
    image = torch.full((3, H, W), 0.5, dtype=torch.float64)
    inv[2:9, 3:10] = -1.0  # 49 invalid pixels: most of any window around them
    inv[0, 0] = math.nan
    out, _ = plane_median(inv, n, K, image)
    bad = ~(inv >= 0)
    assert torch.equal(out[bad].isnan(), inv[bad].isnan())
    assert torch.equal(out[bad & ~inv.isnan()], inv[bad & ~inv.isnan()])
    torch.testing.assert_close(out[~bad], inv[~bad])  # no vote from -1 or NaN


def test_bad_inputs_name_the_argument():
    inv, n, image = random_planes(6, 7, seed=1)
    with pytest.raises(InputError, match="inv_depth"):
        plane_median(inv[None], n, K, image)
    with pytest.raises(InputError, match="normals"):
        plane_median(inv, n[:, :, :2], K, image)
    with pytest.raises(InputError, match="K"):
        plane_median(inv, n, K[:2], image)
    with pytest.raises(InputError, match="image"):
        plane_median(inv, n, K, image[:, :-1])
    with pytest.raises(InputError, match="radius"):
        plane_median(inv, n, K, image, radius=0)
    with pytest.raises(InputError, match="step"):
        plane_median(inv, n, K, image, step=True)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="sigma"):
        plane_median(inv, n, K, image, sigma=0.0)
    with pytest.raises(InputError, match="vote_weight"):
        plane_median(inv, n, K, image, vote_weight=-torch.ones_like(inv))
    with pytest.raises(InputError, match="vote_weight"):
        plane_median(inv, n, K, image, vote_weight=torch.ones(6, 6))
