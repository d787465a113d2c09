"""Tests for gdmvs.fusion against an analytic scene.

The scene is a bounded, tilted plane patch seen by five cameras; exact depth
maps come from ray-plane intersection in float64 numpy, independently of the
code under test.
"""

from __future__ import annotations

import gc
import weakref
from dataclasses import FrozenInstanceError

import numpy as np
import pytest
import torch

from gdmvs.errors import InputError, InputTypeError
from gdmvs.fusion import (
    Consistency,
    FusedCloud,
    check_geometric_consistency,
    filter_depth,
    fuse_depth_maps,
    iter_fused_clouds,
)

H, W = 24, 32
K = np.array([[28.0, 0.0, 15.5], [0.0, 28.0, 11.5], [0.0, 0.0, 1.0]])
NORMAL = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
OFFSET = 4.0  # plane: NORMAL . X = OFFSET
HALF = 1.5  # patch: |X_x| <= HALF and |X_y| <= HALF
CENTRES = np.array(
    [[0.0, 0.0, 0.0], [0.3, 0.0, 0.05], [-0.3, 0.05, 0.0], [0.0, 0.3, -0.05], [0.05, -0.3, 0.0]]
)


def look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-to-camera pose, OpenCV axes (x right, y down, z forward)."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    pose = np.eye(4)
    pose[:3, :3] = R
    pose[:3, 3] = -R @ centre
    return pose


def plane_depth(pose: np.ndarray, K=K, size=(H, W)) -> tuple[np.ndarray, np.ndarray]:
    """Exact depth (H, W) and world points (H, W, 3) of the patch, by ray-plane intersection."""
    R, t = pose[:3, :3], pose[:3, 3]
    centre = -R.T @ t
    v, u = np.mgrid[0 : size[0], 0 : size[1]].astype(np.float64)
    rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1
    rays_world = rays_cam @ R  # R^T applied to each row
    s = (OFFSET - NORMAL @ centre) / (rays_world @ NORMAL)
    X = centre + s[..., None] * rays_world
    valid = (s > 0) & (np.abs(X[..., 0]) <= HALF) & (np.abs(X[..., 1]) <= HALF)
    return np.where(valid, s, 0.0), X


def project(pose: np.ndarray, X: np.ndarray) -> np.ndarray:
    Xc = X @ pose[:3, :3].T + pose[:3, 3]
    uvw = Xc @ K.T
    return uvw[..., :2] / uvw[..., 2:]


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # The tensors here are tiny: intra-op threads only add contention (25x on a busy box).
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def scene() -> dict:
    target = np.array([0.0, 0.0, OFFSET])
    poses = np.stack([look_at(c, target + 0.1 * c) for c in CENTRES])
    depths, points = zip(*(plane_depth(p) for p in poses), strict=True)
    v, u = np.mgrid[0:H, 0:W]
    images = []
    for i in range(len(poses)):
        img = np.stack([u * 7 % 256, v * 9 % 256, np.full_like(u, 40 * i)], -1).astype(np.uint8)
        images.append(img)
    return {
        "poses": poses,
        "depths": np.stack(depths),
        "points": np.stack(points),
        "images": images,
    }


def interior(scene: dict, ref: int, src: int, margin: float = 0.3, px: float = 1.5) -> np.ndarray:
    """Reference pixels whose surface point is well inside the patch and the source image."""
    X = scene["points"][ref]
    inside_patch = (np.abs(X[..., 0]) <= HALF - margin) & (np.abs(X[..., 1]) <= HALF - margin)
    uv = project(scene["poses"][src], X)
    inside_img = (
        (uv[..., 0] >= px)
        & (uv[..., 0] <= W - 1 - px)
        & (uv[..., 1] >= px)
        & (uv[..., 1] <= H - 1 - px)
    )
    return inside_patch & inside_img & (scene["depths"][ref] > 0)


def consistency(scene: dict, ref: int, src: int, depth_src=None, dtype=torch.float32, **kw):
    d = torch.from_numpy(scene["depths"]).to(dtype)
    P = torch.from_numpy(scene["poses"]).to(dtype)
    Kt = torch.from_numpy(K).to(dtype)
    d_src = d[src] if depth_src is None else depth_src
    return check_geometric_consistency(d[ref], Kt, P[ref], d_src, Kt, P[src], **kw)


# --------------------------------------------------------------------------- #
# check_geometric_consistency
# --------------------------------------------------------------------------- #


