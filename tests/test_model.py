"""The network: shapes, component flags, gradients, attention, determinism, robustness."""

from __future__ import annotations

import math

import pytest
import torch

from _tiny import TINY
from gdmvs.attention import AttentionLayer, full_attention, linear_attention
from gdmvs.config import ModelConfig, preset
from gdmvs.model import GDPoseMVS, scale_intrinsics
from gdmvs.refine import convex_upsample, uncertainty

FLAGS = ["use_pose_embedding", "use_uncertainty", "use_disparity_hidden", "use_multiview_attention"]


def rig(B: int, V: int, H: int, W: int, *, forward: float = 0.0, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    f = 0.9 * W
    K = (
        torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])
        .expand(B, V, 3, 3)
        .clone()
    )
    poses = torch.eye(4).repeat(B, V, 1, 1)
    for v in range(1, V):
        a = 0.05 * (torch.rand(3, generator=g) - 0.5)
        R = torch.linalg.matrix_exp(
            torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        )
        c = torch.tensor([0.3 * math.cos(v), 0.2 * math.sin(v), forward])
        poses[:, v, :3, :3] = R
        poses[:, v, :3, 3] = -R @ c
    images = torch.rand(B, V, 3, H, W, generator=g)
    return images, K, poses


def make(cfg: ModelConfig = TINY, seed: int = 0) -> GDPoseMVS:
    torch.manual_seed(seed)
    return GDPoseMVS(cfg)


@pytest.mark.parametrize("sources", [1, 2, 3, 6])
def test_shapes_any_number_of_sources_and_odd_sizes(sources):
    net = make().eval()
    H, W = 37, 53
    images, K, poses = rig(2, sources + 1, H, W)
    with torch.no_grad():
        out = net(images, K, poses)
    assert out.depth.shape == (2, H, W) and out.confidence.shape == (2, H, W)
    assert len(out.coarse_depths) == 1 and len(out.fine_depths) == 1
    assert torch.isfinite(out.depth).all() and (out.depth > 0).all()
    assert ((out.confidence >= 0) & (out.confidence <= 1)).all()


def test_training_mode_returns_every_iteration():
    net = make().train()
    out = net(*rig(1, 3, 32, 48))
    assert len(out.coarse_depths) == TINY.coarse.iters and len(out.fine_depths) == TINY.fine.iters
    assert out.coarse_depths[0].shape == (1, 8, 12)
    out = net(*rig(1, 3, 32, 48), iters=(1, 3))
    assert len(out.coarse_depths) == 1 and len(out.fine_depths) == 3


def param_names(cfg):
    return {n for n, _ in GDPoseMVS(cfg).named_parameters()}


@pytest.mark.parametrize(
    "flag,marker",
    [
        ("use_pose_embedding", "pose_proj"),
        ("use_multiview_attention", "mda."),
        ("use_disparity_hidden", "encoder.hidden"),
    ],
)
def test_each_flag_changes_parameters_and_output(flag, marker):
    on, off = TINY, TINY.replace(**{flag: False})
    assert any(marker in n for n in param_names(on))
    assert not any(marker in n for n in param_names(off))
    images, K, poses = rig(1, 3, 32, 48)
    a, b = make(on).eval(), make(off).eval()
    # Share every weight the two have in common, so only the component differs.
    sb = b.state_dict()
    shared = {k: v for k, v in a.state_dict().items() if k in sb and sb[k].shape == v.shape}
    b.load_state_dict(shared, strict=False)
    with torch.no_grad():
        assert not torch.allclose(a(images, K, poses).depth, b(images, K, poses).depth)


def test_uncertainty_flag_changes_cost_input_width():
    on = GDPoseMVS(TINY)
    off = GDPoseMVS(TINY.replace(use_uncertainty=False))
    w_on = on.coarse.encoder.cost.weight.shape[1]
    w_off = off.coarse.encoder.cost.weight.shape[1]
    assert w_on - w_off == TINY.coarse.levels
    images, K, poses = rig(1, 3, 32, 48)
    torch.manual_seed(0)
    with torch.no_grad():
        # Same weights except the uncertainty columns: zeroing them must give the off output.
        sd = {k: v for k, v in on.state_dict().items()}
        for stage in ("coarse", "fine"):
            key = f"{stage}.encoder.cost.weight"
            lv = getattr(TINY, stage).levels
            off_sd = sd[key][:, :-lv].clone()
            sd[key] = sd[key].clone()
            sd[key][:, -lv:] = 0
            off.state_dict()[key].copy_(off_sd)
        on.load_state_dict(sd)
        off.load_state_dict(
            {
                k: (v if "encoder.cost.weight" not in k else off.state_dict()[k])
                for k, v in sd.items()
            }
        )
        on.eval(), off.eval()
        assert torch.allclose(on(images, K, poses).depth, off(images, K, poses).depth, atol=1e-5)


