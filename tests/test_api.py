"""The public API: conversion, results, scale equivariance, and one test per bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import gdmvs
from _tiny import API_H, API_W, TINY, api_scene
from gdmvs import DepthPredictor, DepthResult, GDPoseMVS, InputError, InputTypeError, estimate_depth
from gdmvs.api import prepare_inputs

H, W = API_H, API_W
scene = api_scene


@pytest.fixture
def net(tiny_eval_net: GDPoseMVS) -> GDPoseMVS:
    return tiny_eval_net


def test_torch_and_numpy_inputs_agree(net):
    images, K, poses = scene()
    res = estimate_depth(images[0], list(images[1:]), K, poses, model=net)
    assert isinstance(res, DepthResult)
    assert res.depth.shape == (H, W) and res.confidence.shape == (H, W) and res.scale.shape == ()
    u8 = (images.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
    res_np = estimate_depth(u8[0], u8[1:], K.numpy(), poses.numpy(), model=net)
    q = torch.from_numpy(u8).permute(0, 3, 1, 2).float() / 255
    res_q = estimate_depth(q[0], q[1:], K, poses, model=net)
    assert torch.allclose(res_np.depth, res_q.depth)
    assert torch.isfinite(res.depth).all() and (res.depth > 0).all()


def test_batched_inputs_and_per_view_K(net):
    images, K, poses = scene()
    batch = images[None].repeat(2, 1, 1, 1, 1)
    Kv = K.expand(3, 3, 3)
    res = estimate_depth(
        batch[:, 0],
        batch[:, 1:],
        Kv[None].repeat(2, 1, 1, 1),
        poses[None].repeat(2, 1, 1, 1),
        model=net,
    )
    single = estimate_depth(images[0], images[1:], K, poses, model=net)
    assert res.depth.shape == (2, H, W) and res.scale.shape == (2,)
    # The network's batched output equals its single one to float rounding (about
    # 1e-7); the refinement's discrete choices may turn that into another path at
    # a pixel whose candidates tie (docs/design.md), and on random images its
    # neighbours follow: the median to 1e-6, 95% of the pixels to 1e-5 (measured
    # 0 and 97.5%).
    net_b = estimate_depth(batch[:, 0], batch[:, 1:], Kv[None].repeat(2, 1, 1, 1),
                           poses[None].repeat(2, 1, 1, 1), model=net, refine=None)  # fmt: skip
    net_s = estimate_depth(images[0], images[1:], K, poses, model=net, refine=None)
    assert torch.allclose(net_b.depth[1], net_s.depth, atol=1e-5)
    rel = (res.depth[1] - single.depth).abs() / single.depth
    assert float(rel.median()) < 1e-6 and float((rel < 1e-5).float().mean()) > 0.95


def test_iterations_on_request(net):
    images, K, poses = scene()
    res = estimate_depth(images[0], images[1:], K, poses, model=net, return_iterations=True)
    assert len(res.iterations) == TINY.coarse.iters + TINY.fine.iters
    assert all(d.shape == (H, W) for d in res.iterations)
    # The iterations are the network's; its last is the depth that seeds the refinement.
    plain = estimate_depth(images[0], images[1:], K, poses, model=net, refine=None)
    assert torch.equal(res.iterations[-1], plain.depth)
    plain_its = estimate_depth(
        images[0], images[1:], K, poses, model=net, refine=None, return_iterations=True
    )
    assert torch.equal(plain_its.iterations[-1], plain_its.depth)
    assert estimate_depth(images[0], images[1:], K, poses, model=net).iterations == ()


def test_bfloat16_runs_the_networks_in_half_precision(net, monkeypatch):
    images, K, poses = scene()
    ref = estimate_depth(images[0], images[1:], K, poses, model=net)
    seen: list[torch.dtype] = []
    conv = torch.nn.Conv2d.forward

    def spy(self, x):
        out = conv(self, x)
        seen.append(out.dtype)
        return out

    monkeypatch.setattr(torch.nn.Conv2d, "forward", spy)
    half = estimate_depth(
        images[0], images[1:], K, poses, model=net, dtype=torch.bfloat16, return_iterations=True
    )
    assert seen and set(seen) == {torch.bfloat16}
    assert half.depth.dtype == half.confidence.dtype == torch.float32
    assert all(d.dtype == torch.float32 for d in half.iterations)
    rel = (half.depth - ref.depth).abs() / ref.depth
    assert float(rel.median()) < 0.01 and torch.isfinite(half.depth).all()


@pytest.mark.parametrize("dtype", [torch.float16, torch.float64, "bfloat16"])
def test_unsupported_dtype_is_a_clear_error(net, dtype):
    images, K, poses = scene()
    with pytest.raises(InputError, match=r"dtype: expected one of float32, bfloat16 on cpu"):
        estimate_depth(images[0], images[1:], K, poses, model=net, dtype=dtype)


@pytest.mark.parametrize("s", [1e-3, 1e3])
def test_scaling_translations_scales_depth(net, s):
    images, K, poses = scene()
    scaled = poses.clone()
    scaled[:, :3, 3] *= s
    # The network is equivariant to rounding everywhere.
    d1 = estimate_depth(images[0], images[1:], K, poses, model=net, refine=None).depth
    d2 = estimate_depth(images[0], images[1:], K, scaled, model=net, refine=None).depth
    assert float(((d2 / s - d1).abs() / d1).max()) < 1e-4
    # The refinement too, but a pixel whose candidates tie within float32 rounding
    # may take another path (docs/design.md, "Range-free and scale-equivariant").
    # Its seed here is the network's output, itself equal only to about 1e-6 (its
    # median relative difference at s = 1e3 measured 8e-7), and on random images
    # with a random network most pixels are filled or keep that seed: the median
    # to 1e-5, 95% of the pixels to 1e-4 and to 1% (measured 96.8% within 1e-4
    # at s = 1e3; tests/test_patchmatch.py checks the refinement alone, from one
    # seed, more tightly).
    d1 = estimate_depth(images[0], images[1:], K, poses, model=net).depth
    d2 = estimate_depth(images[0], images[1:], K, scaled, model=net).depth
    rel = (d2 / s - d1).abs() / d1
    assert float(rel.median()) < 1e-5
    assert float((rel < 1e-4).float().mean()) > 0.95
    assert float((rel < 1e-2).float().mean()) > 0.95


def test_inputs_are_not_mutated_and_model_mode_restored(net):
    images, K, poses = scene()
    copies = [x.clone() for x in (images, K, poses)]
    net.train()
    estimate_depth(images[0], images[1:], K, poses, model=net)
    assert net.training
    net.eval()
    for x, c in zip((images, K, poses), copies, strict=True):
        assert torch.equal(x, c)


def test_predictor_loads_once_and_reuses(net, tmp_path):
    path = gdmvs.save_model(net, tmp_path / "tiny.safetensors")
    pred = DepthPredictor(weights=path)
    images, K, poses = scene()
    a = pred(images[0], images[1:], K, poses)
    b = estimate_depth(images[0], images[1:], K, poses, weights=path)
    assert torch.equal(a.depth, b.depth)
    assert torch.allclose(a.depth, estimate_depth(images[0], images[1:], K, poses, model=net).depth)


def test_no_parameter_takes_a_depth_range():
    import inspect

    for fn in (estimate_depth, DepthPredictor.__call__, DepthPredictor.__init__):
        names = set(inspect.signature(fn).parameters)
        assert not names & {"depth_min", "depth_max", "near", "far", "depth_range", "bounds"}
    assert list(inspect.signature(estimate_depth).parameters)[:4] == ["ref", "srcs", "K", "poses"]


def _bad_cases():
    images, K, poses = scene()
    ref, srcs = images[0], list(images[1:])

    def with_pose(fn):
        p = poses.clone()
        fn(p)
        return p

    rot = torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 0, -1]])
    nan_img = images[2].clone()
    nan_img[0, 0, 0] = float("nan")
    Knan = K.expand(3, 3, 3).clone()
    Knan[1, 0, 2] = float("inf")
    return {
        # name: (args, expected exception, substrings the message must contain)
        "ref rank": ((ref[0], srcs, K, poses), InputError, ["ref", "(3, H, W)"]),
        "src rank": ((ref, [srcs[0][None, None]], K, poses), InputError, ["srcs[0]", "(3, H, W)"]),
        "src size": ((ref, [srcs[0], srcs[1][:, :-2]]), InputError, ["srcs[1]", "H=40, W=56"]),
        "K count": (
            (ref, srcs, K.expand(2, 3, 3), poses),
            InputError,
            ["K", "one matrix per view", "3"],
        ),
        "poses count": ((ref, srcs, K, poses[:2]), InputError, ["poses", "one matrix per view"]),
        "poses not 4x4": ((ref, srcs, K, poses[:, :2]), InputError, ["poses", "(..., 4, 4)"]),
        "bottom row": (
            (ref, srcs, K, with_pose(lambda p: p[1, 3].fill_(1.0))),
            InputError,
            ["poses[1]", "bottom row"],
        ),
        "nan image": ((ref, [srcs[0], nan_img]), InputError, ["srcs[1]", "finite"]),
        "inf K": ((ref, srcs, Knan, poses), InputError, ["K[1]", "finite"]),
        "nan pose": (
            (ref, srcs, K, with_pose(lambda p: p[2, 0, 3].fill_(float("nan")))),
            InputError,
            ["poses[2]", "finite"],
        ),
        "not orthonormal": (
            (ref, srcs, K, with_pose(lambda p: p[1, :3, :3].mul_(1.1))),
            InputError,
            ["poses[1]", "R R^T = I"],
        ),
        "reflection": (
            (ref, srcs, K, with_pose(lambda p: p[2, :3, :3].copy_(rot))),
            InputError,
            ["poses[2]", "det(R) = +1"],
        ),
        "singular K": (
            (
                ref,
                srcs,
                torch.zeros(3, 3) + torch.tensor([[0, 0, 0], [0, 0, 0], [0, 0, 1.0]]),
                poses,
            ),
            InputError,
            ["K[0]", "invertible"],
        ),
        "K last row": (
            (ref, srcs, K + torch.tensor([[0, 0, 0], [0, 0, 0], [0.1, 0, 0]]), poses),
            InputError,
            ["K[0]", "last row"],
        ),
        "zero baseline": (
            (ref, srcs, K, with_pose(lambda p: p[1:].copy_(torch.eye(4)))),
            InputError,
            ["poses", "every source at zero baseline"],
        ),
        "no sources": ((ref, [], K, poses[:1]), InputError, ["srcs", "at least one source"]),
        "1 channel": ((ref[:1], srcs, K, poses), InputError, ["ref", "3 colour channels", "got 1"]),
        "4 channels": (
            (ref, [torch.cat([srcs[0], srcs[0][:1]]), srcs[1]], K, poses),
            InputError,
            ["srcs[0]", "got 4"],
        ),
        "numpy 4 channels": (
            (np.zeros((H, W, 4), np.uint8), srcs, K, poses),
            InputError,
            ["ref", "(H, W, 3)", "got 4"],
        ),
        "path": (("ref.png", srcs, K, poses), InputTypeError, ["ref", "not a path"]),
        "Path src": (
            (ref, [Path("a.png"), srcs[1]], K, poses),
            InputTypeError,
            ["srcs[0]", "not a path"],
        ),
        "list K": (
            (ref, srcs, [[1, 0, 0]], poses),
            InputTypeError,
            ["K", "torch.Tensor or numpy.ndarray"],
        ),
        "too small": (
            (ref[:, :20], [s[:, :20] for s in srcs], K, poses),
            InputError,
            ["ref", "at least 32x32"],
        ),
        "values 0..255 as float": ((ref * 255, srcs, K, poses), InputError, ["ref", "[0, 1]"]),
    }


CASES = _bad_cases()


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_raises_a_clear_error(name):
    args, exc, parts = CASES[name]
    _, K, poses = scene()
    full = list(args) + [K, poses][len(args) - 2 :]
    with pytest.raises(exc) as info:
        prepare_inputs(*full)
    msg = str(info.value)
    for part in parts:
        assert part in msg, (name, msg)


def test_errors_are_value_and_type_errors():
    assert issubclass(InputError, ValueError) and issubclass(InputTypeError, TypeError)


def test_weights_and_model_together_is_an_error(net, tmp_path):
    with pytest.raises(InputError, match="not both"):
        DepthPredictor(weights=tmp_path / "x.safetensors", model=net)
    with pytest.raises(InputTypeError, match="model"):
        DepthPredictor(model=torch.nn.Linear(2, 2))  # type: ignore[arg-type]


def test_cuda_when_unavailable_is_a_clear_error(net):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA; the error path is for machines without")
    with pytest.raises(InputError, match="device"):
        DepthPredictor(model=net, device="cuda")
