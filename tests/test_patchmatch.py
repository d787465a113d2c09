"""The PatchMatch refinement against analytically rendered planes and brute-force oracles."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from gdmvs import estimate_depth
from gdmvs import geometry as G
from gdmvs.errors import InputError, InputTypeError
from gdmvs.patchmatch import (
    PatchMatchConfig,
    _geometric_costs,
    _plane_median,
    _prepare,
    _source_costs,
    geometric_consistency_pass,
    occluded_in_all,
    patchmatch_refine,
    plane_costs,
    plane_depth_at,
    small_segments,
)

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
# Sources around the reference (world = reference camera): baselines of 0.3-0.4
# at a depth of about 2, so that 0.1% of depth is about 0.02-0.07 pixels.
OFFSETS = [(0.0, 0.0, 0.0), (-0.4, 0.05, 0.0), (0.3, -0.12, 0.05), (0.1, 0.3, -0.05)]


def plane_scene(normal, offset, H=96, W=128, views=3, texture=True, seed=0, offsets=OFFSETS):
    """Views of the textured plane ``n . X = offset`` (reference camera frame), rendered exactly.

    Each pixel's ray is intersected with the plane in float64 and the plane's
    texture (a smooth random colour field over plane coordinates) is read
    there, so every view agrees on the surface to rounding: an oracle that
    shares no code with the refinement's homographies.

    Returns:
        ``(images (V, 3, H, W), K (V, 3, 3), poses (V, 4, 4), depth (H, W))``.
    """
    g = torch.Generator().manual_seed(seed)
    tex = torch.rand(1, 3, 48, 48, generator=g, dtype=torch.float64)
    tex = F.interpolate(tex, size=(384, 384), mode="bicubic", align_corners=True).clamp(0, 1)
    if not texture:
        tex = torch.full_like(tex, 0.5)
    f = 100.0
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]], dtype=torch.float64)
    K = K.expand(views, 3, 3).clone()
    poses = torch.eye(4, dtype=torch.float64).repeat(views, 1, 1)
    for v in range(views):
        poses[v, :3, 3] = torch.tensor(offsets[v], dtype=torch.float64)
    n = torch.tensor(normal, dtype=torch.float64)
    n = n / n.norm()
    a = torch.linalg.cross(n, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    a = a / a.norm()
    b = torch.linalg.cross(n, a)
    images = []
    depth = None
    for v in range(views):
        rays = G.unproject(
            G.pixel_grid(H, W, torch.float64), torch.ones(H * W, dtype=torch.float64), K[v]
        )
        R, t = poses[v, :3, :3], poses[v, :3, 3]
        centre = -R.T @ t
        dirs = rays @ R  # world directions, unit camera z
        lam = (offset - n @ centre) / (dirs @ n)
        X = centre + lam[:, None] * dirs
        uv = torch.stack([X @ a, X @ b], -1) / 1.5
        val = F.grid_sample(tex, uv[None, None].clamp(-1, 1), align_corners=True)[0, :, 0]
        images.append(val.reshape(3, H, W).float())
        if v == 0:
            depth = lam.reshape(H, W).float()  # z-depth: the rays have unit z
    assert depth is not None
    return torch.stack(images), K.float(), poses.float(), depth


def interior(x: torch.Tensor, margin: int = 12) -> torch.Tensor:
    return x[margin:-margin, margin:-margin]


PLANES = {"fronto-parallel": ((0.0, 0.0, -1.0), -2.0), "slanted": ((0.35, -0.25, -1.0), -2.0)}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("plane", sorted(PLANES))
def test_textured_plane_recovered_from_a_seed_20_percent_off(plane, device):
    images, K, poses, gt = plane_scene(*PLANES[plane])
    cfg = PatchMatchConfig(iters=(3, 3), prior_weight=0.0)
    res = patchmatch_refine(
        images.to(device), K.to(device), poses.to(device), (1.2 * gt).to(device), config=cfg
    )
    rel = interior((res.depth.cpu() / gt - 1).abs())
    assert float(rel.median()) < 1e-3
    assert float((rel < 1e-2).float().mean()) > 0.9
    # The normals are the plane's (camera frame, facing the camera).
    n = torch.tensor(PLANES[plane][0])
    n = n / n.norm()
    angle = torch.rad2deg(torch.acos((interior(res.normals.cpu()) @ n).clamp(-1, 1)))
    assert float(angle.median()) < 2.0
    assert float(interior(res.matched).float().mean()) > 0.95


def test_propagation_from_the_best_neighbours_only():
    from gdmvs.patchmatch import _NEIGHBOURS, _neighbour, _prepare, _propagation_sources, _State

    images, K, poses, gt = plane_scene((0.3, -0.2, 1.0), 2.2)
    # Fewer candidates per pixel still recover the plane from a seed 20% off.
    cfg = PatchMatchConfig(iters=(3, 3), prior_weight=0.0, propagate_best=2)
    res = patchmatch_refine(images, K, poses, 1.2 * gt, config=cfg)
    assert float(interior((res.depth / gt - 1).abs()).median()) < 1e-3
    # The neighbours taken are those whose own planes cost least (a brute-force check).
    P = poses @ G.inverse_pose(poses[:1])
    src_T_ref = P[1:].clone()
    sc = _prepare(images, K, src_T_ref, gt, torch.ones_like(gt), PatchMatchConfig(), None)
    state = _State(
        sc, [(sc.prior_inv, torch.tensor([0.0, 0.0, -1.0]).expand(len(sc.order), 3))], cfg
    )
    state.cost = torch.rand(len(sc.order), generator=torch.Generator().manual_seed(0))
    px = slice(0, 50)
    chosen = torch.stack(_propagation_sources(state, px, 3))  # (3, P)
    near = torch.stack([_neighbour(sc, px, du, dv) for du, dv in _NEIGHBOURS])
    for p in range(50):
        want = sorted(near[:, p].tolist(), key=lambda j: float(state.cost[j]))[:3]
        assert sorted(chosen[:, p].tolist()) == sorted(want)
    assert len(_propagation_sources(state, px, 8)) == 8


def test_subpixel_step_moves_a_close_seed_onto_the_plane():
    # 1% of depth is about 0.2 px of disparity here: inside the parabola's half pixel.
    images, K, poses, depth = plane_scene((0.0, 0.0, 1.0), 2.0)
    base = PatchMatchConfig(iters=(0,), prior_weight=0.0, fill_occluded=False, weak_match_cost=2.0)
    errors = {}
    for sub in (0.0, 0.5):
        res = patchmatch_refine(
            images, K, poses, depth * 1.01, config=base.replace(subpixel_px=sub)
        )
        errors[sub] = float(interior((res.depth / depth - 1).abs()).median())
    assert abs(errors[0.0] - 0.01) < 1e-5  # no iterations, no step: the seed
    assert errors[0.5] < 1e-3, errors


def test_homographies_match_the_renderer():
    """At the true plane every source sees the same texture: 1 - NCC is ~0 in each."""
    images, K, poses, gt = plane_scene(*PLANES["slanted"], views=4)
    cfg = PatchMatchConfig(outside_cost=2.0)  # a source that does not see a plane: cost 2
    sc = _prepare(images, K, poses[1:], gt, torch.ones_like(gt), cfg)
    n = torch.tensor(PLANES["slanted"][0])
    n = (n / n.norm()).expand(len(sc.order), 3)
    inv = 1.0 / gt.reshape(-1)[sc.order]
    costs = _source_costs(sc, slice(0, len(sc.order)), inv, n)  # (S, N)
    seen = costs < 2
    assert float(costs[seen].median()) < 0.01
    # A plane 5% off is clearly worse in every source that sees both.
    off = _source_costs(sc, slice(0, len(sc.order)), inv / 1.05, n)
    both = seen & (off < 2)
    assert float((off[both] > costs[both]).float().mean()) > 0.9


def test_window_patterns():
    from gdmvs.patchmatch import _window_offsets

    cpu = torch.device("cpu")
    chk = _window_offsets(PatchMatchConfig(), cpu)  # the default: a 7 x 7 checkerboard
    assert len(chk) == PatchMatchConfig().window_samples == 25
    assert bool((chk.sum(-1) % 2 == 0).all()) and int(chk.abs().max()) == 3
    assert [0, 0] in chk.tolist()
    grid = _window_offsets(PatchMatchConfig(window_pattern="grid"), cpu)
    assert len(grid) == 49 and set(map(tuple, chk.tolist())) < set(map(tuple, grid.tolist()))
    # With an even step every offset's sum is even: the patterns are the same window.
    sparse = {"window_radius": 4, "window_step": 2}
    a = _window_offsets(PatchMatchConfig(**sparse, window_pattern="grid"), cpu)
    b = _window_offsets(PatchMatchConfig(**sparse), cpu)
    assert torch.equal(a, b) and len(a) == 25


@pytest.mark.parametrize(
    "window",
    [(4, 2, 0.2, "grid"), (3, 1, 0.2, "checkerboard"), (3, 1, 0.2, "grid"), (2, 1, 0.0, "grid")],
)
def test_window_ncc_matches_float64_brute_force(window):
    """The stored float16 windows give the bilateral-weighted NCC of float64 arithmetic.

    Identity cameras (no baseline: every plane maps a pixel to itself), so the
    source's window is read at the reference's own pixels; the oracle is the
    weighted NCC over ``F.unfold`` windows in float64, sharing no code with
    :func:`_reference_windows`. A brighter, low-contrast source (``0.2 I + 0.7``)
    has the same NCC as the reference itself: the rounding of the stored windows,
    were it to let that source's mean leak into the covariance, would cost
    up to 5e-3 there (measured with the correction removed).
    """
    radius, step, sigma_color, pattern = window
    cfg = PatchMatchConfig(
        window_radius=radius, window_step=step, sigma_color=sigma_color, window_pattern=pattern
    )
    g = torch.Generator().manual_seed(3)
    H, W = 20, 24
    ref = F.interpolate(torch.rand(1, 3, 10, 12, generator=g), size=(H, W), mode="bilinear")[0]
    other = torch.rand(3, H, W, generator=g)
    images = torch.stack([ref, 0.2 * ref + 0.7, other])
    K = torch.tensor([[30.0, 0, W / 2], [0, 30, H / 2], [0, 0, 1]]).expand(3, 3, 3)
    sc = _prepare(images, K, torch.eye(4).repeat(2, 1, 1), torch.ones(H, W), torch.ones(H, W), cfg)
    N = H * W
    costs = _source_costs(sc, slice(0, N), torch.ones(N), torch.tensor([0.0, 0, -1]).expand(N, 3))
    # The oracle, in raster order.
    grey = (0.299 * images[:, 0] + 0.587 * images[:, 1] + 0.114 * images[:, 2]).double()
    pad = F.pad(grey[:, None], (radius,) * 4, mode="replicate")
    win = F.unfold(pad, 2 * radius + 1)  # (V, (2r+1)^2, N), row-major window
    d = torch.arange(-radius, radius + 1, dtype=torch.float64)
    dv, du = torch.meshgrid(d, d, indexing="ij")
    keep = (dv % step == 0) & (du % step == 0)
    if pattern == "checkerboard":
        keep &= (du + dv) % 2 == 0
    keep = keep.reshape(-1)
    assert int(keep.sum()) == cfg.window_samples
    win = win[:, keep]  # (V, n, N)
    d2 = (du**2 + dv**2).reshape(-1, 1)[keep]
    logw = -d2 / (2 * cfg.sigma_space**2)
    if sigma_color > 0:
        logw = logw - (win[0] - grey[0].reshape(1, -1)) ** 2 / (2 * sigma_color**2)
    w = torch.softmax(logw.expand(-1, N), dim=0)
    mean = (w * win).sum(1, keepdim=True)
    dev = win - mean
    var = (w * dev**2).sum(1)
    ncc = (w * dev[0] * dev[1:]).sum(1) / (var[0] * var[1:]).sqrt()  # (S, N)
    textured = var[0].sqrt() >= cfg.min_texture
    # The border's centres may round to just outside the source (cost 2): left out.
    textured &= F.pad(torch.ones(H - 2, W - 2, dtype=torch.bool), (1, 1, 1, 1)).reshape(-1)
    got = costs[:, sc.pos].double()  # raster order
    assert bool(textured.float().mean() > 0.7)
    err = (got - (1 - ncc))[:, textured].abs()
    assert float(err.max()) < 2e-3, float(err.max())
    assert float(err.mean()) < 2e-4, float(err.mean())
    copy = got[0, textured].abs()  # 1 - NCC of the affine copy: 0 but for rounding
    assert float(copy.max()) < 1e-3 and float(copy.mean()) < 1e-4, (copy.max(), copy.mean())


def test_the_state_keeps_each_planes_source_costs():
    """The per-source costs the state keeps for its planes (scored once, when taken)
    are those of the planes it ends with, after propagation, perturbations and
    random planes at two levels."""
    from gdmvs.patchmatch import _iterate, _State

    images, K, poses, gt = plane_scene(*PLANES["slanted"], H=48, W=64)
    cfg = PatchMatchConfig(chunk_pixels=500)
    sc = _prepare(images, K, poses[1:], 1.1 * gt, torch.ones_like(gt), cfg)
    state = _State(sc, [(sc.prior_inv, torch.tensor([0.0, 0, -1]).expand(len(sc.order), 3))], cfg)
    _iterate(state, 2, cfg, torch.Generator().manual_seed(0), coarsest=True, finest=False)
    fresh = _source_costs(sc, slice(0, len(sc.order)), state.inv, state.normal)
    assert torch.allclose(state.per_source, fresh, rtol=0, atol=1e-5)


def agree(a: torch.Tensor, b: torch.Tensor, tol: float = 1e-4) -> float:
    """Share of pixels whose depths agree to ``tol`` relative."""
    return float(((a / b - 1).abs() < tol).float().mean())


def equivariant(a: torch.Tensor, b: torch.Tensor) -> bool:
    """The documented form of the refinement's equivariances (docs/design.md).

    A pixel whose candidates tie within float32 rounding may take another path
    (2-5% of the pixels on the textured planes below, each landing on an
    equally good plane), so: the median differs by less than 1e-6, 95% of
    the pixels by less than 1e-4 and 99% by less than 1%. A true error (a
    unit taken for another, a scale missed) moves every pixel.
    """
    rel = (a / b - 1).abs()
    return bool(rel.median() < 1e-6) and agree(a, b) > 0.95 and agree(a, b, 1e-2) > 0.99


def test_scaling_the_translations_scales_the_depth():
    """Equivariant up to rounding (:func:`equivariant`)."""
    images, K, poses, gt = plane_scene(*PLANES["slanted"])
    cfg = PatchMatchConfig()
    seed = 1.1 * gt
    base = patchmatch_refine(images, K, poses, seed, config=cfg).depth
    for s in (1e-3, 1e3):
        P = poses.clone()
        P[:, :3, 3] *= s
        depth = patchmatch_refine(images, K, P, s * seed, config=cfg).depth
        assert equivariant(depth, s * base), (s, agree(depth, s * base))


def test_permuting_the_sources_changes_nothing():
    images, K, poses, gt = plane_scene(*PLANES["slanted"], views=4)
    cfg = PatchMatchConfig(iters=(2, 1))
    seed = 0.9 * gt
    a = patchmatch_refine(images, K, poses, seed, config=cfg)
    order = [0, 3, 1, 2]
    b = patchmatch_refine(images[order], K[order], poses[order], seed, config=cfg)
    assert equivariant(a.depth, b.depth), agree(a.depth, b.depth)


def test_chunked_equals_unchunked():
    images, K, poses, gt = plane_scene(*PLANES["slanted"], H=48, W=64)
    cfg = PatchMatchConfig(iters=(1, 1))
    whole = patchmatch_refine(images, K, poses, 1.1 * gt, config=cfg)
    chunked = patchmatch_refine(images, K, poses, 1.1 * gt, config=cfg.replace(chunk_pixels=97))
    assert torch.allclose(whole.depth, chunked.depth, rtol=1e-6, atol=0)
    assert torch.allclose(whole.normals, chunked.normals, rtol=0, atol=1e-6)
    assert torch.equal(whole.matched, chunked.matched)


def test_weak_texture_keeps_the_seed():
    """A textureless plane gives no photometric evidence: the seed stays, exactly."""
    images, K, poses, gt = plane_scene(*PLANES["fronto-parallel"], texture=False)
    seed = 1.2 * gt
    res = patchmatch_refine(images, K, poses, seed, config=PatchMatchConfig(iters=(2, 1)))
    assert not bool(res.matched.any())
    assert torch.allclose(res.depth, seed, rtol=1e-6, atol=0)
    assert bool((res.cost == 1).all())


def test_colour_only_texture_is_matched_at_the_coarse_levels_and_kept():
    """A texture of colour alone (constant luma): coarse colour levels match it, the prior keeps it.

    The grey finest level sees no texture there, so only the prior decides;
    with ``coarse_prior_cost`` the prior is the coarse colour match, without
    it (or without ``colour_coarse``) the network's seed comes back.
    """
    images, K, poses, gt = plane_scene(*PLANES["slanted"])
    luma = 0.299 * images[:, 0] + 0.587 * images[:, 1] + 0.114 * images[:, 2]
    iso = (0.5 + 0.5 * (images - luma[:, None])).clamp(0, 1)
    assert float((0.299 * iso[:, 0] + 0.587 * iso[:, 1] + 0.114 * iso[:, 2]).std()) < 1e-6
    seed = 1.2 * gt
    rows = {
        "default": PatchMatchConfig(),
        "grey": PatchMatchConfig(colour_coarse=False),
        "network_prior": PatchMatchConfig(coarse_prior_cost=0.0),
        "colour": PatchMatchConfig(colour=True),
    }
    err = {}
    for name, cfg in rows.items():
        res = patchmatch_refine(iso, K, poses, seed, config=cfg)
        rel = interior((res.depth / gt - 1).abs())
        err[name] = (float(rel.median()), float((rel < 1e-2).float().mean()))
        assert bool(res.matched.any()) == (name == "colour")  # matched: at the finest level
    assert err["default"][0] < 5e-3 and err["default"][1] > 0.7
    assert err["colour"][0] < 5e-3 and err["colour"][1] > 0.9
    assert err["grey"][0] > 0.15 and err["network_prior"][0] > 0.15


def test_coarse_prior_takes_the_coarse_plane_only_where_it_matched():
    from gdmvs.patchmatch import _coarse_prior, _prepare, _State

    images, K, poses, gt = plane_scene(*PLANES["slanted"], H=48, W=64)
    P = poses @ G.inverse_pose(poses[:1])
    cfg = PatchMatchConfig()
    coarse = _prepare(
        F.avg_pool2d(images, 2),
        G.scale_intrinsics(K, 0.5),
        P[1:],
        gt[::2, ::2],
        torch.ones(24, 32),
        cfg,
        None,
    )
    fine = _prepare(images, K, P[1:], 1.2 * gt, torch.ones_like(gt), cfg, None, False)
    state = _State(coarse, [(coarse.prior_inv, -F.normalize(coarse.rays, dim=-1))], cfg)
    state.photo = torch.linspace(0, 1, len(state.photo))  # cheaper towards the start
    coarse_inv = torch.rand(len(fine.order), generator=torch.Generator().manual_seed(0))
    out = _coarse_prior(state, fine, coarse_inv, 0.3)
    # Brute force over raster pixels: the coarse pixel (u // 2, v // 2) decides.
    for i in range(len(fine.order)):
        u, v = (int(x) for x in fine.uv[i])
        j = int(coarse.pos[(v // 2) * 32 + u // 2])
        use = bool(coarse.textured[j]) and float(state.photo[j]) < 0.3
        want = coarse_inv[i] if use else fine.prior_inv[i]
        assert float(out.prior_inv[i]) == float(want)
    assert torch.equal(out.prior_conf, fine.prior_conf)
    assert 0 < int((out.prior_inv == coarse_inv).sum()) < len(fine.order)


def plane_depths(normal, offset, K, poses, H, W) -> torch.Tensor:
    """``(V, H, W)`` z-depth of the plane ``n . X = offset`` (world frame) in each view, float64."""
    n = torch.tensor(normal, dtype=torch.float64)
    n = n / n.norm()
    out = []
    for v in range(len(K)):
        rays = G.unproject(
            G.pixel_grid(H, W, torch.float64), torch.ones(H * W, dtype=torch.float64), K[v].double()
        )
        R, t = poses[v, :3, :3].double(), poses[v, :3, 3].double()
        centre = -R.T @ t
        out.append(((offset - n @ centre) / ((rays @ R) @ n)).reshape(H, W))
    return torch.stack(out)


def test_geometric_cost_is_the_forward_backward_reprojection_error():
    """Against a float64 oracle: the source's depth read from the plane itself, not a map."""
    normal, offset = PLANES["slanted"]
    images, K, poses, gt = plane_scene(normal, offset, views=3)
    H, W = gt.shape
    truth = plane_depths(normal, offset, K, poses, H, W)
    cfg = PatchMatchConfig(geometric_max_px=50.0)
    sc = _prepare(images, K, poses[1:], gt, torch.ones_like(gt), cfg, truth[1:].float())
    assert sc.geo is not None
    every = slice(0, len(sc.order))
    inv_true = 1.0 / truth[0].reshape(-1)[sc.order]
    on = _geometric_costs(sc, sc.geo, every, inv_true.float()) / cfg.geometric_weight
    inside = on < cfg.geometric_max_px
    assert float(inside.float().mean()) > 0.6 and float(on[inside].median()) < 0.01
    # 4% nearer: the oracle's round trip, in float64.
    inv = inv_true * 1.04
    X = sc.rays[every].double() / inv[:, None]
    n = torch.tensor(normal, dtype=torch.float64)
    n = n / n.norm()
    for s in range(2):
        R, t = poses[s + 1, :3, :3].double(), poses[s + 1, :3, 3].double()
        Ks = K[s + 1].double()
        q = (X @ R.T + t) @ Ks.T
        uv = q[:, :2] / q[:, 2:]
        ray_s = torch.cat([uv, torch.ones_like(uv[:, :1])], -1) @ torch.linalg.inv(Ks).T
        centre = -R.T @ t
        d = (offset - n @ centre) / ((ray_s @ R) @ n)  # the plane's depth at that source point
        back = (ray_s * d[:, None] - t) @ R  # R^T (X_s - t): reference frame
        p = back @ K[0].double().T
        want = (p[:, :2] / p[:, 2:] - sc.uv[every].double()).norm(dim=-1)
        got = _geometric_costs(sc, sc.geo, every, inv.float())[s] / cfg.geometric_weight
        ok = inside[s] & (got < cfg.geometric_max_px)
        assert float(ok.float().mean()) > 0.5 and float(want[ok].median()) > 0.3
        assert float((got[ok] - want[ok]).abs().max()) < 0.02


