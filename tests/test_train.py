"""Training: the loss, overfitting one scene, exact resume, and DDP equivalence."""

from __future__ import annotations

import itertools
import os
import socket
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from _tiny import TINY
from gdmvs.data.synthetic import render_scene
from gdmvs.model import GDPoseMVS, ModelOutput
from gdmvs.train import TrainConfig, normalized_inverse_depth, sequence_loss, train
from gdmvs.weights import load_model


def base_cfg(out: Path, **kw) -> TrainConfig:
    cfg = TrainConfig(
        out=str(out),
        model=TINY,
        epochs=2,
        steps_per_epoch=2,
        batch_size=2,
        num_views=3,
        height=32,
        width=48,
        eval_scenes=0,
        iters=(3, 2),
        lr=1e-3,
        lr_halve_every=1,
    )
    return replace(cfg, **kw)


def fake_output(depth: torch.Tensor) -> ModelOutput:
    return ModelOutput(
        depth=depth,
        confidence=torch.ones_like(depth),
        confidence_logits=torch.full_like(depth, 20.0),
        coarse_depths=[depth[:, ::4, ::4]],  # coarse pixel j is input pixel 4 j
        fine_depths=[depth, depth],
        init_depth=depth,
        scale=torch.ones(1),
    )


def test_normalised_inverse_depth_uses_the_ground_truth_range():
    gt = torch.tensor([[[1.0, 2.0], [4.0, 0.0]]])
    _, gn = normalized_inverse_depth(gt.clamp_min(1), gt, gt > 0)
    assert torch.allclose(gn[0, 0], torch.tensor([1.0, 1 / 3]))
    assert float(gn[0, 1, 0]) == 0.0


def test_sequence_loss_is_zero_for_the_truth_and_weights_iterations():
    gt = torch.rand(2, 16, 16) + 1
    loss, parts = sequence_loss(fake_output(gt), gt)
    assert parts["fine_0"] == 0 and parts["coarse_0"] == 0 and float(loss) < 1e-6
    worse = fake_output(gt)
    worse.fine_depths = [gt, gt * 2]
    _, p2 = sequence_loss(worse, gt, gamma=0.5)
    assert p2["fine_1"] > 0 and abs(p2["loss"] - 0.5 * p2["fine_1"] - 0.1 * p2["confidence"]) < 1e-6


@pytest.mark.slow
def test_overfits_a_single_tiny_scene():
    torch.manual_seed(0)
    s = render_scene(5, 64, 80, 3)
    net = GDPoseMVS(TINY).train()
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(200):
        out = net(s.images[None], s.K[None], s.poses[None])
        loss, _ = sequence_loss(out, s.depths[None, 0])
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        losses.append(float(loss.detach()))
    assert sum(losses[-20:]) / 20 < losses[0] / 5, (losses[0], losses[-20:])


def test_resume_gives_the_same_weights_as_an_uninterrupted_run(tmp_path):
    full = train(base_cfg(tmp_path / "a"), progress=False)
    train(base_cfg(tmp_path / "b"), max_steps=1, progress=False)
    assert not (tmp_path / "b" / "final.safetensors").exists()
    train(base_cfg(tmp_path / "b"), resume=True, progress=False)
    resumed = load_model(tmp_path / "b" / "final.safetensors")
    for (k, v), (_, w) in zip(full.state_dict().items(), resumed.state_dict().items(), strict=True):
        assert torch.equal(v, w), k
    rows = (tmp_path / "b" / "log.csv").read_text().splitlines()
    assert len(rows) == 1 + 4 and rows[-1].startswith("4,")
    for name in ("checkpoint.safetensors", "optimizer.safetensors", "train_config.json"):
        assert (tmp_path / "b" / name).exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _grad_worker(rank: int, world: int, port: int, out: str, result: str) -> None:
    os.environ.update(
        RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port)
    )
    torch.set_num_threads(1)
    grads: dict[str, torch.Tensor] = {}

    def keep(step: int, model: GDPoseMVS) -> None:
        grads.update({n: p.grad.detach().clone() for n, p in model.named_parameters()})

    train(
        base_cfg(Path(out), batch_size=4, grad_clip=1e9), max_steps=1, progress=False, on_step=keep
    )
    if rank == 0:
        torch.save(grads, result)


