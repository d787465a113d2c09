"""Tests of the procedural scene generator: determinism, conventions, exact depth."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from functools import cache

import pytest
import torch
import torch.nn.functional as F

from gdmvs.data.synthetic import (
    HELDOUT_FIRST_SEED,
    SCALE_RANGE,
    SyntheticDataset,
    SyntheticScene,
    _common,
    cameras,
    heldout_scenes,
    raycast,
    render_batch,
    render_scene,
)
from gdmvs.data.synthetic import scene as scene_mod
from gdmvs.errors import InputError

H, W = 48, 64
SEEDS = (0, 1, 2, 3, 4, 5)


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    """Rendering is many small ops; on a busy machine intra-op threads only add contention."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@cache
def scene(seed: int, rig: str = "random", views: int = 4) -> SyntheticScene:
    return render_scene(seed, H, W, views, rig)  # type: ignore[arg-type]


def reproject(s: SyntheticScene, src: int, shift_px: float = 0.0):
    """Map every reference pixel into view ``src`` in float64.

    Returns the source pixel coordinates (H*W, 2) and the point's z in the source (H*W,).
    """
    K, P, D = s.K.double(), s.poses.double(), s.depths.double()
    h, w = D.shape[1:]
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij"
    )
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(-1, 3)
    cam_ref = (pix @ torch.linalg.inv(K[0]).T) * D[0].reshape(-1, 1)
    world = (cam_ref - P[0, :3, 3]) @ P[0, :3, :3]  # R^T (x - t)
    cam_src = world @ P[src, :3, :3].T + P[src, :3, 3]
    z = cam_src[:, 2]
    uv = (cam_src / z[:, None]) @ K[src].T
    return uv[:, :2] + shift_px, z