@pytest.mark.parametrize("outside_cost", [0.5, 1.25])
def test_a_source_that_does_not_see_a_plane_costs_outside_cost(outside_cost):
    """Which source sees a plane's point, from a float64 projection: there the cost is
    the match's (1 - NCC plus the geometric term), elsewhere exactly ``outside_cost``."""
    normal, offset = PLANES["slanted"]
    images, K, poses, gt = plane_scene(normal, offset, views=3)
    H, W = gt.shape
    truth = plane_depths(normal, offset, K, poses, H, W)
    costs = {}
    for value in (outside_cost, 2.0):
        cfg = PatchMatchConfig(outside_cost=value)
        sc = _prepare(images, K, poses[1:], gt, torch.ones_like(gt), cfg, truth[1:].float())
        every = slice(0, len(sc.order))
        # Nearer than the plane: the points of many pixels leave a source's image.
        inv = 1.5 / gt.reshape(-1)[sc.order]
        normals = torch.tensor(normal).expand(len(inv), 3) / torch.tensor(normal).norm()
        costs[value] = _source_costs(sc, every, inv, normals)
    X = sc.rays.double() / inv.double()[:, None]
    for s in range(2):
        R, t, Ks = poses[s + 1, :3, :3].double(), poses[s + 1, :3, 3].double(), K[s + 1].double()
        q = (X @ R.T + t) @ Ks.T
        u, v = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
        margin = torch.minimum(torch.minimum(u, W - 1 - u), torch.minimum(v, H - 1 - v))
        seen = (q[:, 2] > 0) & (margin > 1e-3)
        unseen = (q[:, 2] <= 0) | (margin < -1e-3)
        assert 0.1 < float(unseen.float().mean()) < 0.9  # both kinds are tested
        assert bool((costs[outside_cost][s][unseen] == outside_cost).all())
        assert bool((costs[2.0][s][unseen] == 2.0).all())
        # Where the source sees it: the same cost whatever outside_cost is, a
        # match's 1 - NCC (in [0, 2]) plus the geometric term (> 0 off the plane).
        got = costs[outside_cost][s][seen]
        assert torch.equal(got, costs[2.0][s][seen])
        assert float(got.min()) > 0.0 and float(got.median()) != outside_cost