def test_scene_is_sane(scene):
    d = scene["depths"]
    assert ((d > 0).mean(axis=(1, 2)) > 0.3).all() and ((d == 0).mean(axis=(1, 2)) > 0.1).all()


@pytest.mark.parametrize("src", [1, 2, 3, 4])
def test_consistency_exact_depths(scene, src):
    res = consistency(scene, 0, src)
    assert isinstance(res, Consistency)
    mask = res.mask.numpy()
    assert mask.dtype == np.bool_ and mask.shape == (H, W)
    oracle = interior(scene, 0, src)
    assert oracle.sum() > 150
    assert mask[oracle].all()
    assert not mask[scene["depths"][0] == 0].any()
    d_ref = scene["depths"][0]
    np.testing.assert_allclose(res.depth_reprojected.numpy()[mask], d_ref[mask], rtol=1e-4)
    v, u = np.mgrid[0:H, 0:W]
    np.testing.assert_allclose(res.x_reproj.numpy()[mask], u[mask], atol=1e-2)
    np.testing.assert_allclose(res.y_reproj.numpy()[mask], v[mask], atol=1e-2)


def test_consistency_float64_matches_float32(scene):
    r32 = consistency(scene, 0, 2, dtype=torch.float32)
    r64 = consistency(scene, 0, 2, dtype=torch.float64)
    assert r64.depth_reprojected.dtype == torch.float64
    assert r32.depth_reprojected.dtype == torch.float32
    assert (r32.mask == r64.mask).float().mean() > 0.99
    both = r32.mask & r64.mask
    np.testing.assert_allclose(
        r32.depth_reprojected[both].numpy(), r64.depth_reprojected[both].numpy(), rtol=1e-5
    )
    # In float64 the round trip of exact depths is exact up to interpolation of a plane.
    d_ref = torch.from_numpy(scene["depths"][0])
    assert ((r64.depth_reprojected - d_ref).abs()[r64.mask] / d_ref[r64.mask]).max() < 1e-3


@pytest.mark.parametrize(("scale", "consistent"), [(1.005, True), (1.02, False), (0.98, False)])
def test_consistency_detects_corrupted_source(scene, scale, consistent):
    corrupted = torch.from_numpy(scene["depths"][1]).float() * scale
    mask = consistency(scene, 0, 1, depth_src=corrupted).mask.numpy()
    oracle = interior(scene, 0, 1)
    if consistent:
        assert mask[oracle].all()
    else:
        assert not mask.any()


def test_consistency_thresholds(scene):
    corrupted = torch.from_numpy(scene["depths"][1]).float() * 1.02
    loose = consistency(scene, 0, 1, depth_src=corrupted, max_rel_depth=0.05, max_reproj_px=5.0)
    assert loose.mask.numpy()[interior(scene, 0, 1)].all()
    # A 0.5 % error passes the depth test but moves the round trip by ~0.01 px.
    slightly = torch.from_numpy(scene["depths"][1]).float() * 1.005
    tight = consistency(scene, 0, 1, depth_src=slightly, max_reproj_px=5e-3)
    assert not tight.mask.any()
    assert consistency(scene, 0, 1, max_reproj_px=5e-3).mask.numpy()[interior(scene, 0, 1)].all()


def test_consistency_behind_source_camera(scene):
    # The source camera turned around: every reference point is behind it.
    flip = np.diag([-1.0, 1.0, -1.0, 1.0]) @ scene["poses"][1]
    d = torch.from_numpy(scene["depths"]).float()
    Kt = torch.from_numpy(K).float()
    P = torch.from_numpy(scene["poses"]).float()
    res = check_geometric_consistency(d[0], Kt, P[0], d[1], Kt, torch.from_numpy(flip).float())
    assert not res.mask.any()
    assert (res.depth_reprojected == 0).all()
    for t in res:
        assert torch.isfinite(t.float()).all()


