"""Issue 9's numerical fixes: each test here failed before its fix.

Pixel-centre convention of the feature maps, float32 sampling positions under
bf16, the NaN loss of an all-invalid sample, the coarse loss's alignment, the
bounded loss, the zero-initialised update head, the range-free global search.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from _tiny import TINY
from gdmvs import geometry as G
from gdmvs import sampling
from gdmvs.encoders import Encoder
from gdmvs.model import GDPoseMVS, InitSearch, ModelOutput, search_initial_depth
from gdmvs.sampling import EpipolarCost, stride_nearest, stride_upsample
from gdmvs.train import _subsample_gt, search_loss, sequence_loss


def _output(pred: torch.Tensor, coarse: torch.Tensor) -> ModelOutput:
    B = pred.shape[0]
    return ModelOutput(
        depth=pred,
        confidence=torch.full_like(pred, 0.5),
        confidence_logits=torch.zeros_like(pred, requires_grad=True),
        coarse_depths=[coarse],
        fine_depths=[pred],
        init_depth=coarse[:, ::4, ::4],
        scale=torch.ones(B),
    )


@pytest.mark.parametrize("loss", ["inverse", "log"])
def test_all_invalid_sample_gives_finite_loss_and_zero_gradient(loss):
    torch.manual_seed(0)
    pred = (torch.rand(2, 16, 20) + 0.5).requires_grad_()
    gt = torch.rand(2, 16, 20) + 1.0
    gt[1] = 0.0
    total, parts = sequence_loss(_output(pred, pred[:, ::4, ::4]), gt, loss=loss)
    assert torch.isfinite(total) and all(math.isfinite(v) for v in parts.values())
    (grad,) = torch.autograd.grad(total, pred)
    assert torch.isfinite(grad).all()
    assert (grad[1] == 0).all() and (grad[0] != 0).any()


def test_inverse_loss_is_bounded_for_depths_at_the_epipole():
    gt = torch.rand(1, 8, 8) + 1.0
    tiny = _output(torch.full_like(gt, 1e-9), torch.full((1, 2, 2), 1e-9))
    huge = _output(torch.full_like(gt, 1e9), torch.full((1, 2, 2), 1e9))
    for out in (tiny, huge):
        _, parts = sequence_loss(out, gt, loss="inverse")
        assert parts["fine_0"] <= 2.0 and parts["coarse_0"] <= 2.0


def test_coarse_outputs_align_with_subsampled_ground_truth():
    H, W = 37, 53  # not multiples of 16
    torch.manual_seed(0)
    net = GDPoseMVS(TINY).train()
    images = torch.rand(1, 3, 3, H, W)
    K = torch.tensor([[40.0, 0, 26.0], [0, 40.0, 18.0], [0, 0, 1]]).expand(1, 3, 3, 3)
    poses = torch.eye(4).repeat(1, 3, 1, 1)
    poses[0, 1, 0, 3], poses[0, 2, 1, 3] = -0.2, 0.2
    out = net(images, K, poses)
    assert out.coarse_depths[0].shape == (1, 10, 14)  # ceil(H / 4), ceil(W / 4)
    assert out.init_depth.shape == (1, 3, 4)  # ceil(H / 16), ceil(W / 16)
    # Coarse pixel j is input pixel 4 j: the subsampled ground truth is exact.
    cols = torch.arange(W, dtype=torch.float32).expand(1, H, W) + 1.0
    assert torch.equal(_subsample_gt(cols, (10, 14))[0, 0], 4 * torch.arange(14.0) + 1.0)
    gt = torch.rand(1, H, W) + 1.0
    for loss in ("inverse", "log"):
        _, parts = sequence_loss(_output(gt, gt[:, ::4, ::4]), gt, loss=loss)
        assert parts["coarse_0"] == 0.0 and parts["fine_0"] == 0.0


def _positive_symmetric(enc: Encoder) -> Encoder:
    """Every kernel positive and mirror-symmetric, biases zero: a linear, centred network."""
    with torch.no_grad():
        for m in enc.modules():
            if isinstance(m, torch.nn.Conv2d):
                w = m.weight.abs() + 0.01
                m.weight.copy_(0.25 * (w + w.flip(-1) + w.flip(-2) + w.flip(-1, -2)))
                if m.bias is not None:
                    m.bias.zero_()
    return enc


@pytest.mark.parametrize("which,stride", [(0, 16), (1, 4)])
def test_encoder_outputs_sit_where_the_geometry_looks(which, stride):
    """The receptive field of feature pixel j is centred where stride_intrinsics puts it."""
    torch.manual_seed(0)
    enc = _positive_symmetric(Encoder((4, 4, 4, 4), 3, 3, "none")).double()
    H, W = 128, 160
    image = torch.full((1, 3, H, W), 0.75, dtype=torch.float64, requires_grad=True)
    feats = enc(image)[which]
    j, i = feats.shape[-1] // 2, feats.shape[-2] // 2
    (grad,) = torch.autograd.grad(feats[0, :, i, j].sum(), image)
    g = grad[0].sum(0)
    assert (g >= 0).all()
    u = (g.sum(0) * torch.arange(W, dtype=g.dtype)).sum() / g.sum()
    v = (g.sum(1) * torch.arange(H, dtype=g.dtype)).sum() / g.sum()
    # Where the geometry says feature pixel (j, i) is, in input pixels.
    K = G.stride_intrinsics(torch.eye(3, dtype=torch.float64), stride)
    where = torch.linalg.solve(K, torch.tensor([j, i, 1.0], dtype=torch.float64))
    # (1e-3 px: the borders, which the 1/16 path's receptive field reaches, break the symmetry.)
    assert abs(float(u) - float(where[0])) < 1e-3 and abs(float(v) - float(where[1])) < 1e-3


def _plane_views(stride: int, seed: int = 0):
    """A textured fronto-parallel plane seen by a reference and a zoomed, shifted source.

    Returns the features of both views (the analytic texture sampled at input
    pixels ``stride * j``, the convention of the network), their full-size
    intrinsics, the reference-to-source transform and the plane's depth.
    """
    g = np.random.default_rng(seed)
    h, w = 40, 48
    H, W = h * stride, w * stride
    Z, b = 2.0, 0.1
    K0 = np.array([[0.8 * W, 0, (W - 1) / 2], [0, 0.8 * W, (H - 1) / 2], [0, 0, 1]])
    K1 = np.array([[1.6 * W, 0, 0.45 * W], [0, 1.6 * W, 0.52 * H], [0, 0, 1]])
    # Smooth aperiodic texture on the plane: (sin, cos) pairs of sums of plane waves
    # with periods of 8 to 20 reference feature pixels, so every pair has unit norm.
    pairs, waves = 4, 5
    unit = Z / K0[0, 0] * stride  # plane length of one reference feature pixel
    freqs = 2 * np.pi / (unit * g.uniform(8, 20, (pairs, waves)))
    dirs = g.uniform(0, 2 * np.pi, (pairs, waves))
    phases = g.uniform(0, 2 * np.pi, (pairs, waves))

    def texture(X, Y):
        arg = freqs[..., None] * (
            np.cos(dirs)[..., None] * X.ravel() + np.sin(dirs)[..., None] * Y.ravel()
        )
        phi = (arg + phases[..., None]).sum(1) / np.sqrt(waves)
        return np.concatenate([np.sin(phi), np.cos(phi)]).reshape(2 * pairs, *X.shape)

    v, u = np.meshgrid(np.arange(h) * stride, np.arange(w) * stride, indexing="ij")
    f0 = texture((u - K0[0, 2]) * Z / K0[0, 0], (v - K0[1, 2]) * Z / K0[1, 1])
    # Source camera at x = b: a plane point X projects to f1 (X - b) / Z + c1.
    f1 = texture((u - K1[0, 2]) * Z / K1[0, 0] + b, (v - K1[1, 2]) * Z / K1[1, 1])
    T = torch.eye(4, dtype=torch.float32)
    T[0, 3] = -b
    to = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return to(f0)[None], to(f1)[None, None], to(K0), to(K1), T, Z


@pytest.mark.parametrize("stride", [4, 16])
def test_cost_peaks_at_the_true_match(stride):
    """With features of a known pattern, the epipolar cost peaks at the ground-truth match."""
    f0, f1, K0, K1, T, Z = _plane_views(stride)
    h, w = f0.shape[-2:]
    net = GDPoseMVS(TINY)
    K = torch.stack([K0, K1])[None]
    st = net._geometry(K, T[None, None], stride, h, w)
    depth = torch.full((1, 1, h * w), Z)
    lam = G.lam_from_depth(depth, st.lines, st.K_src, st.lam_lo, st.lam_hi)
    C = f0.shape[1]
    # One-hot reference features read the source features at the cost's positions.
    costs = [
        EpipolarCost(torch.eye(C)[c].view(1, C, 1, 1).expand_as(f0), f1, 1, 0) for c in range(C)
    ]
    deltas = torch.linspace(-1.0, 1.0, 81)
    ssd = []
    for d in deltas:
        read = torch.stack(
            [C * cost(st.lines.origin, st.lines.direction, lam + d)[0, 0, 0] for cost in costs]
        )
        ssd.append((read - f0.reshape(C, -1)).square().sum(0))
    scores = -torch.stack(ssd)
    # Reference pixels whose match lies well inside the source.
    match = st.lines.origin + lam.unsqueeze(-1) * st.lines.direction
    inside = (
        (match[0, 0, :, 0] > 3)
        & (match[0, 0, :, 0] < w - 4)
        & (match[0, 0, :, 1] > 3)
        & (match[0, 0, :, 1] < h - 4)
    )
    assert inside.sum() > 50
    best = deltas[scores.argmax(0)][inside].abs()
    assert float(best.median()) <= 0.025 and float(best.quantile(0.9)) <= 0.05


def test_cost_positions_stay_float32_with_bf16_features():
    """A ramp feature read at fractional positions: bf16 features, exact positions."""
    h, w = 4, 256
    ramp = (torch.arange(w, dtype=torch.float32) / w).expand(1, 1, h, w)  # exact in bf16
    cost = EpipolarCost(torch.ones(1, 1, h, w).bfloat16(), ramp[:, None].bfloat16(), 1, 0)
    N = h * w
    origin = torch.zeros(1, 1, N, 2)
    origin[..., 1] = G.pixel_grid(h, w)[:, 1]
    direction = torch.tensor([1.0, 0.0]).expand(1, 1, N, 2)
    lam = torch.linspace(10.3, 240.7, N).reshape(1, 1, N)
    got = cost(origin, direction, lam)[0, 0, 0].float() * w
    assert float((got - lam[0, 0]).abs().max()) < 0.02  # pixels


def test_zeroed_update_head_keeps_the_depth_across_iterations():
    torch.manual_seed(0)
    net = GDPoseMVS(TINY).eval()
    for stage in (net.coarse, net.fine):
        head = stage.update.head[-1]
        assert (head.weight == 0).all() and (head.bias == 0).all()  # zero-initialised
        torch.nn.init.zeros_(stage.update.mask[-1].weight)  # a fixed upsampling too
        torch.nn.init.zeros_(stage.update.mask[-1].bias)
    images = torch.rand(1, 3, 3, 48, 64)
    K = torch.tensor([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]]).expand(1, 3, 3, 3)
    poses = torch.eye(4).repeat(1, 3, 1, 1)
    poses[0, 1, 0, 3], poses[0, 2, 0, 3] = -0.2, 0.15
    with torch.no_grad():
        out = net(images, K, poses, return_all=True)
    for seq in (out.coarse_depths, out.fine_depths):
        for d in seq[1:]:
            torch.testing.assert_close(d, seq[0], rtol=1e-5, atol=0)


def test_stride_upsample_puts_input_pixels_on_multiples_of_the_factor():
    x = torch.rand(1, 2, 3, 5)
    up = stride_upsample(x, 4)
    torch.testing.assert_close(up[..., ::4, ::4], x)
    # Between two samples, linear interpolation.
    torch.testing.assert_close(up[..., 0, 2], 0.5 * (x[..., 0, 0] + x[..., 0, 1]))


def test_stride_nearest_reads_the_nearest_stage_pixel():
    stage = torch.arange(6.0).reshape(2, 3)  # stage pixel j sits on input pixel 4 j
    full = stride_nearest(stage, 4, (6, 11))
    # input columns 0-1 -> 0, 2-5 -> 1, 6-10 -> 2 (the last clamped); rows 0-1 -> 0, 2-5 -> 1
    assert full[0].tolist() == [0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 2]
    assert full[:, 0].tolist() == [0, 0, 3, 3, 3, 3]
    # Leading dimensions and bool masks pass through.
    mask = torch.rand(2, 2, 3) > 0.5
    assert torch.equal(stride_nearest(mask, 4, (6, 11))[1], stride_nearest(mask[1], 4, (6, 11)))


def test_search_finds_the_plane_with_known_features():
    """The global search on analytic features lands near the true depth, with no range."""
    stride = 16
    f0, f1, K0, K1, T, Z = _plane_views(stride, seed=3)
    h, w = f0.shape[-2:]
    Ks = G.stride_intrinsics(torch.stack([K0, K1]), stride)
    pix = G.pixel_grid(h, w)[None]
    for s in (1.0, 1e3):  # scaling the translation scales the depth
        Ts = T.clone()
        Ts[:3, 3] *= s
        init_s = G.initial_depth(pix[None], Ks[:1][None], Ks[1:][None], Ts[None, None], h, w)
        depth, logits, d_samples = search_initial_depth(
            f0, f1, init_s, Ks[1:][None], 128, torch.tensor(100.0)
        )
        assert logits.shape[-1] >= 2 and torch.isfinite(depth).all()
        # Pixels whose true match lies at least 2 feature pixels inside the source.
        match, _ = G.match_from_depth(
            torch.full((1, 1, h * w), Z * s), init_s.lines.ray, init_s.lines.t, Ks[1:][None]
        )
        m = match[0, 0]
        inside = (m[:, 0] > 2) & (m[:, 0] < w - 3) & (m[:, 1] > 2) & (m[:, 1] < h - 3)
        assert inside.sum() > 100
        rel = (depth[0] / (Z * s) - 1).abs()[inside]
        assert float(rel.median()) < 0.02 and float(rel.quantile(0.9)) < 0.05
        # The search loss is low at the truth: logits on the two bracketing samples
        # cost about log 2, uniform logits log M.
        gt = torch.full((1, h * w), Z * s)
        truth = torch.zeros_like(logits)
        bracket = (1.0 / d_samples >= 1.0 / (Z * s)).sum(-1, keepdim=True) - 1
        bracket = bracket.clamp(0, logits.shape[-1] - 2)
        truth.scatter_(-1, bracket, 20.0).scatter_(-1, bracket + 1, 20.0)
        good = search_loss(truth, d_samples, init_s.valid, gt)
        flat = search_loss(torch.zeros_like(logits), d_samples, init_s.valid, gt)
        assert float(good) < 0.7 < math.log(logits.shape[-1]) - 0.1 < float(flat)
    assert isinstance(InitSearch, type)


@pytest.mark.parametrize("chunk_bytes", [1, 4 * 2 * 3 * 7 * 5 * 10, 1 << 30])
def test_correlation_in_chunks_equals_all_at_once_and_brute_force(monkeypatch, chunk_bytes):
    # Inference correlates the pixels in chunks (sampling.CHUNK_BYTES): the same
    # numbers as the single step autograd takes, and as a per-sample loop in float64.
    g = torch.Generator().manual_seed(0)
    B, S, C, h, w, M = 1, 2, 3, 6, 9, 7
    ref = torch.randn(B, C, h * w, generator=g)
    src = torch.randn(B * S, C, h, w, generator=g)
    pix = torch.rand(B, S, h * w, M, 2, generator=g) * torch.tensor([w + 1.0, h + 1.0]) - 1
    with torch.enable_grad():
        whole = sampling.correlate_along(ref, src, pix, 1)
    monkeypatch.setattr(sampling, "CHUNK_BYTES", chunk_bytes)
    with torch.no_grad():
        parts = sampling.correlate_along(ref, src, pix, 1)
    torch.testing.assert_close(parts, whole, rtol=1e-6, atol=1e-6)
    # Brute force: bilinear interpolation by hand, zeros outside the map.
    x, y = pix[..., 0].double(), pix[..., 1].double()
    x0, y0 = x.floor(), y.floor()
    val = torch.zeros(B, S, h * w, M, C, dtype=torch.float64)
    for dx in (0, 1):
        for dy in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            wgt = (1 - (x - xi).abs()) * (1 - (y - yi).abs())
            inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
            idx = (yi.clamp(0, h - 1) * w + xi.clamp(0, w - 1)).long()
            for s in range(S):
                flat = src[s].double().reshape(C, -1).T  # (h w, C)
                val[0, s] += (wgt[0, s] * inside[0, s])[..., None] * flat[idx[0, s]]
    brute = (val * ref.double()[0].T[None, None, :, None, :]).sum(-1) / C
    torch.testing.assert_close(parts.double(), brute, rtol=1e-5, atol=1e-5)