def bilinear(img: torch.Tensor, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample img (C, H, W) at uv (N, 2), pixel-centre coordinates.

    Returns the values (N, C) and the 2x2 corner values (N, 4, C). Points whose 2x2
    neighbourhood leaves the image are clamped; mask them separately.
    """
    c, h, w = img.shape
    x0 = uv[:, 0].floor().clamp(0, w - 2).long()
    y0 = uv[:, 1].floor().clamp(0, h - 2).long()
    ax = (uv[:, 0] - x0).clamp(0, 1)[:, None]
    ay = (uv[:, 1] - y0).clamp(0, 1)[:, None]
    flat = img.reshape(c, -1).T
    corners = torch.stack(
        [
            flat[y0 * w + x0],
            flat[y0 * w + x0 + 1],
            flat[(y0 + 1) * w + x0],
            flat[(y0 + 1) * w + x0 + 1],
        ],
        dim=1,
    )
    top = corners[:, 0] * (1 - ax) + corners[:, 1] * ax
    bottom = corners[:, 2] * (1 - ax) + corners[:, 3] * ax
    return top * (1 - ay) + bottom * ay, corners


def consistency(s: SyntheticScene, src: int, shift_px: float = 0.0) -> dict[str, torch.Tensor]:
    """Masks and relative depth errors for reference pixels seen from view ``src``.

    Inverse depth is linear in pixel coordinates on planes, so its bilinear
    interpolation is exact on planar surfaces and nearly so on smooth curved ones;
    a 2x2 neighbourhood spanning a depth edge or a crease is excluded.
    """
    h, w = s.depths.shape[1:]
    uv, z = reproject(s, src, shift_px)
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    inv_src = 1.0 / s.depths[src].double()[None]
    inv_at, corners = bilinear(inv_src, uv)
    corners = corners[:, :, 0]
    # Away from depth edges and creases: the 2x2 inverse depths vary little and lie on a plane.
    cross = (corners[:, 0] + corners[:, 3] - corners[:, 1] - corners[:, 2]).abs()
    planar = cross < 1e-4 * corners.mean(1)
    smooth = inside & planar & (corners.amax(1) / corners.amin(1) < 1.05)
    ratio = inv_at[:, 0] * z  # z_transformed / depth_src
    rel = (ratio - 1).abs()
    return {
        "uv": uv,
        "inside": inside,
        "smooth": smooth,
        "rel": rel,
        "visible": smooth & (rel < 1e-2),
        "occluded": smooth & (ratio > 1.05),
    }


# --------------------------------------------------------------------------- determinism


def test_same_seed_same_scene_and_different_seeds_differ() -> None:
    a, b = render_scene(11, 24, 32, 3), render_scene(11, 24, 32, 3)
    for key in ("images", "depths", "K", "poses"):
        assert torch.equal(getattr(a, key), getattr(b, key)), key
    assert a.scale == b.scale and a.rig == b.rig
    c = render_scene(12, 24, 32, 3)
    assert not torch.allclose(a.depths / a.scale, c.depths / c.scale)
    assert not torch.allclose(a.images, c.images)


def test_fixing_the_rig_or_scale_keeps_the_rest_of_the_scene() -> None:
    for seed in range(4):
        drawn = render_scene(seed, 16, 20, 2)
        fixed = render_scene(seed, 16, 20, 2, rig=drawn.rig, scale=drawn.scale)  # type: ignore[arg-type]
        assert torch.equal(drawn.images, fixed.images)
        assert torch.equal(drawn.depths, fixed.depths)
        assert torch.equal(drawn.poses, fixed.poses)


def test_does_not_touch_global_rng() -> None:
    torch.manual_seed(0)
    expected = torch.rand(3)
    torch.manual_seed(0)
    render_scene(5, 16, 20, 2)
    assert torch.equal(torch.rand(3), expected)


def test_fewer_views_give_a_prefix_of_the_same_scene() -> None:
    a, b = render_scene(8, 24, 32, 2), render_scene(8, 24, 32, 4)
    assert torch.equal(a.depths, b.depths[:2])
    assert torch.equal(a.images, b.images[:2])
    assert torch.equal(a.poses, b.poses[:2])


# --------------------------------------------------------------------------- shapes and ranges


@pytest.mark.parametrize("rig", ["ring", "forward"])
def test_shapes_dtypes_ranges(rig: str) -> None:
    for seed in SEEDS[:3]:
        s = scene(seed, rig)
        assert s.rig == rig
        assert s.images.shape == (4, 3, H, W) and s.images.dtype == torch.float32
        assert s.depths.shape == (4, H, W) and s.depths.dtype == torch.float32
        assert s.K.shape == (4, 3, 3) and s.K.dtype == torch.float32
        assert s.poses.shape == (4, 4, 4) and s.poses.dtype == torch.float32
        assert float(s.images.min()) >= 0.0 and float(s.images.max()) <= 1.0
        assert bool(torch.isfinite(s.depths).all()) and float(s.depths.min()) > 0.0
        assert SCALE_RANGE[0] <= s.scale <= SCALE_RANGE[1]
        K = s.K.double()
        assert torch.equal(K[:, 2], torch.tensor([[0.0, 0.0, 1.0]] * 4, dtype=torch.float64))
        assert bool((K[:, 0, 1] == 0).all()) and bool((K[:, 1, 0] == 0).all())
        hfov = 2 * torch.atan(W / 2 / K[:, 0, 0]) * 180 / math.pi
        assert bool((hfov > 35).all()) and bool((hfov < 80).all())
        assert bool(((K[:, 0, 2] - (W - 1) / 2).abs() < 0.05 * W).all())
        assert bool(((K[:, 1, 2] - (H - 1) / 2).abs() < 0.05 * H).all())
        assert torch.equal(s.poses[:, 3], torch.tensor([[0.0, 0.0, 0.0, 1.0]] * 4))


def test_random_rig_draws_both_kinds() -> None:
    rigs = {render_scene(seed, 8, 8, 1).rig for seed in range(12)}
    assert rigs == {"ring", "forward"}


# --------------------------------------------------------------------------- cameras


@pytest.mark.parametrize("rig", ["ring", "forward"])
def test_cameras_are_valid_rotations_looking_at_the_scene(rig: str) -> None:
    for seed in SEEDS:
        s = scene(seed, rig)
        R = s.poses[:, :3, :3].double()
        eye = torch.eye(3, dtype=torch.float64).expand(4, 3, 3)
        torch.testing.assert_close(R @ R.transpose(1, 2), eye, atol=1e-6, rtol=0)
        torch.testing.assert_close(torch.linalg.det(R), torch.ones(4, dtype=torch.float64))
        centres = -(R.transpose(1, 2) @ s.poses[:, :3, 3:].double())[..., 0] / s.scale
        # Distinct camera centres (a real baseline) and all above the ground z = 0.
        assert float(torch.cdist(centres, centres).add(torch.eye(4) * 1e9).min()) > 1e-3
        assert bool((centres[:, 2] > 0).all())
        # The scene sits around the world origin: in front of every camera, near the image.
        origin_cam = s.poses[:, :3, 3].double()
        assert bool((origin_cam[:, 2] > 0).all())
        uv = (origin_cam / origin_cam[:, 2:]) @ s.K.double().transpose(1, 2)
        assert bool((uv[:, 0].abs() < 2 * W).all()) and bool((uv[:, 1].abs() < 2 * H).all())


def test_rigs_differ_in_kind() -> None:
    """Ring cameras sit on an arc around the scene; forward ones share a viewing direction."""
    spread = {}
    for rig in ("ring", "forward"):
        angles = []
        for seed in SEEDS:
            fwd = scene(seed, rig).poses[:, 2, :3].double()  # optical axes in world
            angles.append(torch.rad2deg(torch.acos((fwd[1:] @ fwd[0]).clamp(-1, 1))).max())
        spread[rig] = torch.stack(angles)
    assert float(spread["forward"].max()) < 12.0
    assert float(spread["ring"].median()) > float(spread["forward"].median())


# --------------------------------------------------------------------------- exact depth


@pytest.mark.parametrize("rig", ["ring", "forward"])
def test_depth_is_exact_and_multiview_consistent(rig: str) -> None:
    for seed in SEEDS[:4]:
        s = scene(seed, rig)
        for src in (1, 2, 3):
            c = consistency(s, src)
            visible = c["visible"]
            assert float(visible.double().mean()) > 0.1, (seed, src)
            tight = (c["rel"][visible] < 1e-3).double().mean()
            assert float(tight) > 0.98, (seed, src, float(tight))


def test_depth_matches_a_float64_brute_force_ray_cast() -> None:
    """Rays rebuilt from the returned K and poses, cast at every object in float64.

    An independent check of the conventions (pixel centres, world-to-camera,
    z-depth, scale) and of the per-object culling and float32 arithmetic.
    """
    for seed, rig in ((0, "ring"), (1, "forward"), (2, "ring"), (3, "forward")):
        s = scene(seed, rig)
        cams = cameras._cameras(seed, rig, H, W, max(4, _common._MIN_CAMERAS))
        geometry = scene_mod._build_scene(seed, cams)
        as64 = {
            f.name: getattr(geometry, f.name).double()
            for f in dataclasses.fields(geometry)
            if isinstance(getattr(geometry, f.name), torch.Tensor)
            and getattr(geometry, f.name).is_floating_point()
        }
        geometry64 = dataclasses.replace(geometry, **as64)
        K, R, t = s.K.double(), s.poses[:, :3, :3].double(), s.poses[:, :3, 3].double()
        v, u = torch.meshgrid(
            torch.arange(H, dtype=torch.float64),
            torch.arange(W, dtype=torch.float64),
            indexing="ij",
        )
        pix = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(1, -1, 3)
        dirs = (pix @ torch.linalg.inv(K).transpose(1, 2)) @ R  # R^T K^-1 [u, v, 1]
        origins = -(R.transpose(1, 2) @ t[..., None])[..., 0] / s.scale
        depth, _ = raycast._cast_brute(geometry64, origins, dirs)
        rel = (s.depths.double().reshape(4, -1) / (depth * s.scale) - 1).abs()
        assert float((rel < 1e-5).double().mean()) > 0.999, (seed, rig)


def test_consistency_check_detects_a_half_pixel_convention_error() -> None:
    """A pixel-corner convention (0.5 px shift) must fail the exactness check."""
    for seed in SEEDS[:3]:
        for rig in ("ring", "forward"):
            s = scene(seed, rig)
            good, bad = (consistency(s, 1, shift) for shift in (0.0, 0.5))
            assert float((good["rel"][good["smooth"]] < 1e-3).double().mean()) > 0.9
            assert float((bad["rel"][bad["smooth"]] < 1e-3).double().mean()) < 0.4


def test_colour_of_mutually_visible_points_agrees() -> None:
    """Lambertian: a point has one colour in all views, up to each view's exposure."""
    for seed in SEEDS[:4]:
        s = scene(seed)
        ref = s.images[0].double().reshape(3, -1).T
        for src in (1, 2):
            c = consistency(s, src)
            tight = c["visible"] & (c["rel"] < 1e-3)
            col_src, _ = bilinear(s.images[src].double(), c["uv"])
            a, b = ref[tight], col_src[tight]
            assert float((a - b).abs().median()) < 0.12, (seed, src)
            for ch in range(3):  # fit the exposure change b = gain * a + bias per channel
                design = torch.stack([a[:, ch], torch.ones_like(a[:, ch])], dim=1)
                gain, bias = torch.linalg.lstsq(design, b[:, ch : ch + 1]).solution[:, 0]
                residual = (design @ torch.stack([gain, bias]) - b[:, ch]).abs()
                assert 0.7 < float(gain) < 1.4, (seed, src, ch, float(gain))
                assert float(residual.median()) < 0.02, (seed, src, ch)


def test_occlusions_and_partial_overlap_occur() -> None:
    occluded, outside = [], []
    for seed in SEEDS:
        s = scene(seed)
        for src in (1, 2, 3):
            c = consistency(s, src)
            occluded.append(float(c["occluded"].double().mean()))
            outside.append(float((~c["inside"]).double().mean()))
    occluded_t, outside_t = torch.tensor(occluded), torch.tensor(outside)
    assert float((occluded_t > 0.002).double().mean()) > 0.5
    assert float((outside_t > 0.05).double().mean()) > 0.5
    assert float(outside_t.max()) > 0.2


# --------------------------------------------------------------------------- scale


def test_depth_and_translation_scale_linearly_images_do_not() -> None:
    a = render_scene(21, 24, 32, 3, scale=0.5)
    b = render_scene(21, 24, 32, 3, scale=1.0)
    c = render_scene(21, 24, 32, 3, scale=37.0)
    torch.testing.assert_close(b.depths * 2 * a.scale, a.depths * 2 * b.scale)
    torch.testing.assert_close(c.depths, 37.0 * b.depths, rtol=1e-6, atol=0)
    torch.testing.assert_close(c.poses[:, :3, 3], 37.0 * b.poses[:, :3, 3], rtol=1e-6, atol=1e-6)
    assert torch.equal(a.poses[:, :3, :3], c.poses[:, :3, :3])
    assert torch.equal(a.images, c.images) and torch.equal(a.K, c.K)
    drawn = render_scene(21, 24, 32, 3)
    again = render_scene(21, 24, 32, 3, scale=drawn.scale)
    torch.testing.assert_close(again.depths, drawn.depths)


def test_drawn_scales_span_orders_of_magnitude() -> None:
    scales = torch.tensor([render_scene(seed, 2, 2, 1).scale for seed in range(24)])
    assert float(scales.min()) >= SCALE_RANGE[0] and float(scales.max()) <= SCALE_RANGE[1]
    assert float(scales.max() / scales.min()) > 100.0
    # Depths follow the scale: the median depth in scene units stays O(1).
    meds = torch.tensor([float(scene(seed).depths.median()) / scene(seed).scale for seed in SEEDS])
    assert bool((meds > 0.3).all()) and bool((meds < 20).all())


# --------------------------------------------------------------------------- texture


def local_std(img: torch.Tensor, k: int = 5) -> torch.Tensor:
    gray = img.mean(0, keepdim=True)[None]
    mean = F.avg_pool2d(gray, k, stride=k)
    sq = F.avg_pool2d(gray * gray, k, stride=k)
    return (sq - mean * mean).clamp(min=0).sqrt().flatten()


def test_textureless_and_textured_regions_exist() -> None:
    low, high, edges = [], [], []
    for seed in SEEDS:
        s = scene(seed)
        std = local_std(s.images[0].double())
        low.append(float((std < 0.01).double().mean()))
        high.append(float((std > 0.05).double().mean()))
        inv = 1.0 / s.depths[0].double()
        jump = torch.maximum(
            (inv[:, 1:] / inv[:, :-1]).abs().amax(), (inv[1:] / inv[:-1]).abs().amax()
        )
        edges.append(float(jump))
    assert sum(x > 0.05 for x in low) >= 3, low  # texture-poor patches are common
    assert all(x > 0.05 for x in high), high  # and every scene has texture
    assert all(x > 1.3 for x in edges), edges  # sharp depth edges everywhere


# --------------------------------------------------------------- batch, dataset, heldout


def test_render_batch_stacks_scenes() -> None:
    b = render_batch([3, 4], 16, 20, 2, rig="ring")
    assert b["images"].shape == (2, 2, 3, 16, 20) and b["depths"].shape == (2, 2, 16, 20)
    assert b["K"].shape == (2, 2, 3, 3) and b["poses"].shape == (2, 2, 4, 4)
    assert torch.equal(b["depths"][1], render_scene(4, 16, 20, 2, rig="ring").depths)
    with pytest.raises(InputError):
        render_batch([], 16, 20)


def test_dataset_items_are_seeded_scenes_and_collate() -> None:
    ds = SyntheticDataset(3, 16, 20, 2, seed_offset=40)
    assert len(ds) == 3
    item = ds[1]
    assert set(item) == {"images", "depths", "K", "poses"}
    assert torch.equal(item["images"], render_scene(41, 16, 20, 2).images)
    assert torch.equal(ds[-1]["depths"], ds[2]["depths"])
    with pytest.raises(IndexError):
        ds[3]
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=3)))
    assert batch["images"].shape == (3, 2, 3, 16, 20)
    with pytest.raises(InputError):
        SyntheticDataset(10, seed_offset=HELDOUT_FIRST_SEED - 5)