def test_ddp_on_two_cpu_processes_equals_one_process_on_the_whole_batch(tmp_path):
    mp.spawn(
        _grad_worker,
        args=(2, _free_port(), str(tmp_path / "ddp"), str(tmp_path / "ddp.pt")),
        nprocs=2,
    )
    os.environ.pop("RANK", None)
    single: dict[str, torch.Tensor] = {}
    train(
        base_cfg(tmp_path / "one", batch_size=4, grad_clip=1e9),
        max_steps=1,
        progress=False,
        on_step=lambda s, m: single.update(
            {n: p.grad.detach().clone() for n, p in m.named_parameters()}
        ),
    )
    ddp = torch.load(tmp_path / "ddp.pt", weights_only=True)
    assert ddp.keys() == single.keys()
    for name, g in single.items():
        assert torch.allclose(ddp[name], g, rtol=1e-4, atol=1e-6), name


@pytest.mark.slow
def test_torchrun_launches_the_cli(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    src = Path(__file__).resolve().parents[1] / "src"
    env["PYTHONPATH"] = f"{src}{os.pathsep}{env.get('PYTHONPATH', '')}"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc-per-node",
        "2",
        "--master-port",
        str(_free_port()),
        "-m",
        "gdmvs",
        "train",
        "--preset",
        "small",
        "--out",
        str(tmp_path / "run"),
        "--epochs",
        "1",
        "--steps-per-epoch",
        "1",
        "--batch-size",
        "2",
        "--views",
        "3",
        "--height",
        "32",
        "--width",
        "48",
        "--eval-scenes",
        "0",
        "--no-progress",
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert load_model(tmp_path / "run" / "final.safetensors") is not None


def test_data_workers_give_the_same_run(tmp_path):
    a = train(base_cfg(tmp_path / "a", epochs=1), progress=False)
    b = train(base_cfg(tmp_path / "b", epochs=1, num_workers=2), progress=False)
    for (k, v), (_, w) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(v, w), k


def test_loss_variants_and_weightings():
    gt = torch.rand(1, 16, 16) + 1
    out = fake_output(gt)
    out.coarse_depths = [gt[:, ::4, ::4] * 2]  # coarse iteration 0 is off by log 2
    out.fine_depths = [gt, gt * 1.5]  # fine iteration 1 off by 1.5x
    _, p = sequence_loss(out, gt, gamma=0.5, loss="log", weighting="paper")
    assert p["coarse_0"] == pytest.approx(float(torch.log(torch.tensor(2.0))), rel=1e-5)
    assert p["fine_1"] == pytest.approx(float(torch.log(torch.tensor(1.5))), rel=1e-5)
    # paper: gamma^k per stage (coarse_0 and fine_0 weigh 1, fine_1 weighs 0.5).
    assert p["loss"] == pytest.approx(p["coarse_0"] + 0.5 * p["fine_1"] + 0.1 * p["confidence"])
    # raft: over the whole sequence (coarse_0, fine_0, fine_1) the last weighs 1.
    _, r = sequence_loss(out, gt, gamma=0.5, loss="log", weighting="raft")
    assert r["loss"] == pytest.approx(0.25 * r["coarse_0"] + r["fine_1"] + 0.1 * r["confidence"])
    # The log loss is scale-free: the same relative errors at another scale cost the same.
    s = fake_output(gt * 1e3)
    s.coarse_depths, s.fine_depths = (
        [c * 1e3 for c in out.coarse_depths],
        [f * 1e3 for f in out.fine_depths],
    )
    _, q = sequence_loss(s, gt * 1e3, gamma=0.5, loss="log")
    assert q["coarse_0"] == pytest.approx(p["coarse_0"], rel=1e-5)
    with pytest.raises(ValueError, match=r"TrainConfig\.loss"):
        TrainConfig(loss="l2")
    with pytest.raises(ValueError, match=r"TrainConfig\.weighting"):
        TrainConfig(weighting="uniform")


def test_cosine_schedule_with_warmup():
    from gdmvs.train import _lr

    cfg = TrainConfig(lr=1e-3, epochs=1, steps_per_epoch=100, schedule="cosine", warmup_steps=10)
    lrs = [_lr(cfg, k) for k in range(100)]
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)
    assert all(a < b for a, b in itertools.pairwise(lrs[:10]))
    assert all(a >= b for a, b in itertools.pairwise(lrs[9:]))
    assert lrs[-1] < 1e-6
    step = TrainConfig(lr=1e-3, steps_per_epoch=10, lr_halve_every=1)
    assert _lr(step, 9) == 1e-3 and _lr(step, 10) == 5e-4