def test_plane_costs_score_the_true_planes_and_name_bad_input():
    """In the scene's own units (poses scaled 1000x): the true planes cost ~0 where a
    source sees them and outside_cost where it does not; 5% nearer costs more."""
    normal, offset = PLANES["slanted"]
    images, K, poses, gt = plane_scene(normal, offset, views=3)
    H, W = gt.shape
    n = (torch.tensor(normal) / torch.tensor(normal).norm()).expand(H, W, 3)
    scaled = poses.clone()
    scaled[:, :3, 3] *= 1000.0
    costs = plane_costs(images, K, scaled, 1000.0 * gt, n)
    assert costs.shape == (2, H, W)
    pts = G.unproject(G.pixel_grid(H, W, torch.float64), gt.double().reshape(-1), K[0].double())
    for s in range(2):
        uv = G.project(G.transform_points(poses[s + 1].double(), pts), K[s + 1].double())
        lo = torch.minimum(uv[:, 0], uv[:, 1])
        hi = torch.maximum(uv[:, 0] - (W - 1), uv[:, 1] - (H - 1))
        seen = ((lo > 0.01) & (hi < -0.01)).reshape(H, W)
        unseen = ((lo < -0.01) | (hi > 0.01)).reshape(H, W)
        assert 0.05 < float(unseen.float().mean()) < 0.95  # both kinds occur
        assert float(costs[s][seen].median()) < 0.01
        assert bool((costs[s][unseen] == 0.5).all())
    off = plane_costs(images, K, scaled, 1000.0 * gt / 1.05, n)
    both = (costs != 0.5) & (off != 0.5)
    assert float((off[both] > costs[both]).float().mean()) > 0.9
    with pytest.raises(InputError, match="normals"):
        plane_costs(images, K, poses, gt, n[:-1])
    with pytest.raises(InputError, match="depth"):
        plane_costs(images, K, poses, -gt, n)


