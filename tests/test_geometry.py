"""Epipolar geometry against independent oracles: kornia, brute force in float64."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from kornia.geometry.epipolar import (
    compute_correspond_epilines,
    fundamental_from_projections,
    projection_from_KRt,
    triangulate_points,
)

from gdmvs import geometry as G
from gdmvs.errors import InputError

H, W = 48, 64


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def make_rig(rng: np.random.Generator, *, max_deg=60.0, baseline=1.0, motion="sideways"):
    """A reference camera and one source, float64 numpy: K_ref, K_src, ref_T_w, src_T_w."""

    def intr():
        f = rng.uniform(40, 120)
        return np.array(
            [
                [f, 0, (W - 1) / 2 + rng.uniform(-4, 4)],
                [0, f * rng.uniform(0.9, 1.1), (H - 1) / 2 + rng.uniform(-4, 4)],
                [0, 0, 1],
            ]
        )

    ref = np.eye(4)
    ref[:3, :3] = rotation(rng.normal(size=3), rng.uniform(0, math.pi))
    ref[:3, 3] = rng.normal(size=3) * baseline * 3
    if motion == "sideways":
        d = np.array([rng.normal(), rng.normal(), 0.1 * rng.normal()])
    elif motion == "forward":
        d = np.array([0.1 * rng.normal(), 0.1 * rng.normal(), rng.choice([-1.0, 1.0])])
    else:
        d = rng.normal(size=3)
    d = d / np.linalg.norm(d) * baseline
    R_rel = rotation(rng.normal(size=3), math.radians(rng.uniform(0, max_deg)))
    rel = np.eye(4)
    rel[:3, :3] = R_rel
    rel[:3, 3] = -R_rel @ d  # source centre at d in reference axes
    return intr(), intr(), ref, rel @ ref


def to_t(*xs):
    return [torch.as_tensor(x, dtype=torch.float64) for x in xs]


def random_pixels(rng, n):
    return np.stack([rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)], -1)


def test_inverse_and_relative_pose_match_numpy():
    rng = np.random.default_rng(0)
    _, _, ref, src = make_rig(rng)
    ref_t, src_t = to_t(ref, src)
    np.testing.assert_allclose(G.inverse_pose(ref_t).numpy(), np.linalg.inv(ref), atol=1e-12)
    np.testing.assert_allclose(
        G.relative_pose(ref_t, src_t).numpy(), src @ np.linalg.inv(ref), atol=1e-12
    )


def test_project_unproject_round_trip_and_kornia():
    from kornia.geometry.camera import project_points

    rng = np.random.default_rng(1)
    K = to_t(make_rig(rng)[0])[0]
    pix = torch.as_tensor(random_pixels(rng, 100))
    depth = torch.as_tensor(np.exp(rng.uniform(-5, 5, 100)))
    X = G.unproject(pix, depth, K)
    assert torch.allclose(X[:, 2], depth)
    assert torch.allclose(G.project(X, K), pix, atol=1e-9)
    assert torch.allclose(project_points(X, K.expand(100, 3, 3)), pix, atol=1e-9)


@pytest.mark.parametrize("motion", ["sideways", "forward", "any"])
def test_matches_lie_on_kornia_epipolar_lines(motion):
    rng = np.random.default_rng(2)
    for _ in range(20):
        K0, K1, T0, T1 = to_t(*make_rig(rng, motion=motion))
        P0 = projection_from_KRt(K0, T0[:3, :3], T0[:3, 3:])
        P1 = projection_from_KRt(K1, T1[:3, :3], T1[:3, 3:])
        F = fundamental_from_projections(P0, P1)
        pix = torch.as_tensor(random_pixels(rng, 200))
        kl = compute_correspond_epilines(pix, F)  # (N, 3), unit normals
        rel = G.relative_pose(T0, T1)
        lines = G.epipolar_lines(pix, K0, K1, rel, H, W)
        assert lines.valid.all()
        depth = torch.as_tensor(np.exp(rng.uniform(-2, 3, 200)))
        match, z = G.match_from_depth(depth, lines.ray, lines.t, K1)
        front = z > 0
        dist = (kl[:, :2] * match).sum(-1) + kl[:, 2]
        assert dist[front].abs().max() < 1e-4
        # The line origin lies on the line; the direction is along it.
        dist0 = (kl[:, :2] * lines.origin).sum(-1) + kl[:, 2]
        assert dist0.abs().max() < 1e-4
        assert (kl[:, :2] * lines.direction).sum(-1).abs().max() < 1e-9
        # The direction points towards growing reference depth.
        m2, z2 = G.match_from_depth(depth * 1.01, lines.ray, lines.t, K1)
        ok = front & (z2 > 0)
        assert (((m2 - match) * lines.direction).sum(-1)[ok] > 0).all()


def test_depth_from_match_agrees_with_kornia_triangulation():
    rng = np.random.default_rng(3)
    for motion in ["sideways", "forward", "any"]:
        K0, K1, T0, T1 = to_t(*make_rig(rng, motion=motion, max_deg=30))
        pix = torch.as_tensor(random_pixels(rng, 300))
        depth = torch.as_tensor(np.exp(rng.uniform(-1, 2.5, 300)))
        rel = G.relative_pose(T0, T1)
        lines = G.epipolar_lines(pix, K0, K1, rel, H, W)
        match, z = G.match_from_depth(depth, lines.ray, lines.t, K1)
        keep = (z > 0) & ((match - lines.origin).norm(dim=-1) < 1e4)
        d_ref, d_src = G.depth_from_match(match, lines.ray, lines.t, K1)
        P0 = projection_from_KRt(K0, T0[:3, :3], T0[:3, 3:])
        P1 = projection_from_KRt(K1, T1[:3, :3], T1[:3, 3:])
        Xw = triangulate_points(P0, P1, pix[keep], match[keep])
        z_ref = (Xw @ T0[:3, :3].T + T0[:3, 3])[:, 2]
        z_src = (Xw @ T1[:3, :3].T + T1[:3, 3])[:, 2]
        np.testing.assert_allclose(d_ref[keep].numpy(), z_ref.numpy(), rtol=1e-5)
        np.testing.assert_allclose(d_src[keep].numpy(), z_src.numpy(), rtol=1e-5)


@pytest.mark.parametrize(
    "dtype,rtol,span", [(torch.float64, 1e-5, 6.0), (torch.float32, 1e-3, 2.0)]
)
def test_round_trips_depth_match_flow(dtype, rtol, span):
    rng = np.random.default_rng(4)
    checked = 0
    for motion in ["sideways", "forward", "any"]:
        K0, K1, T0, T1 = (x.to(dtype) for x in to_t(*make_rig(rng, motion=motion)))
        pix = torch.as_tensor(random_pixels(rng, 500), dtype=dtype)
        # Depths over `span` orders of magnitude around the baseline (1).
        depth = torch.as_tensor(10 ** rng.uniform(-span / 2, span / 2, 500), dtype=dtype)
        rel = G.relative_pose(T0, T1)
        lines = G.epipolar_lines(pix, K0, K1, rel, H, W)
        match, z = G.match_from_depth(depth, lines.ray, lines.t, K1)
        keep = (z > 0) & lines.valid
        d_back, _ = G.depth_from_match(match, lines.ray, lines.t, K1)
        np.testing.assert_allclose(d_back[keep].numpy(), depth[keep].numpy(), rtol=rtol)
        big = torch.full_like(depth, 1e30)
        lam = G.lam_from_depth(depth, lines, K1, -big, big)
        init = G.initial_depth(pix[None], K0[None], K1[None], rel[None], H, W)
        flow = lam - init.lam_mid[0]  # eq. 1: displacement from the initial match

        # The flow is the signed pixel distance along the line from the initial match to
        # the true match; both come here from independent projections of 3D points.
        def projected(d, rel=rel, K0=K0, K1=K1, pix=pix):
            X = (rel[:3, :3] @ (torch.linalg.inv(K0) @ G._homogeneous(pix).T * d)).T + rel[:3, 3]
            p = (K1 @ X.T).T
            return p[:, :2] / p[:, 2:]

        ok = keep & init.valid[0]
        checked += int(ok.sum())
        step = projected(depth) - projected(init.depth_src[0])
        along = (step * lines.direction).sum(-1)
        np.testing.assert_allclose(along[ok].numpy(), flow[ok].numpy(), rtol=rtol, atol=10 * rtol)
        np.testing.assert_allclose(
            step[ok].norm(dim=-1).numpy(), flow[ok].abs().numpy(), rtol=rtol, atol=10 * rtol
        )
    assert checked > 50


def brute_force_segment(K0, K1, rel, pix):
    """Sample 4000 depths log-spaced over 20 decades; keep visible ones."""
    depths = np.logspace(-10, 10, 20000)
    R, t = rel[:3, :3], rel[:3, 3]
    ray = R @ np.linalg.inv(K0) @ np.array([pix[0], pix[1], 1.0])
    X = ray[None] * depths[:, None] + t[None]
    z = X[:, 2]
    p = (K1 @ X.T).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = p[:, :2] / p[:, 2:]
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    return uv[inside]


def test_initial_segment_matches_brute_force():
    rng = np.random.default_rng(5)
    checked = 0
    for i in range(30):
        motion = ["sideways", "forward", "any"][i % 3]
        K0, K1, T0, T1 = make_rig(rng, motion=motion)
        rel = T1 @ np.linalg.inv(T0)
        pix = random_pixels(rng, 40)
        init = G.initial_depth(
            *[torch.as_tensor(x) for x in (pix[None], K0[None], K1[None], rel[None])], H, W
        )
        lines = init.lines
        for n in range(len(pix)):
            uv = brute_force_segment(K0, K1, rel, pix[n])
            o, d = lines.origin[0, n].numpy(), lines.direction[0, n].numpy()
            if len(uv) < 2 or np.ptp((uv - o) @ d) < 0.05:
                continue  # too short to resolve by sampling
            checked += 1
            assert bool(init.valid[0, n])
            lam = (uv - o) @ d
            lo, hi = float(init.lam_lo[0, n]), float(init.lam_hi[0, n])
            # The sampled visible points lie inside the computed segment, and fill it.
            assert lam.min() >= lo - 1e-6 and lam.max() <= hi + 1e-6
            # ...up to the sampling step next to each end.
            step = np.diff(np.sort(lam))
            assert lam.min() - lo < 2 * step[0] + 1e-3
            assert hi - lam.max() < 2 * step[-1] + 1e-3
    assert checked > 500


def test_invisible_rays_are_masked():
    # Source looks the other way: nothing of the reference is visible.
    rng = np.random.default_rng(6)
    K0, K1, _T0, _ = make_rig(rng)
    rel = np.eye(4)
    rel[:3, :3] = rotation(np.array([0.0, 1.0, 0.0]), math.pi)
    rel[:3, 3] = [0.3, 0.0, -1.0]
    init = G.initial_depth(
        *[
            torch.as_tensor(x)
            for x in (
                G.pixel_grid(H, W, torch.float64)[None].numpy(),
                K0[None],
                K1[None],
                rel[None],
            )
        ],
        H,
        W,
    )
    assert not init.valid.any()
    assert torch.isfinite(init.depth).all() and (init.depth > 0).all()


def test_pure_rotation_is_masked_not_nan():
    rng = np.random.default_rng(7)
    K0, K1, _, _ = make_rig(rng)
    rel = np.eye(4)
    rel[:3, :3] = rotation(np.array([0.2, 1.0, 0.0]), 0.1)
    pix = G.pixel_grid(H, W, torch.float64)
    init = G.initial_depth(
        pix[None], *[torch.as_tensor(x) for x in (K0[None], K1[None], rel[None])], H, W
    )
    assert not init.valid.any()
    for f in (init.lines.origin, init.lines.direction, init.lam_mid, init.depth_src, init.depth):
        assert torch.isfinite(f).all()


def test_forward_motion_epipole_inside_image():
    K = torch.tensor(
        [[50.0, 0, (W - 1) / 2], [0, 50.0, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64
    )
    rel = torch.eye(4, dtype=torch.float64)
    rel[2, 3] = -1.0  # source moved forward by 1
    e = G.epipoles(K, rel)
    assert torch.allclose(e[:2] / e[2], K[:2, 2])
    pix = G.pixel_grid(H, W, torch.float64)
    init = G.initial_depth(pix[None], K[None], K[None], rel[None], H, W)
    # The pixel at the principal point is on the epipole: its ray projects to a point.
    centre = (pix - K[:2, 2]).norm(dim=-1) < 1e-9
    assert centre.sum() == 0 or not init.valid[0][centre].any()
    assert torch.isfinite(init.depth).all()
    # A match moves outwards from the reference pixel towards the border as depth
    # shrinks, so border pixels see their ray in the source only at infinity.
    border = (pix[:, 0] == 0) | (pix[:, 0] == W - 1) | (pix[:, 1] == 0) | (pix[:, 1] == H - 1)
    assert not init.valid[0][border].any()
    off = ((pix - K[:2, 2]).norm(dim=-1) > 2) & ~border
    assert init.valid[0][off].all()
    # Matches move away from the epipole as depth shrinks: initial depths exceed the baseline.
    assert (init.depth_src[0][init.valid[0]] > 1.0).all()


def check_rig_init(K0, K1, rel, pix, dtype):
    args = [torch.as_tensor(x, dtype=dtype) for x in (pix[None], K0[None], K1[None], rel[None])]
    init = G.initial_depth(*args, H, W)
    lines = init.lines
    for f in (
        lines.ray,
        lines.origin,
        lines.direction,
        init.lam_lo,
        init.lam_hi,
        init.lam_mid,
        init.depth_src,
        init.depth,
    ):
        assert torch.isfinite(f).all()
    v = init.valid[0]
    match = lines.origin[0] + init.lam_mid[0].unsqueeze(-1) * lines.direction[0]
    _, z = G.match_from_depth(init.depth_src[0], lines.ray[0], lines.t[0], args[2][0])
    assert (init.depth_src[0][v] > 0).all() and (z[v] > 0).all()
    tol = 1e-6 if dtype == torch.float64 else 1e-3
    assert (match[v][:, 0] >= -tol).all() and (match[v][:, 0] <= W - 1 + tol).all()
    assert (match[v][:, 1] >= -tol).all() and (match[v][:, 1] <= H - 1 + tol).all()
    assert (init.depth > 0).all()
    return v


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    max_deg=st.floats(0.0, 60.0),
    log_baseline=st.floats(-3.0, 3.0),
    motion=st.sampled_from(["sideways", "forward", "any"]),
)
def test_property_initial_match_in_front_and_inside(seed, max_deg, log_baseline, motion):
    rng = np.random.default_rng(seed)
    K0, K1, T0, T1 = make_rig(rng, max_deg=max_deg, baseline=10**log_baseline, motion=motion)
    rel = T1 @ np.linalg.inv(T0)
    pix = random_pixels(rng, 64)
    v64 = check_rig_init(K0, K1, rel, pix, torch.float64)
    v32 = check_rig_init(K0, K1, rel, pix, torch.float32)
    # float32 may drop a pixel on the segment's edge, never invent one.
    assert (v32 & ~v64).sum() <= 1


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    log_baseline=st.floats(-3.0, 3.0),
    log_depth=st.floats(-3.0, 3.0),
    motion=st.sampled_from(["sideways", "forward", "any"]),
)
def test_property_depth_round_trip_over_six_decades(seed, log_baseline, log_depth, motion):
    rng = np.random.default_rng(seed)
    b = 10**log_baseline
    K0, K1, T0, T1 = to_t(*make_rig(rng, baseline=b, motion=motion))
    rel = G.relative_pose(T0, T1)
    pix = torch.as_tensor(random_pixels(rng, 32))
    depth = torch.full((32,), b * 10**log_depth, dtype=torch.float64)
    lines = G.epipolar_lines(pix, K0, K1, rel, H, W)
    match, z = G.match_from_depth(depth, lines.ray, lines.t, K1)
    # A disparity of at least 1e-6 px keeps the match numerically resolvable.
    _, z2 = G.match_from_depth(depth * 1.001, lines.ray, lines.t, K1)
    m2 = G.match_from_depth(depth * 1.001, lines.ray, lines.t, K1)[0]
    keep = lines.valid & (z > 0) & (z2 > 0) & ((m2 - match).norm(dim=-1) > 1e-6)
    d_ref, d_src = G.depth_from_match(match, lines.ray, lines.t, K1)
    assert torch.isfinite(d_ref).all() and torch.isfinite(d_src).all()
    np.testing.assert_allclose(d_ref[keep].numpy(), depth[keep].numpy(), rtol=1e-5)
    np.testing.assert_allclose(d_src[keep].numpy(), z[keep].numpy(), rtol=1e-5)


def test_gradcheck_triangulation_and_flow():
    rng = np.random.default_rng(8)
    K0, K1, T0, T1 = to_t(*make_rig(rng, max_deg=20))
    rel = G.relative_pose(T0, T1)
    pix = torch.as_tensor(random_pixels(rng, 6))
    lines = G.epipolar_lines(pix, K0, K1, rel, H, W)
    depth = torch.full((6,), 3.0, dtype=torch.float64)
    match, _ = G.match_from_depth(depth, lines.ray, lines.t, K1)
    match = match.detach().requires_grad_()
    ray = lines.ray.detach().requires_grad_()
    t = lines.t.detach().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda m, r, tt: G.depth_from_match(m, r, tt, K1), (match, ray, t)
    )
    init = G.initial_depth(pix[None], K0[None], K1[None], rel[None], H, W)
    lam = init.lam_mid[0].detach().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: G.depth_from_lam(x, lines, K1)[0], (lam,))
    d = torch.full((6,), 2.0, dtype=torch.float64, requires_grad=True)
    lo, hi = torch.full((6,), -1e9, dtype=torch.float64), torch.full((6,), 1e9, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: G.lam_from_depth(x, lines, K1, lo, hi), (d,))


def test_lam_from_depth_clamps_points_behind_the_source():
    K = torch.tensor([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]], dtype=torch.float64)
    rel = torch.eye(4, dtype=torch.float64)
    rel[:3, 3] = torch.tensor([-0.5, 0.0, 1.0])  # source behind the reference: b_z > 0
    rel[:3, :3] = torch.as_tensor(rotation(np.array([0.0, 1.0, 0.0]), math.radians(-100)))
    pix = torch.tensor([[31.5, 23.5]], dtype=torch.float64)
    lines = G.epipolar_lines(pix, K, K, rel, H, W)
    lo, hi = torch.tensor([-100.0], dtype=torch.float64), torch.tensor([100.0], dtype=torch.float64)
    lam = G.lam_from_depth(torch.tensor([1e6], dtype=torch.float64), lines, K, lo, hi)
    # The point is behind the source: it passed the far end of the segment.
    _, z = G.match_from_depth(torch.tensor([1e6], dtype=torch.float64), lines.ray, lines.t, K)
    assert float(z) < 0 and float(lines.ray[0, 2]) < 0
    assert torch.equal(lam, hi)


def test_scene_scale_is_equivariant_and_distance_is_eq8():
    rng = np.random.default_rng(9)
    _, _, T0, T1 = make_rig(rng, baseline=2.5)
    T = torch.as_tensor(np.stack([T0, T1]))
    assert torch.allclose(G.scene_scale(T), torch.tensor(2.5, dtype=torch.float64))
    Ts = T.clone()
    Ts[:, :3, 3] *= 1e3
    assert torch.allclose(G.scene_scale(Ts), G.scene_scale(T) * 1e3)
    rel = G.relative_pose(T[0], T[1])
    R, t = rel[:3, :3].numpy(), rel[:3, 3].numpy()
    want = math.sqrt(np.linalg.norm(t) + 2 / 3 * np.trace(np.eye(3) - R))
    assert math.isclose(float(G.relative_pose_distance(rel)), want, rel_tol=1e-12)


def test_fuse_inverse_depth():
    d = torch.tensor([[1.0, 2.0], [4.0, 8.0]])
    w = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    fused = G.fuse_inverse_depth(d, w)
    assert torch.allclose(fused, torch.tensor([1 / ((1 + 0.25) / 2), 1 / ((0.5 + 0.125) / 2)]))


def test_point_rays_are_unit_and_consistent():
    rng = np.random.default_rng(10)
    K0, _K1, T0, T1 = to_t(*make_rig(rng))
    pix = torch.as_tensor(random_pixels(rng, 20))
    depth = torch.full((20,), 4.0, dtype=torch.float64)
    ref_T_src = G.relative_pose(T1, T0)
    r0, ri = G.point_rays(pix, depth, K0, ref_T_src)
    assert torch.allclose(r0.norm(dim=-1), torch.ones(20, dtype=torch.float64))
    X = G.unproject(pix, depth, K0)
    C = G.inverse_pose(ref_T_src)  # src_T_ref
    C_ref = -(C[:3, :3].T @ C[:3, 3])
    expect = (X - C_ref) / (X - C_ref).norm(dim=-1, keepdim=True)
    assert torch.allclose(ri, expect)


def _plane_depth(normal: np.ndarray, offset: float, K: np.ndarray, h: int, w: int) -> np.ndarray:
    """Brute-force z-depth of the plane ``normal . X = offset`` seen by camera K (float64)."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1
    return offset / (rays @ normal)