def test_heldout_scenes_use_their_own_seeds() -> None:
    held = heldout_scenes(2, 16, 20, 2)
    assert len(held) == 2
    assert torch.equal(held[1].depths, render_scene(HELDOUT_FIRST_SEED + 1, 16, 20, 2).depths)
    with pytest.raises(InputError):
        heldout_scenes(1, 16, 20, 2, first_seed=HELDOUT_FIRST_SEED - 1)


@pytest.mark.parametrize(
    "kwargs",
    [{"height": 1}, {"num_views": 0}, {"rig": "orbit"}, {"scale": 0.0}, {"scale": float("nan")}],
)
def test_bad_arguments_raise_input_error(kwargs: dict) -> None:
    args = {"height": 8, "width": 8, "num_views": 1, **kwargs}
    with pytest.raises(InputError):
        render_scene(0, **args)


# ---------------------------------------------------------------- issue 9: data like the world


def test_stereo_rig_is_rectified_with_sideways_baselines() -> None:
    for seed in SEEDS[:3]:
        s = scene(seed, "stereo")
        assert s.rig == "stereo"
        R = s.poses[:, :3, :3].double()
        assert torch.allclose(R, R[:1].expand_as(R), atol=1e-6)
        centres = -(R.transpose(1, 2) @ s.poses[:, :3, 3:].double())[..., 0]
        offsets = (centres[1:] - centres[:1]) @ R[0].T  # in the reference camera's axes
        assert (offsets[:, 1:].abs() < 1e-5 * offsets[:, :1].abs()).all()
        assert (offsets[:, 0] > 0).any() and (offsets[:, 0] < 0).any()
        K = s.K.double()
        assert torch.allclose(K[:, 1, 1], K[0, 1, 1]) and torch.allclose(K[:, 1, 2], K[0, 1, 2])
        assert torch.allclose(K[:, 0, 0], K[0, 0, 0])
        # A visible point keeps its row in every view (rectified).
        c = consistency(s, 1)
        rows = torch.arange(H, dtype=torch.float64).repeat_interleave(W)
        assert float((c["uv"][c["visible"], 1] - rows[c["visible"]]).abs().max()) < 1e-3
        # Disparities reach a real fraction of the width somewhere in the scenes.
        cols = torch.arange(W, dtype=torch.float64).repeat(H)
        disp = c["uv"][c["visible"], 0] - cols[c["visible"]]
        assert float(disp.abs().max()) > 1.0