def test_small_segments_are_opencvs_speckles_on_a_rectified_pair():
    """A disparity map (rate 1) against cv2.filterSpeckles, invalid pixels included."""
    import cv2
    import numpy as np

    g = torch.Generator().manual_seed(0)
    H, W = 60, 80
    for max_size, max_px in ((25, 1), (60, 2), (5, 0)):
        blocks = torch.randint(0, 6, (H // 4, W // 5), generator=g) * 3
        disp = blocks.repeat_interleave(4, 0).repeat_interleave(5, 1)
        disp = disp + torch.randint(0, 2, (H, W), generator=g)  # steps of 1 px inside blocks
        invalid = torch.rand(H, W, generator=g) < 0.05
        ours = small_segments(disp.float(), torch.ones(H, W), ~invalid, max_px, max_size)
        d16 = disp.numpy().astype(np.int16)
        d16[invalid.numpy()] = -1
        theirs = d16.copy()
        cv2.filterSpeckles(theirs, -1, max_size, max_px)
        want = torch.from_numpy((theirs == -1) & (d16 != -1))
        assert 0.01 < float(want.float().mean()) < 0.95  # both kinds of segment occur
        assert torch.equal(ours, want)


def test_small_segments_keep_a_slanted_plane_whole_and_find_an_island_on_it():
    normal, offset = PLANES["slanted"]
    H, W = 48, 64
    f = 100.0
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    inv = 1.0 / plane_depths(normal, offset, K[None], torch.eye(4)[None], H, W)[0].float()
    rays = G.unproject(G.pixel_grid(H, W), torch.ones(H * W), K).reshape(H, W, 3)
    n = torch.tensor(normal) / torch.tensor(normal).norm()
    normals = n.expand(H, W, 3)
    # The matches step by 3-6 px from pixel to pixel: a steep, wide-baseline surface.
    rate = torch.full((H, W), 3.0 / float((inv[:, 1:] - inv[:, :-1]).abs().min()))
    island = torch.zeros(H, W, dtype=torch.bool)
    island[20:24, 30:35] = True
    inv = torch.where(island, inv * 1.3, inv)
    valid = torch.ones(H, W, dtype=torch.bool)
    found = small_segments(inv, rate, valid, 1.0, 100, normals, rays)
    assert torch.equal(found, island)
    # Compared as depths, without the planes, the surface falls apart into speckles.
    assert float(small_segments(inv, rate, valid, 1.0, 100).float().mean()) > 0.9


def test_an_island_the_search_cannot_fix_is_removed_and_filled():
    """An untextured patch keeps its seed (the prior alone decides there): a wrong seed
    there is a speckle, filled from the plane around it; without the filter it stays."""
    images, K, poses, gt = plane_scene(*PLANES["slanted"], H=64, W=80)
    images[0, :, 26:39, 34:47] = 0.5  # 13 x 13: the 7 x 7 windows of its middle 7 x 7 are flat
    seed = gt.clone()
    seed[26:39, 34:47] = gt[26:39, 34:47] / 1.3  # nearer: seen by the sources, not occluded
    patch = (slice(29, 36), slice(37, 44))
    # One level: no coarser view of the patch; no plane median, which would vote
    # the patch's border pixels back onto the plane around it.
    cfg = PatchMatchConfig(iters=(2,), median_passes=0, median_between=False)
    res = patchmatch_refine(images, K, poses, seed, config=cfg)
    kept = patchmatch_refine(images, K, poses, seed, config=cfg.replace(speckle_size=0))
    rel = (res.depth[patch] / gt[patch] - 1).abs()
    assert float(rel.max()) < 0.08  # the plane of a pixel up to 4 px away, continued
    assert float((kept.depth[patch] / gt[patch] - 1).abs().min()) > 0.2
    assert bool(res.speckle[patch].all()) and not bool(res.matched[patch].any())
    assert not bool(kept.speckle.any())


def test_geometric_pass_follows_the_sources_depth():
    """Sources whose depth says the surface is 3% farther pull the reference there."""
    normal, offset = PLANES["fronto-parallel"]
    images, K, poses, gt = plane_scene(normal, offset, H=64, W=80, views=3)
    depths = plane_depths(normal, offset, K, poses, 64, 80).float()
    wrong = depths.clone()
    wrong[1:] *= 1.03
    sources = [[1, 2], [0, 2], [0, 1]]
    strong = PatchMatchConfig(
        prior_weight=0.0, geometric_weight=5.0, geometric_max_px=20.0, geometric_iters=(4,)
    )
    pulled = geometric_consistency_pass(images, K, poses, wrong, sources, config=strong, views=[0])
    kept = geometric_consistency_pass(
        images, K, poses, wrong, sources, config=strong.replace(geometric_weight=0.0), views=[0]
    )
    assert float(interior(kept[0].depth / gt - 1).abs().median()) < 2e-3  # the photometry
    assert float(interior(pulled[0].depth / gt - 1).median()) > 0.015  # the geometry


def test_geometric_pass_is_order_free_scale_equivariant_and_checked():
    normal, offset = PLANES["slanted"]
    images, K, poses, gt = plane_scene(normal, offset, H=48, W=64, views=3)
    depths = (plane_depths(normal, offset, K, poses, 48, 64) * 1.02).float()
    sources = [[1, 2], [2, 0], [0, 1]]
    cfg = PatchMatchConfig()
    a = geometric_consistency_pass(images, K, poses, depths, sources, config=cfg, views=[0, 1])
    b = geometric_consistency_pass(images, K, poses, depths, sources, config=cfg, views=[1, 0])
    assert list(a) == [0, 1] and list(b) == [1, 0]
    for v in (0, 1):
        assert torch.equal(a[v].depth, b[v].depth)
    idx = [1, 2, 0]
    by_hand = patchmatch_refine(
        images[idx], K[idx], poses[idx], depths[1], None, cfg.replace(iters=cfg.geometric_iters),
        source_depths=depths[[2, 0]],
    )  # fmt: skip
    assert torch.equal(by_hand.depth, a[1].depth)
    P = poses.clone()
    P[:, :3, 3] *= 1e3
    big = geometric_consistency_pass(images, K, P, 1e3 * depths, sources, config=cfg, views=[0])
    assert agree(big[0].depth, 1e3 * a[0].depth) > 0.99
    with pytest.raises(InputError, match="sources"):
        geometric_consistency_pass(images, K, poses, depths, [[0, 1], [0], [0]], views=[0])
    with pytest.raises(InputError, match="sources"):
        geometric_consistency_pass(images, K, poses, depths, [[1]], views=[0])
    with pytest.raises(InputError, match="source_depths"):
        patchmatch_refine(images, K, poses, gt, source_depths=depths)
    with pytest.raises(InputError, match="geometric_iters"):
        PatchMatchConfig(geometric_iters=())


def test_plane_depth_at_matches_ray_plane_intersection():
    g = torch.Generator().manual_seed(1)
    n = F.normalize(torch.randn(50, 3, generator=g, dtype=torch.float64), dim=-1)
    r0 = torch.cat(
        [
            torch.rand(50, 2, generator=g, dtype=torch.float64) - 0.5,
            torch.ones(50, 1, dtype=torch.float64),
        ],
        -1,
    )
    r1 = torch.cat(
        [
            torch.rand(50, 2, generator=g, dtype=torch.float64) - 0.5,
            torch.ones(50, 1, dtype=torch.float64),
        ],
        -1,
    )
    inv = torch.rand(50, generator=g, dtype=torch.float64) + 0.2
    X0 = r0 / inv[:, None]  # the point on the first ray
    # Brute force: the plane n . X = n . X0 meets ray t r1 at t = (n . X0) / (n . r1); z = t.
    t = (n * X0).sum(-1) / (n * r1).sum(-1)
    assert torch.allclose(plane_depth_at(inv, n, r0, r1), 1.0 / t, rtol=1e-12)


def test_occlusion_test_matches_brute_force():
    g = torch.Generator().manual_seed(3)
    H, W = 12, 16
    K = torch.tensor([[20.0, 0, 7.5], [0, 20, 5.5], [0, 0, 1]], dtype=torch.float64).expand(3, 3, 3)
    poses = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    poses[1, :3, 3] = torch.tensor([-0.6, 0.1, 0.0])
    poses[2, :3, 3] = torch.tensor([0.5, -0.2, 0.1])
    depth = 2.0 + torch.rand(H, W, generator=g, dtype=torch.float64)
    depth[3:8, 4:10] = 1.0  # a box in front
    got = occluded_in_all(depth, K, poses, tol=0.02)
    X = G.unproject(G.pixel_grid(H, W, torch.float64), depth.reshape(-1), K[0])
    seen = torch.zeros(H * W, dtype=torch.bool)
    for s in (1, 2):
        Xs = G.transform_points(poses[s], X)
        uv = G.project(Xs, K[s]).round()
        for p in range(H * W):
            u, v, z = float(uv[p, 0]), float(uv[p, 1]), float(Xs[p, 2])
            if not (z > 0 and 0 <= u <= W - 1 and 0 <= v <= H - 1):
                continue
            same = (uv[:, 0] == u) & (uv[:, 1] == v) & (Xs[:, 2] > 0)
            if z <= float(Xs[same, 2].min()) * 1.02:
                seen[p] = True
    assert torch.equal(got, ~seen.reshape(H, W))
    assert bool(got.any()) and not bool(got.all())


def _rectified_row(W: int):
    """A 2-view rectified rig of width ``W``: a point at depth z lands ``10 / z`` px left."""
    K = torch.tensor([[20.0, 0, (W - 1) / 2], [0, 20, 1.5], [0, 0, 1]]).expand(2, 3, 3)
    poses = torch.eye(4).repeat(2, 1, 1)
    poses[1, 0, 3] = -0.5
    return K, poses


def test_nearest_kept_on_line_against_a_walk():
    """Along rows (a rectified pair) the pointer-jumping search is the plain walk exactly;
    along a slanted line it finds a kept pixel within a pixel of the line, or none."""
    from gdmvs.patchmatch import _nearest_kept_on_line

    g = torch.Generator().manual_seed(0)
    H, W = 16, 240
    keep = torch.rand(H, W, generator=g) < 0.01  # sparse: most answers lie far away
    keep[5] = False  # a row with none
    # Kept pixels only at the two ends: the middle columns have none within the
    # 32 pixels the search walks before it jumps (it skips the walk there).
    cols = torch.arange(W)
    ends = (torch.rand(H, W, generator=g) < 0.05) & ((cols < 4) | (cols >= 200))
    for mask in (keep, ends):
        todo = (~mask).reshape(-1).nonzero().squeeze(1)
        pix = G.pixel_grid(H, W)[todo]
        for sign in (1.0, -1.0):
            d = torch.tensor([sign, 0.0]).expand(len(todo), 2)
            got = _nearest_kept_on_line(pix, todo, d, mask)
            u, v = pix[:, 0].long(), pix[:, 1].long()
            want = torch.full_like(got, -1)
            for i in range(len(todo)):  # the walk, in plain Python
                x = int(u[i]) + int(sign)
                while 0 <= x < W:
                    if mask[v[i], x]:
                        want[i] = v[i] * W + x
                        break
                    x += int(sign)
            assert torch.equal(got, want)
            assert float((got >= 0).float().mean()) > 0.2
    todo = (~keep).reshape(-1).nonzero().squeeze(1)
    pix = G.pixel_grid(H, W)[todo]
    v = pix[:, 1].long()
    got = _nearest_kept_on_line(pix, todo, torch.tensor([1.0, 0.0]).expand(len(todo), 2), keep)
    assert bool((got[v == 5] == -1).all())
    # A slanted line: what it finds is kept, ahead of the pixel, and close to its line.
    d = torch.tensor([0.96, 0.28]).expand(len(todo), 2)
    got = _nearest_kept_on_line(pix, todo, d, keep)
    hit = got >= 0
    assert float(hit.float().mean()) > 0.2
    q = torch.stack([got[hit] % W, got[hit] // W], -1).float() - pix[hit]
    assert bool(keep.reshape(-1)[got[hit]].all())
    assert bool(((q * d[hit]).sum(-1) > 0).all())
    off_line = (q[:, 0] * d[0, 1] - q[:, 1] * d[0, 0]).abs()
    assert float(off_line.max()) < 1.5


def test_fill_by_blocks_against_brute_force():
    """Each pixel to fill takes the farthest done pixel of the smallest aligned block with one."""
    from gdmvs.patchmatch import _fill_by_blocks

    g = torch.Generator().manual_seed(3)
    for H, W, rate in ((13, 21, 0.02), (32, 32, 0.002), (5, 40, 0.05)):
        inv = torch.rand(H, W, generator=g) + 0.1
        done = torch.rand(H, W, generator=g) < rate
        done[H - 1, W - 1] = True  # at least one
        origin = torch.arange(H * W).reshape(H, W)
        got, got_origin = _fill_by_blocks(inv, done, origin)
        for v in range(H):
            for u in range(W):
                if done[v, u]:
                    assert got[v, u] == inv[v, u] and got_origin[v, u] == origin[v, u]
                    continue
                size = 2
                while True:  # the blocks of the pyramid: aligned, doubling
                    v0, u0 = v // size * size, u // size * size
                    block = (slice(v0, v0 + size), slice(u0, u0 + size))
                    if bool(done[block].any()):
                        far = torch.where(done[block], inv[block], torch.inf)
                        k = int(far.argmin())
                        vv, uu = v0 + k // far.shape[1], u0 + k % far.shape[1]
                        assert got[v, u] == inv[vv, uu] and got_origin[v, u] == vv * W + uu
                        break
                    size *= 2


def test_fill_of_pixels_far_from_any_kept_one():
    """Rows with no kept pixel: every pixel is filled, from a kept pixel, with its normal."""
    from gdmvs.patchmatch import _fill_from_background

    H, W = 64, 48
    K, poses = _rectified_row(W)
    inv = torch.full((H, W), 0.7)
    inv[2, 3], inv[60, 40] = 0.5, 0.25  # the two pixels kept: 58 rows apart
    keep = torch.zeros(H, W, dtype=torch.bool)
    keep[2, 3] = keep[60, 40] = True
    normal = torch.zeros(H, W, 3)
    normal[..., 2] = -1.0
    normal[2, 3] = torch.tensor([0.6, 0.0, -0.8])
    filled, normals, _ = _fill_from_background(inv, normal, keep, K, poses)
    assert bool(((filled == 0.5) | (filled == 0.25)).all())
    assert bool((filled[2] == 0.5).all()) and bool((filled[60] == 0.25).all())  # their own rows
    from_first = filled == 0.5
    assert torch.equal(normals[from_first], normal[2, 3].expand(int(from_first.sum()), 3))
    assert bool((normals[~from_first] == torch.tensor([0.0, 0.0, -1.0])).all())


def test_fill_takes_the_surface_behind_an_occluder():
    from gdmvs.patchmatch import _fill_from_background

    W = 40
    K, poses = _rectified_row(W)
    depth = torch.full((4, W), 2.0)
    depth[:, 25:] = 1.0  # a nearer step on the right
    keep = torch.ones(4, W, dtype=torch.bool)
    keep[:, 22:25] = False  # behind the step's left edge
    hole = torch.where(keep, 1.0 / depth, torch.nan)
    inv, _, at_edge = _fill_from_background(hole, torch.zeros(4, W, 3), keep, K, poses)
    assert torch.equal(inv[:, 22:25], torch.full((4, 3), 0.5))  # the farther side, depth 2
    assert not bool(at_edge.any())


def test_fill_at_the_edge_of_the_sources_view():
    """Left columns no source sees take the surface running out of view, not a far outlier."""
    from gdmvs.patchmatch import _fill_from_background

    W = 16
    K, poses = _rectified_row(W)
    inv = torch.full((4, W), 0.5)  # depth 2: 5 px of disparity
    inv[:, 0] = 0.01  # a wrong far match in the first column (it lands in the source)
    keep = torch.ones(4, W, dtype=torch.bool)
    keep[:, 1:4] = False
    normal = torch.zeros(4, W, 3)
    filled, _, at_edge = _fill_from_background(inv, normal, keep, K, poses, edges=True)
    assert torch.equal(filled[:, 1:4], torch.full((4, 3), 0.5))
    assert torch.equal(at_edge, ~keep)
    # Without the rule, the farther neighbour: the outlier.
    filled, _, at_edge = _fill_from_background(inv, normal, keep, K, poses, edges=False)
    assert torch.equal(filled[:, 1:4], torch.full((4, 3), 0.01))
    assert not bool(at_edge.any())
    # Scale-free: the same pixels in another unit.
    P = poses.clone()
    P[1, 0, 3] *= 7.0
    filled, _, at_edge = _fill_from_background(inv, normal, keep, K, P, scale=7.0)
    assert torch.equal(filled[:, 1:4], torch.full((4, 3), 0.5)) and torch.equal(at_edge, ~keep)


def test_refinement_fills_the_strip_no_source_sees_from_the_surface():
    """A seed 50% off in the left strip (out of the source's view) ends on the plane."""
    rectified = [(0.0, 0.0, 0.0), (-0.4, 0.0, 0.0)]
    images, K, poses, gt = plane_scene((0.0, 0.0, -1.0), -2.0, views=2, offsets=rectified)
    # The source sits 0.4 to the right: the columns left of 100 * 0.4 / 2 = 20 px
    # land left of its image.
    seed = gt.clone()
    seed[:, :16] *= 1.5
    strip = (slice(12, -12), slice(0, 16))
    res = patchmatch_refine(images, K, poses, seed)
    # No source sees it, or (a few pixels) its match was a speckle: filled either way.
    assert bool((res.hidden | res.speckle)[strip].all())
    err = (res.depth[strip] / gt[strip] - 1).abs()
    # From the nearest kept pixel of each row: most rows the plane's own depth, a few
    # a pixel at the view's edge that the search left off.
    assert float(err.median()) < 1e-3 and float((err < 0.1).float().mean()) > 0.9
    # The previous rule kept the unchecked seed there (with the weak-match rule of
    # its time, 0.3: 0.5 lets the refined match stand in this clean scene).
    previous = PatchMatchConfig(edge_fill=False, weak_match_cost=0.3)
    old = patchmatch_refine(images, K, poses, seed, config=previous)
    assert float((old.depth[strip] / gt[strip] - 1).abs().median()) > 0.4


def test_small_images_run_the_coarse_levels_they_are_too_small_for_at_their_coarsest():
    images, K, poses, gt = plane_scene((0.0, 0.0, -1.0), -2.0, H=40, W=48, views=2)
    res = patchmatch_refine(images, K, poses, gt * 1.1)  # default (4, 2, 2): no 10x12 level
    same = patchmatch_refine(images, K, poses, gt * 1.1, config=PatchMatchConfig(iters=(6, 2)))
    assert torch.equal(res.depth, same.depth)


def test_bad_inputs_name_the_argument():
    images, K, poses, gt = plane_scene(*PLANES["fronto-parallel"], H=32, W=40)
    with pytest.raises(InputError, match="images"):
        patchmatch_refine(images[:1], K[:1], poses[:1], gt)
    with pytest.raises(InputError, match="depth"):
        patchmatch_refine(images, K, poses, gt[:-1])
    with pytest.raises(InputError, match="depth"):
        patchmatch_refine(images, K, poses, -gt)
    with pytest.raises(InputError, match="K"):
        patchmatch_refine(images, K[:2], poses, gt)
    with pytest.raises(InputError, match="confidence"):
        patchmatch_refine(images, K, poses, gt, confidence=gt[None])
    with pytest.raises(InputTypeError, match="depth"):
        patchmatch_refine(images, K, poses, gt.numpy())
    with pytest.raises(InputError, match="config"):
        patchmatch_refine(images, K, poses, gt, config="fast")  # type: ignore[arg-type]
    for bad in (
        {"iters": ()},
        {"iters": (1, -1)},
        {"top_k": 0},
        {"view_selection": "best"},
        {"window_pattern": "hex"},
        {"prior_scale": 0.0},
        {"sigma_space": math.inf},
        {"outside_cost": -0.5},
        {"outside_cost": math.nan},
        {"speckle_size": -1},
        {"speckle_px": 0.0},
        {"median_passes": -1},
        {"median_radius": 0},
        {"median_sigma": 0.0},
        {"median_cost_scale": -1.0},
        {"median_cost_scale": math.inf},
    ):
        with pytest.raises(InputError, match="PatchMatchConfig"):
            PatchMatchConfig(**bad)


def test_estimate_depth_refine_none_is_the_networks_output(tiny_eval_net):
    images, K, poses, _ = plane_scene(*PLANES["slanted"], H=48, W=64)
    plain = estimate_depth(images[0], images[1:], K, poses, model=tiny_eval_net, refine=None)
    with torch.inference_mode():
        out = tiny_eval_net(images[None], K[None], poses[None])
    assert torch.equal(plain.depth, out.depth[0])
    assert torch.equal(plain.confidence, out.confidence[0])
    assert plain.normals is None


def test_estimate_depth_refined_result(tiny_eval_net):
    images, K, poses, _ = plane_scene(*PLANES["slanted"], H=48, W=64)
    res = estimate_depth(images[0], images[1:], K, poses, model=tiny_eval_net)
    assert res.normals is not None and tuple(res.normals.shape) == (48, 64, 3)
    assert torch.allclose(res.normals.norm(dim=-1), torch.ones(48, 64), atol=1e-5)
    rays = G.unproject(G.pixel_grid(48, 64), torch.ones(48 * 64), K[0]).reshape(48, 64, 3)
    assert bool(((res.normals * rays).sum(-1) < 0).all())  # facing the camera
    assert bool(((res.confidence >= 0) & (res.confidence <= 1)).all())
    assert res.seen is not None and res.seen.dtype == torch.bool
    # A batch refines each item from the network's depth and confidence for it.
    batch = (
        images[0][None].expand(2, -1, -1, -1),
        images[1:][None].expand(2, -1, -1, -1, -1),
        K[None].expand(2, -1, -1, -1),
        poses[None].expand(2, -1, -1, -1),
    )
    b = estimate_depth(*batch, model=tiny_eval_net)
    net = estimate_depth(*batch, model=tiny_eval_net, refine=None)
    assert tuple(b.depth.shape) == (2, 48, 64) and b.normals is not None
    for i in range(2):
        one = patchmatch_refine(images, K, poses, net.depth[i], net.confidence[i])
        assert torch.equal(b.depth[i], one.depth) and torch.equal(b.normals[i], one.normals)
    with pytest.raises(InputError, match="refine"):
        estimate_depth(images[0], images[1:], K, poses, model=tiny_eval_net, refine="sgm")
    with pytest.raises(InputTypeError, match="patchmatch"):
        estimate_depth(
            images[0], images[1:], K, poses, model=tiny_eval_net, patchmatch={"iters": 1}
        )


def test_perturb_normal_finest_leaves_the_finest_levels_normals_alone(monkeypatch):
    import gdmvs.patchmatch as pm

    images, K, poses, gt = plane_scene(*PLANES["slanted"], H=48, W=64)
    sizes: list[int] = []
    real = pm._perturb_normals

    def spy(normal, angle, gen):
        sizes.append(len(normal))
        return real(normal, angle, gen)

    monkeypatch.setattr(pm, "_perturb_normals", spy)
    half_fine, half_coarse = 48 * 64 // 2, 24 * 32 // 2
    for finest, want in ((True, {half_coarse, half_fine}), (False, {half_coarse})):
        sizes.clear()
        cfg = PatchMatchConfig(iters=(1, 1), perturb_normal_finest=finest)
        patchmatch_refine(images, K, poses, 1.1 * gt, config=cfg)
        assert set(sizes) == want
    sizes.clear()  # a single level is the coarsest too: perturbed
    patchmatch_refine(
        images, K, poses, 1.1 * gt, config=PatchMatchConfig(iters=(1,), perturb_normal_finest=False)
    )
    assert set(sizes) == {half_fine}


def test_median_cost_scale_lets_well_matched_planes_outvote_a_poorly_matched_majority():
    # Two fronto-parallel planes meet at column 10 of a uniform image: the left one
    # matched poorly (cost 1.5), the right one well (0.05). Column 9's 17 x 17
    # window (the default's) holds more left samples than right ones, so colour alone keeps the
    # left plane there; weighted by the cost, the right one wins.
    H, W = 20, 24
    inv = torch.full((H, W), 0.5)
    inv[:, :10] = 1.0
    cost = torch.full((H, W), 0.05)
    cost[:, :10] = 1.5
    normal = torch.tensor([0.0, 0.0, -1.0]).expand(H, W, 3).contiguous()
    K = torch.tensor([[30.0, 0.0, 12.0], [0.0, 30.0, 10.0], [0.0, 0.0, 1.0]])
    image = torch.full((3, H, W), 0.5)
    plain, _ = _plane_median(inv, normal, K, image, cost, PatchMatchConfig(median_cost_scale=0.0))
    weighted, _ = _plane_median(
        inv, normal, K, image, cost, PatchMatchConfig(median_cost_scale=0.5)
    )
    assert torch.equal(plain[:, 9], inv[:, 9])
    assert bool((weighted[:, 9] == 0.5).all())
    assert torch.equal(weighted[:, 10:], inv[:, 10:])  # the right plane keeps itself


def test_a_plane_left_behind_the_camera_takes_the_seed_depth(monkeypatch):
    # Where the search's plane at a pixel ends behind the camera (or at infinity)
    # and nothing replaced it, the output is the seed's depth and normal there,
    # never a negative or infinite depth; every other pixel is the search's.
    import gdmvs.patchmatch as pm

    images, K, poses, gt = plane_scene(*PLANES["slanted"], H=40, W=48)
    seed = gt * 1.1
    cfg = PatchMatchConfig(iters=(1,), median_levels=False)
    clean = patchmatch_refine(images, K, poses, seed, torch.ones_like(seed), cfg)
    real_median = pm._plane_median

    def broken(inv, normal, K_ref, image, cost, c):
        inv, normal = real_median(inv, normal, K_ref, image, cost, c)
        inv = inv.clone()
        inv[5, 7], inv[20, 30] = -0.5, 0.0
        return inv, normal

    monkeypatch.setattr(pm, "_plane_median", broken)
    res = patchmatch_refine(images, K, poses, seed, torch.ones_like(seed), cfg)
    assert bool(torch.isfinite(res.depth).all()) and bool((res.depth > 0).all())
    for y, x in ((5, 7), (20, 30)):
        assert float(res.depth[y, x]) == pytest.approx(float(seed[y, x]), rel=1e-5)
        assert not bool(res.matched[y, x])
    others = torch.ones_like(seed, dtype=torch.bool)
    others[5, 7] = others[20, 30] = False
    assert torch.equal(res.depth[others], clean.depth[others])


def test_rescore_gives_the_costs_of_planes_changed_in_place():
    from gdmvs.patchmatch import _iterate, _State

    images, K, poses, gt = plane_scene(*PLANES["slanted"], H=48, W=64)
    cfg = PatchMatchConfig(chunk_pixels=500)
    sc = _prepare(images, K, poses[1:], 1.1 * gt, torch.ones_like(gt), cfg)
    state = _State(sc, [(sc.prior_inv, torch.tensor([0.0, 0, -1]).expand(len(sc.order), 3))], cfg)
    _iterate(state, 1, cfg, torch.Generator().manual_seed(0), coarsest=True, finest=False)
    N = len(state.inv)
    changed = torch.arange(N) % 3 == 0
    state.inv = torch.where(changed, state.inv * 1.05, state.inv)  # as the median does
    stale = state.per_source.clone()
    state.rescore(changed)
    every = slice(0, N)
    fresh = _source_costs(sc, every, state.inv, state.normal)
    assert not torch.allclose(stale[:, changed], fresh[:, changed], rtol=0, atol=1e-3)
    assert torch.equal(state.per_source[:, ~changed], stale[:, ~changed])
    assert torch.allclose(state.per_source, fresh, rtol=0, atol=1e-5)
    # What select() of each pixel's plane alone leaves: its view weights and totals.
    ref = _State(sc, [(state.inv.clone(), state.normal.clone())], cfg)
    for name in ("weights", "photo", "cost", "per_source"):
        assert torch.allclose(getattr(state, name), getattr(ref, name), rtol=0, atol=1e-5), name


@pytest.mark.parametrize("between", [True, False])
def test_median_between_filters_the_finest_levels_planes_between_its_iterations(
    monkeypatch, between
):
    import gdmvs.patchmatch as pm

    images, K, poses, gt = plane_scene(*PLANES["slanted"], H=48, W=64)
    calls: list[tuple[int, int]] = []  # (pixels of the level, iterations run there so far)
    real_median, real_iterate = pm._median_state, pm._iterate
    done: dict[int, int] = {}

    def median_spy(state, image, K, cfg):
        calls.append((len(state.inv), done.get(len(state.inv), 0)))
        return real_median(state, image, K, cfg)

    def iterate_spy(state, iters, cfg, gen, coarsest, finest, first=0):
        real_iterate(state, iters, cfg, gen, coarsest, finest, first)
        done[len(state.inv)] = done.get(len(state.inv), 0) + iters

    monkeypatch.setattr(pm, "_median_state", median_spy)
    monkeypatch.setattr(pm, "_iterate", iterate_spy)
    cfg = PatchMatchConfig(iters=(1, 3), median_between=between)
    res = patchmatch_refine(images, K, poses, 1.1 * gt, config=cfg)
    coarse, fine = 24 * 32, 48 * 64
    want = [(coarse, 1)] + ([(fine, 1), (fine, 2)] if between else [])
    assert calls == want
    assert done == {coarse: 1, fine: 3}
    assert float(interior(res.depth / gt - 1, 8).abs().median()) < 1e-2
