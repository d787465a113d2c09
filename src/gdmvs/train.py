"""Training: the sequence loss of eq. 9, the loop, checkpoints, resume and DDP.

Run ``gdmvs train`` (one process) or ``torchrun --nproc-per-node N -m gdmvs
train ...`` (DistributedDataParallel; gloo on CPU, nccl on GPU). Each rank
takes its slice of every global batch, so N processes with batch ``b``
compute the gradients of one process with batch ``N b``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from torch import Tensor, nn
from tqdm.auto import tqdm

from gdmvs.config import ModelConfig, preset
from gdmvs.errors import InputError
from gdmvs.model import GDPoseMVS, ModelOutput
from gdmvs.weights import load_model, save_model, write_safetensors

__all__ = [
    "TrainConfig",
    "elapsed_seconds",
    "evaluate",
    "normalized_inverse_depth",
    "sequence_loss",
    "train",
]


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs; saved beside its checkpoints.

    Attributes:
        out: run folder (checkpoints, CSV log, config).
        data: ``"synthetic"`` or a dataset root (MVSNet layout, see ``dataset``).
        dataset: ``"synthetic"``, ``"dtu"``, ``"blendedmvs"`` or ``"mvsnet"``.
        preset: model preset name (``gdmvs.config.PRESETS``).
        epochs: paper: 16.
        steps_per_epoch: optimiser steps per epoch.
        batch_size: global batch (split across ranks).
        lr: paper: 2e-4, halved every ``lr_halve_every`` epochs.
        lr_halve_every: paper: 4.
        weight_decay: AdamW weight decay.
        grad_clip: max gradient norm.
        gamma: sequence-loss decay (eq. 9).
        conf_weight: weight of the confidence BCE term.
        num_views: views per sample (reference + sources).
        height: training image height (synthetic).
        width: training image width (synthetic).
        seed: seeds the model's initialisation and a real dataset's order
            (procedural scenes are taken in order from ``synthetic_offset``, so
            from given weights on them it changes nothing).
        bf16: autocast to bfloat16.
        device: ``"cpu"``, ``"cuda"`` or ``None`` for cuda when available.
        eval_every: held-out evaluation every this many steps (0: only at the end).
        eval_scenes: held-out synthetic scenes used by that evaluation.
        checkpoint_every: write a checkpoint every this many steps (0: each epoch).
        num_workers: DataLoader worker processes rendering or reading samples.
        iters: ``(coarse, fine)`` iterations during training.
        model: an explicit model configuration (overrides ``preset``).
        loss: ``"inverse"`` (the paper's L1 on normalised inverse depth,
            clipped to [-1, 2]) or ``"log"`` (``|log d - log gt|``).
        weighting: ``"paper"`` (iteration ``k`` of each stage weighs
            ``gamma^k``) or ``"raft"`` (the last of all iterations weighs 1,
            each earlier one ``gamma`` times the next).
        search_weight: weight of the global-search term (``init="search"`` only).
        schedule: ``"step"`` (halve every ``lr_halve_every`` epochs) or
            ``"cosine"`` (linear warm-up, then cosine decay to 0).
        warmup_steps: linear warm-up steps of either schedule.
        init_weights: start from this weights file (every parameter whose name
            and shape match; the rest keep their initialisation).
        rigs: the synthetic rigs to draw from (see ``gdmvs.data.synthetic``).
        photo_textures: also texture synthetic surfaces with photographs.
        augment: per-view photometric augmentation of synthetic samples.
        synthetic_offset: seed of the first synthetic scene (a continuation
            run starts past the scenes its predecessor saw).
    """

    out: str = "runs/train"
    data: str = "synthetic"
    dataset: str = "synthetic"
    preset: str = "small"
    epochs: int = 16
    steps_per_epoch: int = 250
    batch_size: int = 4
    lr: float = 2e-4
    lr_halve_every: int = 4
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    gamma: float = 0.9
    conf_weight: float = 0.1
    num_views: int = 5
    height: int = 128
    width: int = 160
    seed: int = 0
    bf16: bool = False
    device: str | None = None
    eval_every: int = 0
    eval_scenes: int = 8
    checkpoint_every: int = 0
    num_workers: int = 0
    iters: tuple[int, int] = (8, 2)
    model: ModelConfig | None = None
    loss: str = "inverse"
    weighting: str = "paper"
    search_weight: float = 0.5
    schedule: str = "step"
    warmup_steps: int = 0
    init_weights: str | None = None
    rigs: tuple[str, ...] = ("ring", "forward")
    photo_textures: bool = False
    augment: bool = False
    synthetic_offset: int = 0

    def __post_init__(self) -> None:
        choices = {
            "loss": ("inverse", "log"),
            "weighting": ("paper", "raft"),
            "schedule": ("step", "cosine"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise InputError(
                    f"TrainConfig.{name}", f"one of {allowed}", repr(getattr(self, name))
                )


def normalized_inverse_depth(depth: Tensor, gt: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Normalise inverse depths by the ground truth's own inverse-depth range (per sample).

    The only place a depth range appears in gdmvs: the training loss (eq. 9).

    Args:
        depth: ``(B, H, W)`` predictions.
        gt: ``(B, H, W)`` ground truth.
        valid: ``(B, H, W)`` bool, where ``gt > 0``.

    Returns:
        ``(pred_n, gt_n)``, each ``(B, H, W)``; the ground truth maps to [0, 1].

    Example:
        >>> gt = torch.tensor([[[1.0, 2.0]]]); v = gt > 0
        >>> normalized_inverse_depth(gt, gt, v)[1]
        tensor([[[1., 0.]]])
    """
    inv_gt = torch.where(valid, 1.0 / gt.clamp_min(1e-12), torch.zeros_like(gt))
    big = torch.finfo(gt.dtype).max
    lo = torch.where(valid, inv_gt, torch.full_like(gt, big)).flatten(1).amin(1)
    hi = inv_gt.flatten(1).amax(1)
    # A sample with no valid pixel gets the unit range (its terms are masked anyway).
    empty = ~valid.flatten(1).any(1)
    lo = torch.where(empty, torch.zeros_like(lo), lo)
    hi = torch.where(empty, torch.ones_like(hi), hi)
    span = (hi - lo).clamp_min(1e-6 * hi.clamp_min(1e-12))[:, None, None]
    lo = lo[:, None, None]
    return (1.0 / depth.clamp_min(1e-12) - lo) / span, (inv_gt - lo) / span


def _subsample_gt(gt: Tensor, size: tuple[int, int]) -> Tensor:
    """Ground truth on a stride-s grid whose pixel ``j`` is input pixel ``s j``.

    ``(B, H, W) -> (B, h, w)`` with ``h = ceil(H / s)``: the network's coarse
    outputs follow that convention (docs/design.md), so this is exact, with no
    interpolation and no stretching.
    """
    H, W = gt.shape[-2:]
    h, w = size
    s = -(-H // h)
    if -(-H // s) != h or -(-W // s) != w:
        raise ValueError(f"ground truth {H}x{W} does not subsample to {h}x{w}")
    return gt[:, ::s, ::s]


def _masked_mean(err: Tensor, valid: Tensor) -> Tensor:
    """Mean over samples of per-sample means over ``valid`` (0 for a sample with none)."""
    v = valid.flatten(1)
    return ((err * valid).flatten(1).sum(1) / v.sum(1).clamp_min(1)).mean()


def _depth_error(pred: Tensor, gt: Tensor, loss: str) -> Tensor:
    """Per-pixel error ``(B, H, W)`` of one prediction (0 where ``gt <= 0``)."""
    valid = gt > 0
    if loss == "log":
        err = (pred.clamp_min(1e-12).log() - gt.clamp_min(1e-12).log()).abs()
    else:
        pn, gn = normalized_inverse_depth(pred, gt, valid)
        # Bounded: a prediction at the epipole (inverse depth without bound) or at
        # infinity costs at most what a gross error inside the range does.
        err = (pn.clamp(-1.0, 2.0) - gn).abs()
    return torch.where(valid, err, torch.zeros_like(err))


def search_loss(logits: Tensor, depth: Tensor, valid: Tensor, gt: Tensor) -> Tensor:
    """Cross-entropy of the global search against the ground truth's place on each segment.

    The target spreads over the two samples that bracket the true inverse
    depth, in proportion to how near each is (range-free: the samples come
    from the geometry).

    Args:
        logits: ``(B, S, N, M)`` correlation logits, ``-inf`` at padded samples.
        depth: ``(B, S, N, M)`` reference depth of each sample (increasing in M).
        valid: ``(B, S, N)`` the segment is visible.
        gt: ``(B, N)`` ground-truth depth at the same pixels, 0 where unknown.

    Returns:
        Scalar loss (0 where no pixel has a target).
    """
    inv = 1.0 / depth.clamp_min(1e-12)
    inv_gt = (1.0 / gt.clamp_min(1e-12))[:, None, :, None]
    M = inv.shape[-1]
    m = (inv >= inv_gt).sum(-1, keepdim=True) - 1
    ok = valid & (gt > 0)[:, None] & (m[..., 0] >= 0) & (m[..., 0] <= M - 2)
    m = m.clamp(0, M - 2)
    # Padded samples (a scene with shorter segments than its batch-mates') have
    # logit -inf: never a target, and masked before the product, or 0 * -inf
    # poisons the gradient.
    lo_logit, hi_logit = logits.gather(-1, m), logits.gather(-1, m + 1)
    ok = ok & torch.isfinite(lo_logit[..., 0]) & torch.isfinite(hi_logit[..., 0])
    a, b = inv.gather(-1, m), inv.gather(-1, m + 1)
    f = ((a - inv_gt) / (a - b).clamp_min(1e-12)).clamp(0, 1)
    logp = torch.log_softmax(logits, dim=-1)
    keep = ok[..., None]
    lo = torch.where(keep, logp.gather(-1, m), torch.zeros_like(f))
    hi = torch.where(keep, logp.gather(-1, m + 1), torch.zeros_like(f))
    nll = -((1 - f) * lo + f * hi)[..., 0]
    nll = torch.where(ok, nll, torch.zeros_like(nll))
    return nll.sum() / ok.sum().clamp_min(1)


def sequence_loss(
    out: ModelOutput,
    gt: Tensor,
    *,
    gamma: float = 0.9,
    conf_weight: float = 0.1,
    loss: str = "inverse",
    weighting: str = "paper",
    search_weight: float = 0.5,
) -> tuple[Tensor, dict[str, float]]:
    """Sequence loss over every iteration of both stages (eq. 9, or its variants).

    ``loss="inverse"``, ``weighting="paper"`` is the paper's: L1 on inverse
    depth normalised by the ground truth's own range, iteration ``k`` of each
    stage (from 0) weighing ``gamma^k``. The loss is a mean over samples of
    per-sample means, so a batch split across processes averages to the same
    value. A confidence head is trained beside it (BCE against "inverse-depth
    error below 5%"), and with ``init="search"`` the global search gets a
    cross-entropy term (:func:`search_loss`).

    Args:
        out: the model's output in training mode (every iteration upsampled).
        gt: ``(B, H, W)`` ground-truth depth, 0 where unknown.
        gamma: decay.
        conf_weight: weight of the confidence term.
        loss: ``"inverse"`` or ``"log"``.
        weighting: ``"paper"`` or ``"raft"``.
        search_weight: weight of the search term.

    Returns:
        ``(loss, parts)``: the scalar loss and its parts as floats.
    """
    total = gt.new_zeros(())
    parts: dict[str, float] = {}
    seq = [("coarse", k, p) for k, p in enumerate(out.coarse_depths)]
    seq += [("fine", k, p) for k, p in enumerate(out.fine_depths)]
    for j, (name, k, pred) in enumerate(seq):
        H, W = pred.shape[-2:]
        g = gt if gt.shape[-2:] == (H, W) else _subsample_gt(gt, (H, W))
        term = _masked_mean(_depth_error(pred.float(), g, loss), g > 0)
        w = gamma**k if weighting == "paper" else gamma ** (len(seq) - 1 - j)
        total = total + w * term
        parts[f"{name}_{k}"] = float(term.detach())
    if out.search is not None and search_weight > 0:
        h, w = out.init_depth.shape[-2:]
        hs, ws = out.search.size
        g = F.pad(_subsample_gt(gt, (h, w)), (0, ws - w, 0, hs - h)).reshape(gt.shape[0], -1)
        logits = out.search.logits.float()
        term = search_loss(logits, out.search.depth.float(), out.search.valid, g)
        total = total + search_weight * term
        parts["search"] = float(term.detach())
    valid = gt > 0
    rel = ((1.0 / out.depth.detach().clamp_min(1e-12)) * gt - 1).abs()
    target = (rel < 0.05).float()
    bce = F.binary_cross_entropy_with_logits(out.confidence_logits, target, reduction="none")
    conf = _masked_mean(bce, valid)
    parts["confidence"] = float(conf.detach())
    total = total + conf_weight * conf
    parts["loss"] = float(total.detach())
    return total, parts


@torch.no_grad()
def evaluate(
    model: GDPoseMVS, scenes: Sequence[Any], device: torch.device, bf16: bool = False
) -> dict[str, float]:
    """AbsRel and delta < 1.05 of the reference depth over held-out scenes.

    Args:
        model: the network (put in eval mode for the call).
        scenes: objects with ``images (V,3,H,W)``, ``K``, ``poses``, ``depths (V,H,W)``.
        device: where to run.
        bf16: autocast to bfloat16.

    Returns:
        ``{"abs_rel": ..., "delta_1.05": ...}`` pooled over all valid pixels.
    """
    was = model.training
    model.eval()
    abs_rel, inside, count = 0.0, 0.0, 0
    for s in scenes:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            out = model(s.images[None].to(device), s.K[None].to(device), s.poses[None].to(device))
        pred, gt = out.depth[0].float().cpu(), s.depths[0]
        valid = gt > 0
        ratio = pred[valid] / gt[valid]
        abs_rel += float((ratio - 1).abs().sum())
        inside += float((torch.maximum(ratio, 1 / ratio) < 1.05).sum())
        count += int(valid.sum())
    model.train(was)
    return {"abs_rel": abs_rel / max(count, 1), "delta_1.05": inside / max(count, 1)}


class _Dist:
    """Rank and world size from torchrun's environment; process group set up on demand."""

    def __init__(self, device: torch.device) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.enabled = self.world > 1
        if self.enabled and not torch.distributed.is_initialized():
            backend = "nccl" if device.type == "cuda" else "gloo"
            torch.distributed.init_process_group(backend)

    @property
    def main(self) -> bool:
        return self.rank == 0

    def close(self) -> None:
        if self.enabled and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def _device(cfg: TrainConfig) -> torch.device:
    if cfg.device:
        dev = torch.device(cfg.device)
    else:
        dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if dev.type == "cuda" and "LOCAL_RANK" in os.environ:
        dev = torch.device("cuda", int(os.environ["LOCAL_RANK"]))
        torch.cuda.set_device(dev)
    return dev


def _make_dataset(cfg: TrainConfig) -> torch.utils.data.Dataset[dict[str, Tensor]]:
    if cfg.dataset == "synthetic":
        from gdmvs.data.synthetic import SyntheticDataset

        length = cfg.epochs * cfg.steps_per_epoch * cfg.batch_size
        return SyntheticDataset(
            length,
            cfg.height,
            cfg.width,
            cfg.num_views,
            rigs=cfg.rigs,
            photo_textures=cfg.photo_textures,
            augment=cfg.augment,
            seed_offset=cfg.synthetic_offset,
        )
    from gdmvs.data import datasets

    if cfg.dataset == "dtu":
        return datasets.DTUDataset(cfg.data, split="train", num_views=cfg.num_views)
    if cfg.dataset == "blendedmvs":
        return datasets.BlendedMVSDataset(cfg.data, num_views=cfg.num_views)
    if cfg.dataset == "mvsnet":
        return datasets.MVSDataset(cfg.data, num_views=cfg.num_views)
    raise ValueError(f"dataset: expected synthetic, dtu, blendedmvs or mvsnet, got {cfg.dataset!r}")


def _batch_indices(cfg: TrainConfig, n_items: int, step: int, rank: int, world: int) -> list[int]:
    """This rank's sample indices for a global step.

    Synthetic items are all distinct scenes, taken in order; a real dataset
    is visited in a seeded permutation per epoch.
    """
    local = cfg.batch_size // world
    first = step * cfg.batch_size + rank * local
    if cfg.dataset == "synthetic":
        return list(range(first, first + local))
    epoch, within = divmod(step, cfg.steps_per_epoch)
    g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)
    reps = math.ceil(cfg.steps_per_epoch * cfg.batch_size / n_items)
    perm = torch.cat([torch.randperm(n_items, generator=g) for _ in range(reps)])
    start = within * cfg.batch_size + rank * local
    return [int(i) for i in perm[start : start + local]]


def _collate(items: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def _lr(cfg: TrainConfig, step: int) -> float:
    warm = min(1.0, (step + 1) / cfg.warmup_steps) if cfg.warmup_steps else 1.0
    if cfg.schedule == "cosine":
        total = cfg.epochs * cfg.steps_per_epoch
        progress = min(1.0, max(0, step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps))
        return cfg.lr * warm * 0.5 * (1 + math.cos(math.pi * progress))
    return cfg.lr * warm * 0.5 ** ((step // cfg.steps_per_epoch) // cfg.lr_halve_every)


def _load_matching(model: GDPoseMVS, path: str) -> int:
    """Copy every parameter of a weights file whose name and shape match; returns the count."""
    src = load_model(path).state_dict()
    own = model.state_dict()
    same = {k: v for k, v in src.items() if k in own and own[k].shape == v.shape}
    model.load_state_dict(same, strict=False)
    return len(same)


def _save_optimizer(opt: torch.optim.Optimizer, step: int, path: Path) -> None:
    """Optimizer state and RNG state as safetensors (no pickle), written atomically."""
    state = opt.state_dict()
    tensors: dict[str, Tensor] = {"rng_cpu": torch.get_rng_state()}
    scalars: dict[str, Any] = {}
    for pid, st in state["state"].items():
        for k, v in st.items():
            if isinstance(v, Tensor):
                tensors[f"state.{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{k}"] = v
    meta = {
        "param_groups": json.dumps(state["param_groups"]),
        "scalars": json.dumps(scalars),
        "step": str(step),
    }
    write_safetensors(tensors, path, meta)


def _load_optimizer(opt: torch.optim.Optimizer, path: Path) -> int:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    tensors = load_file(str(path))
    torch.set_rng_state(tensors.pop("rng_cpu"))
    state: dict[int, dict[str, Any]] = {}
    for name, v in tensors.items():
        _, pid, k = name.split(".", 2)
        state.setdefault(int(pid), {})[k] = v
    for key, v in json.loads(meta["scalars"]).items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    opt.load_state_dict({"state": state, "param_groups": json.loads(meta["param_groups"])})
    return int(meta["step"])


# A run folder's files (docs in train()).
_CHECKPOINT, _OPTIMIZER, _LOG, _FINAL = (
    "checkpoint.safetensors",
    "optimizer.safetensors",
    "log.csv",
    "final.safetensors",
)

# What log.csv holds, one row per optimiser step (held-out metrics on scoring steps only).
LOG_FIELDS = (
    "step",
    "epoch",
    "lr",
    "loss",
    "coarse_0",
    "fine_last",
    "confidence",
    "search",
    "abs_rel",
    "delta_1.05",
    "seconds",
)


@dataclass
class _Run:
    """What a training run is built from: the model, its optimiser and data, the files."""

    cfg: TrainConfig
    device: torch.device
    dist: _Dist
    model: GDPoseMVS
    net: nn.Module  # the model, wrapped in DistributedDataParallel when distributed
    opt: torch.optim.Optimizer
    dataset: torch.utils.data.Dataset[dict[str, Tensor]]
    heldout: list[Any]
    out: Path
    step: int  # optimiser steps taken so far

    @property
    def checkpoint_path(self) -> Path:
        return self.out / _CHECKPOINT

    @property
    def optimizer_path(self) -> Path:
        return self.out / _OPTIMIZER

    @property
    def log_path(self) -> Path:
        return self.out / _LOG


def _build(cfg: TrainConfig, resume: bool) -> _Run:
    """Device, processes, model (fresh, initialised or resumed), optimiser, data, held-out set."""
    device = _device(cfg)
    dist = _Dist(device)
    if cfg.batch_size % dist.world:
        raise ValueError(
            f"batch_size: expected a multiple of the world size {dist.world}, got {cfg.batch_size}"
        )
    out = Path(cfg.out)
    if dist.main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
    torch.manual_seed(cfg.seed)
    model_cfg: ModelConfig = cfg.model or preset(cfg.preset)
    model = load_model(out / _CHECKPOINT) if resume else GDPoseMVS(model_cfg)
    if cfg.init_weights and not resume:
        _load_matching(model, cfg.init_weights)
    model = model.to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step = _load_optimizer(opt, out / _OPTIMIZER) if resume else 0
    net: nn.Module = model
    if dist.enabled:
        net = nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    dataset = _make_dataset(cfg)
    heldout: list[Any] = []
    if dist.main and cfg.eval_scenes:
        from gdmvs.data.synthetic import heldout_scenes

        heldout = heldout_scenes(cfg.eval_scenes, cfg.height, cfg.width, cfg.num_views)
    return _Run(cfg, device, dist, model, net, opt, dataset, heldout, out, step)


def _loader(run: _Run, stop: int) -> torch.utils.data.DataLoader[dict[str, Tensor]]:
    """The batches of steps ``run.step .. stop - 1``, this rank's slice of each.

    The batch order is a pure function of the step, so workers and resumes see the same data.
    """
    cfg, dist = run.cfg, run.dist
    n_items = len(run.dataset)  # type: ignore[arg-type]
    order = [_batch_indices(cfg, n_items, k, dist.rank, dist.world) for k in range(run.step, stop)]
    return torch.utils.data.DataLoader(
        run.dataset,
        batch_sampler=order,
        num_workers=cfg.num_workers,
        collate_fn=_collate,
        pin_memory=run.device.type == "cuda",
        persistent_workers=False,
    )


def _step(run: _Run, batch: dict[str, Tensor]) -> dict[str, float]:
    """One optimiser step on ``batch``: forward, sequence loss, backward, clip, update.

    Returns:
        The loss parts (``sequence_loss``'s second output).
    """
    cfg = run.cfg
    for group in run.opt.param_groups:
        group["lr"] = _lr(cfg, run.step)
    batch = {k: v.to(run.device, non_blocking=True) for k, v in batch.items()}
    with torch.autocast(run.device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
        output = run.net(
            batch["images"], batch["K"], batch["poses"], iters=cfg.iters, return_all=True
        )
    loss, parts = sequence_loss(
        output,
        batch["depths"][:, 0],
        gamma=cfg.gamma,
        conf_weight=cfg.conf_weight,
        loss=cfg.loss,
        weighting=cfg.weighting,
        search_weight=cfg.search_weight,
    )
    run.opt.zero_grad(set_to_none=True)
    torch.autograd.backward(loss)
    torch.nn.utils.clip_grad_norm_(run.model.parameters(), cfg.grad_clip)
    run.opt.step()
    run.step += 1
    return parts


def _start_log(run: _Run, resume: bool) -> None:
    """Write log.csv's header, unless a resumed run appends to its log."""
    if run.dist.main and not (resume and run.log_path.exists()):
        with run.log_path.open("w", newline="") as f:
            csv.writer(f).writerow(LOG_FIELDS)


def _log(run: _Run, parts: dict[str, float], metrics: dict[str, float], seconds: float) -> None:
    """Append the step just taken to log.csv (``LOG_FIELDS``)."""
    cfg, step = run.cfg, run.step
    row = [
        step,
        (step - 1) // cfg.steps_per_epoch,
        _lr(cfg, step - 1),
        parts["loss"],
        parts.get("coarse_0", float("nan")),
        parts.get(f"fine_{cfg.iters[1] - 1}", float("nan")),
        parts["confidence"],
        parts.get("search", ""),
        metrics.get("abs_rel", ""),
        metrics.get("delta_1.05", ""),
        round(seconds, 2),
    ]
    with run.log_path.open("a", newline="") as f:
        csv.writer(f).writerow(row)


def _checkpoint(run: _Run) -> None:
    """Save the model (with its provenance) and the optimiser, to resume from this step."""
    cfg = run.cfg
    prov = {
        "train_config": dataclasses.asdict(cfg),
        "step": run.step,
        "epoch": run.step / cfg.steps_per_epoch,
    }
    save_model(run.model, run.checkpoint_path, metadata=prov)
    _save_optimizer(run.opt, run.step, run.optimizer_path)


def elapsed_seconds(log: str | os.PathLike[str]) -> dict[int, float]:
    r"""Step -> wall seconds since a run started, from its ``log.csv``.

    Each process logs the seconds since it started, so a resumed run's clock
    restarts; here the earlier processes' time is added back.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "log.csv"
        >>> _ = path.write_text("step,seconds\n1,10\n2,20\n3,5\n")  # resumed after step 2
        >>> elapsed_seconds(path)
        {1: 10.0, 2: 20.0, 3: 25.0}
    """
    seconds: dict[int, float] = {}
    offset = last = 0.0
    with open(log, newline="") as f:
        for row in csv.DictReader(f):
            s = float(row["seconds"])
            if s < last:  # the clock restarted on --resume
                offset += last
            last = s
            seconds[int(row["step"])] = offset + s
    return seconds


def _due(every: int, step: int, stop: int) -> bool:
    """Whether a hook that runs every ``every`` steps (0: never) and at the end runs now."""
    return (every > 0 and step % every == 0) or step == stop


def train(
    cfg: TrainConfig,
    resume: bool = False,
    max_steps: int | None = None,
    progress: bool = True,
    on_step: Callable[[int, GDPoseMVS], None] | None = None,
) -> GDPoseMVS:
    """Train a model; write checkpoints, a CSV log and the final weights under ``cfg.out``.

    The recipe: ``_build`` (model, optimiser, data), then for each batch
    ``_step`` and the hooks: ``on_step``, scoring on the held-out scenes
    (every ``cfg.eval_every`` steps and at the end), ``_log`` and
    ``_checkpoint`` (every ``cfg.checkpoint_every`` steps, at each epoch's
    end and at the end); rank 0 alone scores, logs and saves.

    Files in ``cfg.out``: ``train_config.json``, ``checkpoint.safetensors``
    (model + config + provenance) with ``optimizer.safetensors`` beside it,
    ``log.csv`` (``LOG_FIELDS``: step, epoch, lr, loss parts, held-out
    metrics, seconds since this process started) and ``final.safetensors``.

    Args:
        cfg: the run's configuration.
        resume: continue from ``cfg.out/checkpoint.safetensors``; the result is
            identical to an uninterrupted run.
        max_steps: stop after this global step (to split a run across sessions).
        progress: show a progress bar (rank 0).
        on_step: called after every optimiser step with ``(step, model)``.

    Returns:
        The trained model (unwrapped), in train mode.
    """
    run = _build(cfg, resume)
    total = cfg.epochs * cfg.steps_per_epoch
    stop = min(total, max_steps) if max_steps is not None else total
    _start_log(run, resume)
    main = run.dist.main
    bar = tqdm(
        total=stop, initial=run.step, disable=not (progress and main), desc="train", unit="step"
    )
    every = cfg.checkpoint_every or cfg.steps_per_epoch
    t0 = time.time()
    for batch in _loader(run, stop):
        parts = _step(run, batch)
        bar.update(1)
        bar.set_postfix(loss=f"{parts['loss']:.4f}")
        if on_step is not None:
            on_step(run.step, run.model)
        if not main:
            continue
        metrics: dict[str, float] = {}
        if run.heldout and _due(cfg.eval_every, run.step, stop):
            metrics = evaluate(run.model, run.heldout, run.device, cfg.bf16)
        _log(run, parts, metrics, time.time() - t0)
        if _due(every, run.step, stop) or run.step % cfg.steps_per_epoch == 0:
            _checkpoint(run)
    bar.close()
    if main and run.step == total:
        save_model(
            run.model,
            run.out / _FINAL,
            metadata={"train_config": dataclasses.asdict(cfg), "step": run.step},
        )
    if run.dist.enabled:
        torch.distributed.barrier()
    run.dist.close()
    return run.model