def _angles_deg(a: torch.Tensor, b: np.ndarray) -> np.ndarray:
    cos = np.clip((a.double().numpy() * b).sum(-1), -1, 1)
    return np.degrees(np.arccos(cos))


def test_smallest_eigenvector_closed_form_matches_eigh():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(500, 3, 3))
    C = A @ A.transpose(0, 2, 1)
    C[:100] *= np.array([1.0, 1.0, 1e-7])[None, :, None] * np.array([1.0, 1.0, 1e-7])[None]  # flat
    C[100:110] = np.diag([3.0, 2.0, 1.0])  # already diagonal
    evals, evecs = np.linalg.eigh(C)
    c = torch.from_numpy(C)
    tri = torch.stack([c[:, 0, 0], c[:, 0, 1], c[:, 0, 2], c[:, 1, 1], c[:, 1, 2], c[:, 2, 2]])
    got_vals, got_vec = G._smallest_eigenvector_sym3(tri)
    np.testing.assert_allclose(got_vals.T.numpy(), evals, atol=1e-9 * np.abs(evals).max())
    np.testing.assert_allclose(np.abs((got_vec.numpy() * evecs[..., 0]).sum(-1)), 1.0, atol=1e-9)


def test_plane_fit_normals_recover_a_noisy_slanted_plane():
    rng = np.random.default_rng(4)
    K = np.array([[80.0, 0, 31.5], [0, 80, 23.5], [0, 0, 1]])
    normal = np.array([0.4, -0.3, -1.0])
    normal /= np.linalg.norm(normal)
    depth = _plane_depth(normal, -3.0, K, H, W)  # facing the camera: n . ray < 0
    noisy = depth * (1 + 0.01 * rng.normal(size=depth.shape))
    fit = G.plane_fit_normals(torch.from_numpy(noisy), torch.from_numpy(K))
    diff = G.depth_normals(torch.from_numpy(noisy), torch.from_numpy(K))
    assert fit.shape == (H, W, 3) and fit.dtype == torch.float64
    inner = (slice(10, -10), slice(10, -10))
    err_fit, err_diff = _angles_deg(fit[inner], normal), _angles_deg(diff[inner], normal)
    assert np.median(err_fit) < 3.0, np.median(err_fit)  # the window averages the noise
    assert np.median(err_diff) > 5 * np.median(err_fit)  # central differences do not
    exact = G.plane_fit_normals(torch.from_numpy(depth), torch.from_numpy(K))
    assert _angles_deg(exact, normal).max() < 1e-4  # no noise: the plane itself, edges included