def test_photo_textures_keep_geometry_and_stay_consistent_across_views() -> None:
    pytest.importorskip("skimage")
    for seed in SEEDS[:3]:
        plain = render_scene(seed, H, W, 3)
        photo = render_scene(seed, H, W, 3, photo_textures=True)
        assert torch.equal(plain.depths, photo.depths) and torch.equal(plain.poses, photo.poses)
        assert not torch.equal(plain.images, photo.images)
        assert torch.equal(photo.images, render_scene(seed, H, W, 3, photo_textures=True).images)
        c = consistency(photo, 1)
        tight = c["visible"] & (c["rel"] < 1e-3)
        col_src, _ = bilinear(photo.images[1].double(), c["uv"])
        ref = photo.images[0].double().reshape(3, -1).T
        assert float((ref[tight] - col_src[tight]).abs().median()) < 0.12, seed


def test_one_camera_shares_view_0s_intrinsics_and_keeps_the_rest() -> None:
    for seed in SEEDS[:3]:
        plain = render_scene(seed, H, W, 4)
        one = render_scene(seed, H, W, 4, one_camera=True)
        assert not torch.equal(plain.K[1:], plain.K[:1].expand(3, 3, 3))  # they differ by default
        assert torch.equal(one.K, plain.K[:1].expand(4, 3, 3))
        assert torch.equal(one.poses, plain.poses) and one.scale == plain.scale
        assert torch.equal(one.images[0], plain.images[0]) and torch.equal(
            one.depths[0], plain.depths[0]
        )
        c = consistency(one, 1)  # the other views are rendered with the shared camera
        assert float(c["rel"][c["visible"]].median()) < 1e-4, seed


def test_augmentation_is_per_view_seeded_and_leaves_geometry() -> None:
    pytest.importorskip("kornia")
    plain = SyntheticDataset(4, H, W, 3)
    aug = SyntheticDataset(4, H, W, 3, augment=True)
    a, b = plain[2], aug[2]
    assert torch.equal(a["depths"], b["depths"]) and torch.equal(a["K"], b["K"])
    assert not torch.equal(a["images"], b["images"])
    assert torch.equal(b["images"], aug[2]["images"])  # reproducible
    assert 0.0 <= float(b["images"].min()) and float(b["images"].max()) <= 1.0
    state = torch.get_rng_state()
    aug[1]
    assert torch.equal(state, torch.get_rng_state())  # the global RNG is untouched


def test_dataset_draws_rigs_from_the_list() -> None:
    ds = SyntheticDataset(40, 16, 20, 2, rigs=("ring", "forward", "stereo"))
    rigs = {ds.rig_of(i) for i in range(40)}
    assert rigs == {"ring", "forward", "stereo"}
    with pytest.raises(ValueError, match="rig"):
        SyntheticDataset(4, 16, 20, 2, rigs=("nope",))