def test_init_weights_copies_matching_parameters(tmp_path):
    from gdmvs.train import _load_matching
    from gdmvs.weights import save_model

    torch.manual_seed(3)
    src = GDPoseMVS(TINY)
    save_model(src, tmp_path / "src.safetensors")
    torch.manual_seed(4)
    dst = GDPoseMVS(TINY.replace(init="search"))  # one parameter more: the search temperature
    n = _load_matching(dst, str(tmp_path / "src.safetensors"))
    assert n == len(src.state_dict())
    for name, t in src.state_dict().items():
        assert torch.equal(dst.state_dict()[name], t)
    assert dst.search_log_temp is not None


def test_a_short_run_with_every_new_option(tmp_path):
    pytest.importorskip("skimage")
    cfg = base_cfg(
        tmp_path / "run",
        model=TINY.replace(init="search"),
        loss="log",
        weighting="raft",
        schedule="cosine",
        warmup_steps=1,
        rigs=("stereo", "ring"),
        photo_textures=True,
        augment=True,
        synthetic_offset=500,
        epochs=1,
    )
    seen = []
    model = train(cfg, progress=False, on_step=lambda k, m: seen.append(k))
    assert seen == [1, 2]
    log = (tmp_path / "run" / "log.csv").read_text().splitlines()
    header = log[0].split(",")
    assert "search" in header
    row = dict(zip(header, log[-1].split(","), strict=True))
    assert float(row["search"]) > 0 and torch.isfinite(torch.tensor(float(row["loss"])))
    assert load_model(tmp_path / "run" / "final.safetensors").config.init == "search"
    assert isinstance(model, GDPoseMVS)


def test_search_loss_brackets_the_truth_and_ignores_padded_samples():
    from gdmvs.train import search_loss

    # Pixel 0: inverse depths 1, .5, .25 and the truth at .75, halfway between samples 0
    # and 1. Pixel 1: its segment ends behind the camera (depth 0, inverse 1e12, as a
    # segment's far end can), repeated by the padding; the truth at inverse .6 is then
    # "bracketed" by samples 2 and 3, the padded one: no target there.
    depth = torch.tensor([[1.0, 2.0, 4.0, 4.0], [1.0, 2.0, 0.0, 0.0]]).reshape(1, 1, 2, 4)
    logits = torch.tensor([0.0, 3.0, 1.0, float("-inf")]).expand(1, 1, 2, 4).clone()
    logits.requires_grad_(True)
    valid = torch.ones(1, 1, 2, dtype=torch.bool)
    gt = torch.tensor([[1 / 0.75, 1 / 0.6]])
    loss = search_loss(logits, depth, valid, gt)
    logp = torch.log_softmax(logits[0, 0, 0], -1)
    assert torch.isclose(loss, -(0.5 * logp[0] + 0.5 * logp[1]))  # pixel 1 has no target
    loss.backward()
    assert logits.grad is not None and torch.isfinite(logits.grad).all()