def test_plane_fit_normals_keep_each_side_of_a_depth_edge():
    K = np.array([[80.0, 0, 31.5], [0, 80, 23.5], [0, 0, 1]])
    slant = np.array([0.5, 0.0, -1.0]) / np.linalg.norm([0.5, 0.0, -1.0])
    depth = np.where(
        np.arange(W)[None, :] < W // 2,
        np.full((H, W), 2.0),
        _plane_depth(slant, -2.0 * 3, K, H, W),  # far behind, slanted
    )
    fit = G.plane_fit_normals(torch.from_numpy(depth), torch.from_numpy(K))
    left, right = fit[:, : W // 2], fit[:, W // 2 :]
    assert _angles_deg(left, np.array([0.0, 0.0, -1.0])).max() < 1e-6
    assert _angles_deg(right, slant).max() < 1e-4
    diff = G.depth_normals(torch.from_numpy(depth), torch.from_numpy(K))
    assert _angles_deg(diff[:, W // 2 - 1 : W // 2 + 1], slant).min() > 10  # blends the edge


def test_plane_fit_normals_scale_rows_and_invalid_pixels():
    rng = np.random.default_rng(5)
    K = torch.tensor([[60.0, 0, 31.5], [0, 60, 23.5], [0, 0, 1]], dtype=torch.float64)
    depth = torch.from_numpy(2 + rng.uniform(0, 0.05, size=(H, W)))
    depth[5:9, 20:30] = 0  # unknown
    depth[30, 40] = float("nan")  # not a depth: treated as unknown
    base = G.plane_fit_normals(depth, K)
    assert torch.isfinite(base).all()
    assert torch.allclose(base.norm(dim=-1), torch.ones(H, W, dtype=torch.float64))
    torch.testing.assert_close(G.plane_fit_normals(depth * 1e3, K), base, atol=1e-9, rtol=0)
    assert torch.equal(G.plane_fit_normals(depth, K, rows=7), base)
    assert G.plane_fit_normals(depth.float(), K.float()).dtype == torch.float32
    for bad in ({"window": 4}, {"window": 1}, {"step": 0}, {"rows": 0}, {"max_rel_depth": 0.0}):
        with pytest.raises(InputError, match=next(iter(bad))):
            G.plane_fit_normals(depth, K, **bad)
    with pytest.raises(InputError, match="depth"):
        G.plane_fit_normals(depth[None], K)