def test_all_flags_off_is_the_pairwise_baseline():
    cfg = preset("pairwise")
    assert not any(getattr(cfg, f) for f in FLAGS)
    assert not any("mda" in n for n in param_names(cfg))


def test_one_training_step_reaches_every_parameter():
    net = make().train()
    images, K, poses = rig(2, 4, 32, 48)
    out = net(images, K, poses)
    loss = sum(d.mean() for d in out.coarse_depths + out.fine_depths) + out.confidence_logits.mean()
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
    assert sum(float(p.grad.abs().sum()) for p in net.parameters()) > 0


def test_linear_attention_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, n, 3, 4, generator=g, dtype=torch.float64) for n in (7, 9, 9))
    phi_q, phi_k = torch.nn.functional.elu(q) + 1, torch.nn.functional.elu(k) + 1
    out = torch.empty(2, 7, 3, 4, dtype=torch.float64)
    for n in range(2):
        for h in range(3):
            a = phi_q[n, :, h] @ phi_k[n, :, h].T  # (L, S), O(L S) explicit
            out[n, :, h] = (a / a.sum(-1, keepdim=True)) @ v[n, :, h]
    assert torch.allclose(linear_attention(q, k, v, eps=0.0), out, atol=1e-10)
    soft = torch.softmax(torch.einsum("nlhd,nshd->nhls", q, k) / 2.0, dim=-1)
    assert torch.allclose(
        full_attention(q, k, v), torch.einsum("nhls,nshd->nlhd", soft, v), atol=1e-10
    )


@pytest.mark.parametrize("linear", [True, False])
@pytest.mark.parametrize("chunk", [1, 7, 64, 10_000])
def test_attention_in_chunks_equals_all_at_once(linear, chunk):
    torch.manual_seed(0)
    layer = AttentionLayer(16, 4, linear=linear).double()
    x = torch.randn(3, 50, 16, dtype=torch.float64)
    with torch.no_grad():
        whole = layer(x)
        parts = layer(x, chunk)
    torch.testing.assert_close(parts, whole, rtol=1e-12, atol=1e-12)


def test_inference_runs_per_sample_and_in_chunks_with_the_same_depth():
    # Inference splits the encoders and the updates by image and source and the
    # attention by tokens (model._per_sample, INFERENCE_CHUNK); training does not.
    net = GDPoseMVS(preset("small").replace(init="search")).eval().double()
    images, K, poses = rig(2, 4, 64, 80)
    images, K, poses = images.double(), K.double(), poses.double()
    with torch.no_grad():
        inference = net(images, K, poses)
    with torch.enable_grad():
        whole = net(images, K, poses, return_all=False)
    torch.testing.assert_close(inference.depth, whole.depth.detach(), rtol=1e-9, atol=0)
    torch.testing.assert_close(
        inference.confidence, whole.confidence.detach(), rtol=1e-9, atol=1e-12
    )


def test_a_scene_gives_the_same_depth_alone_and_in_a_batch():
    """The global search's samples follow each scene's own segments, not its batch-mates'.

    Scene 0's sources look 40 degrees away, so its visible segments are shorter
    (8 samples) than scene 1's (9). With one sample count for the whole batch,
    scene 0's depth changed by up to 11% with its batch-mate.
    """
    net = randomise_heads(GDPoseMVS(TINY.replace(init="search"))).eval().double()
    images, K, poses = rig(2, 3, 96, 128)
    turn = math.radians(40)
    R = torch.tensor(
        [[math.cos(turn), 0, math.sin(turn)], [0, 1, 0], [-math.sin(turn), 0, math.cos(turn)]]
    )
    for v in (1, 2):
        centre = -poses[0, v, :3, :3].T @ poses[0, v, :3, 3]
        poses[0, v, :3, :3] = R
        poses[0, v, :3, 3] = -R @ centre
    images, K, poses = images.double(), K.double(), poses.double()
    with torch.no_grad():
        alone = net(images[:1], K[:1], poses[:1])
        second = net(images[1:], K[1:], poses[1:])
        batch = net(images, K, poses)
    torch.testing.assert_close(batch.depth[:1], alone.depth, rtol=1e-9, atol=0)
    torch.testing.assert_close(batch.depth[1:], second.depth, rtol=1e-9, atol=0)
    torch.testing.assert_close(batch.confidence[:1], alone.confidence, rtol=1e-9, atol=1e-12)