def test_consistency_invalid_values_never_nan(scene):
    d = torch.from_numpy(scene["depths"]).float()
    bad_ref = d[0].clone()
    bad_ref[10, 10] = float("nan")
    bad_ref[10, 11] = float("inf")
    bad_ref[10, 12] = -1.0
    bad_src = d[1].clone()
    bad_src[:, : W // 2] = float("nan")
    Kt = torch.from_numpy(K).float()
    P = torch.from_numpy(scene["poses"]).float()
    res = check_geometric_consistency(bad_ref, Kt, P[0], bad_src, Kt, P[1])
    for t in res:
        assert torch.isfinite(t.float()).all()
    assert not res.mask[10, 10:13].any()
    assert res.mask.any()
    assert torch.isnan(bad_ref[10, 10]) and bad_ref[10, 12] == -1.0  # inputs untouched
    # All-invalid depth: nothing consistent, nothing NaN.
    zero = check_geometric_consistency(torch.zeros(H, W), Kt, P[0], d[1], Kt, P[1])
    assert not zero.mask.any() and (zero.depth_reprojected == 0).all()


def test_consistency_batched_matches_single(scene):
    d = torch.from_numpy(scene["depths"]).float()
    Kt = torch.from_numpy(K).float()
    P = torch.from_numpy(scene["poses"]).float()
    batched = check_geometric_consistency(d[0], Kt, P[0], d[1:], Kt, P[1:])
    assert batched.mask.shape == (4, H, W)
    for i in range(4):
        single = check_geometric_consistency(d[0], Kt, P[0], d[i + 1], Kt, P[i + 1])
        assert torch.equal(batched.mask[i], single.mask)
        assert torch.allclose(batched.depth_reprojected[i], single.depth_reprojected, rtol=1e-6)


def test_consistency_accepts_numpy_and_other_source_size(scene):
    res_np = check_geometric_consistency(
        scene["depths"][0], K, scene["poses"][0], scene["depths"][1], K, scene["poses"][1]
    )
    assert res_np.depth_reprojected.dtype == torch.float64
    assert torch.equal(res_np.mask, consistency(scene, 0, 1, dtype=torch.float64).mask)
    # A source at half resolution (pixel-centre convention: c' = (c + 0.5) / 2 - 0.5).
    K_half = K.copy()
    K_half[:2] /= 2
    K_half[:2, 2] = (K[:2, 2] + 0.5) / 2 - 0.5
    d_half, _ = plane_depth(scene["poses"][1], K_half, (H // 2, W // 2))
    res = check_geometric_consistency(
        scene["depths"][0], K, scene["poses"][0], d_half, K_half, scene["poses"][1]
    )
    assert res.mask.shape == (H, W)
    assert res.mask.numpy()[interior(scene, 0, 1, margin=0.5, px=3.0)].all()


def test_consistency_input_errors(scene):
    d = torch.from_numpy(scene["depths"]).float()
    Kt = torch.from_numpy(K).float()
    P = torch.from_numpy(scene["poses"]).float()
    with pytest.raises(InputError, match="K_ref"):
        check_geometric_consistency(d[0], Kt[:2], P[0], d[1], Kt, P[1])
    with pytest.raises(InputError, match="depth_src"):
        check_geometric_consistency(d[0], Kt, P[0], d[1, 0], Kt, P[1])
    with pytest.raises(InputError, match="max_rel_depth"):
        check_geometric_consistency(d[0], Kt, P[0], d[1], Kt, P[1], max_rel_depth=0.0)
    with pytest.raises(InputError, match="batch size"):
        check_geometric_consistency(d[:2], Kt, P[0], d[1:4], Kt, P[1])
    with pytest.raises(InputTypeError, match="pose_src"):
        check_geometric_consistency(d[0], Kt, P[0], d[1], Kt, P[1].tolist())
    bad_pose = P[1].clone()
    bad_pose[0, 3] = float("nan")
    with pytest.raises(InputError, match="finite"):
        check_geometric_consistency(d[0], Kt, P[0], d[1], Kt, bad_pose)


# --------------------------------------------------------------------------- #
# filter_depth
# --------------------------------------------------------------------------- #


def all_interior(scene: dict, ref: int, srcs) -> np.ndarray:
    return np.logical_and.reduce([interior(scene, ref, s) for s in srcs])


def test_filter_depth_min_consistent(scene):
    srcs = [1, 2, 3, 4]
    d = [torch.from_numpy(x).float() for x in scene["depths"]]
    oracle = all_interior(scene, 0, srcs)
    assert oracle.sum() > 100
    mask4, depth4 = filter_depth(0, d, K, scene["poses"], srcs, min_consistent=4)
    assert mask4.numpy()[oracle].all()
    np.testing.assert_allclose(depth4.numpy()[oracle], scene["depths"][0][oracle], rtol=1e-4)
    assert (depth4[~mask4] == 0).all()

    d_bad = list(d)
    d_bad[2] = d[2] * 1.02
    mask4b, _ = filter_depth(0, d_bad, K, scene["poses"], srcs, min_consistent=4)
    mask3b, depth3b = filter_depth(0, d_bad, K, scene["poses"], srcs, min_consistent=3)
    assert not mask4b.any()
    assert mask3b.numpy()[oracle].all()
    # The corrupted view is not averaged in.
    np.testing.assert_allclose(depth3b.numpy()[oracle], scene["depths"][0][oracle], rtol=1e-4)
    # More required views never keep more pixels.
    counts = [
        int(filter_depth(0, d, K, scene["poses"], srcs, min_consistent=m).mask.sum())
        for m in range(6)
    ]
    assert counts == sorted(counts, reverse=True)
    assert counts[0] == int((scene["depths"][0] > 0).sum()) and counts[5] == 0


def test_filter_depth_averages_consistent_depths():
    # Two fronto-parallel planes: the sources at +0.2 % and -0.4 % of the reference depth.
    Kt = torch.tensor([[10.0, 0, 3], [0, 10.0, 2], [0, 0, 1]], dtype=torch.float64)
    poses = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    depths = torch.stack(
        [torch.full((5, 7), 2.0), torch.full((5, 7), 2.004), torch.full((5, 7), 1.992)]
    )
    mask, depth = filter_depth(0, depths.double(), Kt, poses, [1, 2], min_consistent=2)
    assert mask.all()
    np.testing.assert_allclose(depth.numpy(), (2.0 + 2.004 + 1.992) / 3, rtol=1e-6)


def test_filter_depth_confidence(scene):
    srcs = [1, 2, 3, 4]
    conf = np.where(np.arange(W)[None, :] < W // 2, 0.9, 0.1) * np.ones((H, 1))
    base, _ = filter_depth(0, scene["depths"], K, scene["poses"], srcs)
    kept, _ = filter_depth(
        0, scene["depths"], K, scene["poses"], srcs, confidence=conf, min_confidence=0.5
    )
    assert base[:, W // 2 :].any()
    assert not kept[:, W // 2 :].any()
    assert torch.equal(kept[:, : W // 2], base[:, : W // 2])
    # A confidence without a threshold changes nothing.
    same, _ = filter_depth(0, scene["depths"], K, scene["poses"], srcs, confidence=conf)
    assert torch.equal(same, base)


def test_filter_depth_errors(scene):
    d, P = scene["depths"], scene["poses"]
    with pytest.raises(InputError, match="sources"):
        filter_depth(0, d, K, P, [0, 1])
    with pytest.raises(InputError, match="sources"):
        filter_depth(0, d, K, P, [7])
    with pytest.raises(InputError, match="ref_index"):
        filter_depth(5, d, K, P, [1])
    with pytest.raises(InputError, match="min_consistent"):
        filter_depth(0, d, K, P, [1], min_consistent=-1)
    with pytest.raises(InputError, match="confidence"):
        filter_depth(0, d, K, P, [1], confidence=np.ones((3, 3)), min_confidence=0.5)
    with pytest.raises(InputError, match="poses"):
        filter_depth(0, d, K, P[:3], [1])


# --------------------------------------------------------------------------- #
# fuse_depth_maps
# --------------------------------------------------------------------------- #


def test_fuse_points_lie_on_surface_and_cover_it(scene):
    from scipy.spatial import cKDTree

    cloud = fuse_depth_maps(
        list(scene["depths"]), scene["images"], K, scene["poses"], progress=False, normals=True
    )
    assert isinstance(cloud, FusedCloud)
    n = len(cloud)
    assert n > 0.5 * (scene["depths"] > 0).sum()
    assert cloud.xyz.dtype == np.float32 and cloud.xyz.shape == (n, 3)
    assert cloud.rgb.dtype == np.uint8 and cloud.rgb.shape == (n, 3)
    assert cloud.view_index.dtype == np.int64 and cloud.view_index.shape == (n,)
    assert set(np.unique(cloud.view_index)) == set(range(5))
    xyz = cloud.xyz.astype(np.float64)
    assert np.abs(xyz @ NORMAL - OFFSET).max() < 1e-4
    assert np.abs(xyz[:, :2]).max() <= HALF + 1e-4
    # Coverage: every point of the patch interior has a fused point within a pixel footprint.
    g = np.linspace(-1.2, 1.2, 25)
    gx, gy = np.meshgrid(g, g)
    gz = (OFFSET - NORMAL[0] * gx - NORMAL[1] * gy) / NORMAL[2]
    grid = np.stack([gx, gy, gz], -1).reshape(-1, 3)
    dist, _ = cKDTree(xyz).query(grid)
    assert dist.max() < 4.0 / 28.0
    # Colours come from the reference image at the point's pixel.
    for view in range(5):
        sel = cloud.view_index == view
        uv = np.rint(project(scene["poses"][view], xyz[sel])).astype(int)
        np.testing.assert_array_equal(cloud.rgb[sel], scene["images"][view][uv[:, 1], uv[:, 0]])
    # Normals: unit, equal to the plane normal turned towards the cameras.
    assert cloud.normals is not None and cloud.normals.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1.0, atol=1e-5)
    cos = cloud.normals.astype(np.float64) @ -NORMAL
    assert (cos > 0).all() and np.mean(cos > 0.9999) > 0.99


def test_fuse_min_consistent_and_confidence(scene):
    depths = list(scene["depths"])
    full = fuse_depth_maps(depths, scene["images"], K, scene["poses"], progress=False)
    strict = fuse_depth_maps(
        depths, scene["images"], K, scene["poses"], min_consistent=4, progress=False
    )
    assert 0 < len(strict) < len(full)
    conf = [np.full((H, W), 0.9)] * 4 + [np.full((H, W), 0.1)]
    confident = fuse_depth_maps(
        depths,
        scene["images"],
        K,
        scene["poses"],
        confidences=conf,
        min_confidence=0.5,
        progress=False,
    )
    assert 4 not in set(confident.view_index) and len(confident) == (full.view_index != 4).sum()
    with pytest.raises(InputError, match="confidences"):
        fuse_depth_maps(
            depths, scene["images"], K, scene["poses"], min_confidence=0.5, progress=False
        )


def test_fuse_loader_matches_sequences_and_bounds_memory(scene):
    ring = [[(i - 1) % 5, (i + 1) % 5, (i + 2) % 5] for i in range(5)]
    seq = fuse_depth_maps(
        list(scene["depths"]),
        scene["images"],
        K,
        scene["poses"],
        ring,
        min_consistent=2,
        progress=False,
    )
    alive: list[weakref.ref] = []
    calls: list[int] = []
    peak = 0

    def load(view: int):
        nonlocal peak
        peak = max(peak, sum(r() is not None for r in alive))
        calls.append(view)
        depth = scene["depths"][view].copy()
        alive.append(weakref.ref(depth))
        return depth, None, scene["images"][view]

    lazy = fuse_depth_maps(load, None, K, scene["poses"], ring, min_consistent=2, progress=False)
    np.testing.assert_array_equal(seq.xyz, lazy.xyz)
    np.testing.assert_array_equal(seq.rgb, lazy.rgb)
    np.testing.assert_array_equal(seq.view_index, lazy.view_index)
    # While a view loads, at most the other three of the current reference's views are held...
    assert peak <= 3
    # ...and views shared with the previous reference are not loaded again.
    assert len(calls) == 4 + 1 + 1 + 1 + 1
    gc.collect()
    assert all(r() is None for r in alive)


def test_iter_fused_clouds_streams_the_same_points_view_by_view(scene):
    ring = [[(i - 1) % 5, (i + 1) % 5, (i + 2) % 5] for i in range(5)]
    whole = fuse_depth_maps(
        list(scene["depths"]),
        scene["images"],
        K,
        scene["poses"],
        ring,
        min_consistent=2,
        normals=True,
        progress=False,
    )
    calls: list[int] = []

    def load(view: int):
        calls.append(view)
        return scene["depths"][view], None, scene["images"][view]

    chunks = iter_fused_clouds(
        load, None, K, scene["poses"], ring, min_consistent=2, normals=True, progress=False
    )
    first = next(chunks)
    # Only the first reference and its sources are read before its points arrive.
    assert sorted(calls) == sorted([0, *ring[0]])
    assert set(first.view_index.tolist()) == {0} and first.normals is not None
    rest = list(chunks)
    assert len(rest) == 4
    parts = [first, *rest]
    np.testing.assert_array_equal(np.concatenate([c.xyz for c in parts]), whole.xyz)
    np.testing.assert_array_equal(np.concatenate([c.normals for c in parts]), whole.normals)
    np.testing.assert_array_equal(np.concatenate([c.view_index for c in parts]), whole.view_index)
    # Arguments are checked when the iterator is made, not at the first view.
    with pytest.raises(InputError, match="min_consistent"):
        iter_fused_clouds(load, None, K, scene["poses"], ring, min_consistent=-1)


def test_fuse_sources_mapping_empty_and_progress(scene, capsys):
    depths = list(scene["depths"])
    only = fuse_depth_maps(
        depths, scene["images"], K, scene["poses"], {2: [0, 1, 3, 4]}, progress=False
    )
    assert set(only.view_index) == {2}
    empty = fuse_depth_maps(
        [np.zeros((H, W))] * 5, scene["images"], K, scene["poses"], progress=False, normals=True
    )
    assert len(empty) == 0 and empty.xyz.shape == (0, 3) and empty.rgb.dtype == np.uint8
    assert empty.normals is not None and empty.normals.shape == (0, 3)
    capsys.readouterr()
    fuse_depth_maps(depths, scene["images"], K, scene["poses"], {0: [1, 2, 3]}, progress=True)
    assert "fusion" in capsys.readouterr().err
    with pytest.raises(FrozenInstanceError):
        only.xyz = np.zeros((0, 3))  # type: ignore[misc]


def test_fuse_torch_images(scene):
    imgs = [torch.from_numpy(im).permute(2, 0, 1).float() / 255 for im in scene["images"]]
    a = fuse_depth_maps(
        list(scene["depths"]), imgs, K, scene["poses"], {0: [1, 2, 3, 4]}, progress=False
    )
    b = fuse_depth_maps(
        list(scene["depths"]), scene["images"], K, scene["poses"], {0: [1, 2, 3, 4]}, progress=False
    )
    np.testing.assert_array_equal(a.rgb, b.rgb)


def test_fuse_errors(scene):
    depths, imgs, P = list(scene["depths"]), scene["images"], scene["poses"]
    with pytest.raises(InputError, match="images"):
        fuse_depth_maps(depths, None, K, P, progress=False)
    with pytest.raises(InputError, match="images"):
        fuse_depth_maps(depths, [im[:-1] for im in imgs], K, P, progress=False)
    with pytest.raises(InputError, match="depths"):
        fuse_depth_maps(depths[:4], imgs, K, P, progress=False)
    with pytest.raises(InputError, match="sources"):
        fuse_depth_maps(depths, imgs, K, P, [[1]] * 4, progress=False)
    with pytest.raises(InputError, match="Ks"):
        fuse_depth_maps(depths, imgs, np.stack([K] * 4), P, progress=False)
    with pytest.raises(InputTypeError, match="depths"):
        fuse_depth_maps(42, imgs, K, P, progress=False)  # type: ignore[arg-type]


def test_cameras_are_checked(scene):
    d, P = scene["depths"], scene["poses"].copy()
    scaled = P.copy()
    scaled[3, :3, :3] *= 2.0
    with pytest.raises(InputError, match=r"poses\[3\]: expected a rigid pose"):
        filter_depth(0, d, K, scaled, [1, 2, 3])
    mirrored = P.copy()
    mirrored[2, 0, :] *= -1
    with pytest.raises(InputError, match=r"poses\[2\]"):
        fuse_depth_maps(list(d), scene["images"], K, mirrored, progress=False)
    bad_K = K.copy()
    bad_K[2, 2] = 2.0
    with pytest.raises(InputError, match="K_src: expected intrinsics with last row"):
        check_geometric_consistency(d[0], K, P[0], d[1], bad_K, P[1])


def test_foreign_array_dtypes(scene):
    # Big-endian float32 (PFM) and uint16 millimetres (PNG) are read like native floats.
    d, P = scene["depths"], scene["poses"]
    want = check_geometric_consistency(d[0].astype(np.float32), K, P[0], d[1], K, P[1]).mask
    big = check_geometric_consistency(d[0].astype(">f4"), K, P[0], d[1].astype(">f4"), K, P[1])
    assert torch.equal(big.mask, want)
    mm = np.round(d * 1000).astype(np.uint16)
    P_mm = P.copy()
    P_mm[:, :3, 3] *= 1000
    res = check_geometric_consistency(mm[0], K, P_mm[0], mm[1], K, P_mm[1])
    assert res.mask.numpy()[interior(scene, 0, 1)].all()
    with pytest.raises(InputError, match="depth_ref"):
        check_geometric_consistency(d[0].astype(complex), K, P[0], d[1], K, P[1])