def test_eval_is_bitwise_repeatable_and_keeps_no_state():
    net = make().eval()
    images, K, poses = rig(1, 4, 32, 48)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    attrs = set(vars(net))
    with torch.no_grad():
        a = net(images, K, poses)
        b = net(images, K, poses)
    assert torch.equal(a.depth, b.depth) and torch.equal(a.confidence, b.confidence)
    assert set(vars(net)) == attrs
    for k, v in net.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_inputs_are_not_mutated():
    net = make().eval()
    images, K, poses = rig(1, 3, 32, 48)
    copies = [x.clone() for x in (images, K, poses)]
    with torch.no_grad():
        net(images, K, poses)
    for x, c in zip((images, K, poses), copies, strict=True):
        assert torch.equal(x, c)


def randomise_heads(net: GDPoseMVS) -> GDPoseMVS:
    """Give the zero-initialised update heads weights, as training does."""
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for stage in (net.coarse, net.fine):
            conv = stage.update.head[-1]
            conv.weight.copy_(0.05 * torch.randn(conv.weight.shape, generator=g))
    return net


@pytest.mark.parametrize("init", ["midpoint", "search"])
@pytest.mark.parametrize("s", [1e-3, 1e3])
def test_scaling_translations_scales_depth(s, init):
    net = randomise_heads(make(TINY.replace(init=init))).eval()
    images, K, poses = rig(1, 3, 32, 48)
    scaled = poses.clone()
    scaled[..., :3, 3] *= s
    with torch.no_grad():
        d1 = net(images, K, poses).depth
        d2 = net(images, K, scaled).depth
    rel = (d2 / s - d1).abs() / d1
    assert float(rel.max()) < 1e-4


def test_permuting_the_sources_leaves_the_depth_unchanged():
    for init in ("midpoint", "search"):
        net = randomise_heads(make(TINY.replace(init=init))).eval()
        images, K, poses = rig(1, 4, 32, 48)
        K = K.clone()
        K[0, 2, 0, 0] *= 1.1  # the intrinsics travel with their view
        perm = torch.tensor([0, 3, 1, 2])
        with torch.no_grad():
            d1 = net(images, K, poses).depth
            d2 = net(images[:, perm], K[:, perm], poses[:, perm]).depth
        torch.testing.assert_close(d2, d1, rtol=1e-4, atol=0)


@pytest.mark.parametrize("forward", [0.0, 0.5, -0.5])
def test_no_nan_for_partial_views_and_forward_motion(forward):
    net = make().train()
    images, K, poses = rig(1, 4, 32, 48, forward=forward)
    # One source looking sideways: it sees only part of the reference.
    R = torch.linalg.matrix_exp(torch.tensor([[0, 0, 0.6], [0, 0, 0], [-0.6, 0, 0.0]]))
    poses[0, 2, :3, :3] = R
    out = net(images, K, poses)
    for d in out.coarse_depths + out.fine_depths:
        assert torch.isfinite(d).all() and (d > 0).all()
    sum(d.mean() for d in out.fine_depths).backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def test_bf16_autocast_on_cpu():
    net = randomise_heads(make()).eval()
    images, K, poses = rig(1, 3, 32, 48)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(images, K, poses)
    with torch.no_grad():
        ref = net(images, K, poses)
    assert out.depth.dtype == torch.float32 and torch.isfinite(out.depth).all()
    rel = (out.depth - ref.depth).abs() / ref.depth
    assert float(rel.quantile(0.99)) < 0.05 and float(rel.median()) < 0.01


def test_scale_intrinsics_keeps_pixel_centres():
    K = torch.tensor([[100.0, 0, 63.5], [0, 90, 47.5], [0, 0, 1]])
    Ks = scale_intrinsics(K, 0.25)
    X = torch.tensor([0.3, -0.2, 2.0])
    p = (K @ X)[:2] / X[2]
    ps = (Ks @ X)[:2] / X[2]
    assert torch.allclose(ps, (p + 0.5) * 0.25 - 0.5)


def test_uncertainty_and_convex_upsampling():
    flat = torch.zeros(1, 9, 4)
    peaked = torch.zeros(1, 9, 4)
    peaked[:, 4] = 5
    assert torch.allclose(uncertainty(flat, 1), torch.full((1, 1, 4), 0.5))
    assert (uncertainty(peaked, 1) < 0.01).all()
    x = torch.rand(1, 1, 3, 4) + 0.5
    up = convex_upsample(x, torch.randn(1, 144, 3, 4), 4)
    assert up.min() >= x.min() - 1e-6 and up.max() <= x.max() + 1e-6


def test_config_validation_and_round_trip():
    with pytest.raises(ValueError, match="attn_dim"):
        ModelConfig(attn_dim=30, attn_heads=4)
    with pytest.raises(ValueError, match="preset"):
        preset("nope")
    for name in ("base", "small", "pairwise"):
        cfg = preset(name)
        assert ModelConfig.from_json(cfg.to_json()) == cfg
