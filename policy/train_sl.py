"""Stage-1 supervised training: ε-MSE over all K + 1 labelled actions of each state in one pass.

``train(states, task, out_dir, config)`` is the library entry point behind
``deformpam train sl``. It is seeded (every batch's subsample, augmentation, noise and
timesteps derive from ``(seed, epoch, iteration, rank)``, so nothing but counters needs
saving), resumable from ``out_dir``, runs on CUDA when present, and under ``torchrun``
with DistributedDataParallel (NCCL on GPUs, gloo on CPUs).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from hardware.errors import ConfigError, UsageError
from hardware.files import atomic_write
from hardware.tasks import TaskSpec, get_task
from policy.checkpoint import (
    CheckpointError,
    check_compatible,
    compare,
    describe,
    digest,
    read_meta,
    save_policy,
)
from policy.config import DiffusionConfig, ModelConfig, read_config, to_dict
from policy.data import AugmentConfig, Batch, SLState, collate, prepare_states, split_by_trial, trial_of
from policy.diffusion import Diffusion
from policy.model import DiffusionPolicy, build_net, resolve_device, weights_bytes
from policy.network import PolicyNet
from policy.training_ui import plot_losses, progress_bar

#: Epochs when training on a CPU and ``epochs`` is not given (the paper's 2000 is a GPU figure).
CPU_DEFAULT_EPOCHS = 150
GPU_DEFAULT_EPOCHS = 2000
#: Learning rates when ``lr`` is not given: the paper's 1e-4 for its long GPU schedule; the short CPU
#: schedule (~1000 steps) learns ~3x faster at 1e-3 (measured, docs/decisions/0036-cpu-schedule-lr-1e-3.md).
GPU_DEFAULT_LR = 1e-4
CPU_DEFAULT_LR = 1e-3
TRAIN_STATE_FILE = "train_state.safetensors"
TRAIN_META_FILE = "train_state.json"


@dataclass(frozen=True)
class TrainConfig:
    """Stage-1 training settings (saved with the checkpoint).

    epochs: passes over the training states; None = 2000 on CUDA, ``CPU_DEFAULT_EPOCHS`` on CPU.
    batch_size: states per optimiser step (all ranks together); each state brings all its actions.
    lr / weight_decay / betas: AdamW; the lr follows a linear warm-up then a cosine decay to 0.
        lr None = 1e-4 on CUDA (the paper's), 1e-3 on CPU (its short schedule; measured).
    warmup_steps: optimiser steps of linear warm-up (capped at 5 % of the run).
    grad_clip: max global gradient norm (None = off).
    ema_decay: exponential moving average of the weights (None = off); the saved model is the EMA.
    val_fraction: share of trials held out for validation loss.
    save_every: epochs between checkpoints (the final epoch is always saved).
    seed: everything random in training derives from it.
    device: "auto" (CUDA when present), "cpu", "cuda", "cuda:1", ...
    progress: show a rich progress bar (rank 0 only).
    resume: continue from ``out_dir`` when it holds a training state.
    init_from: a stage-1 checkpoint folder whose weights start the run (a warm start, e.g. SL+SL from
        the SL model); its network config must be this run's. A resumable state in ``out_dir`` wins.
    noise_draws: noise draws (and timesteps) per labelled action in each step, all in one pass over one
        encoding: lower-variance gradients for little extra cost (measured, docs/decisions/0044-four-noise-draws-per-label.md).
    low_noise_weight: an x0-predicting model's x0-MSE is weighted by clamp(SNR_t, 1, this): plain x0-MSE
        spends its gradient on high noise, where the error is the modes' spread and cannot fall, while the
        precision of a sample is made at low noise (best fit of 1-5000: 100, docs/decisions/0047-low-noise-weight-kept-at-1.md). The
        default stays 1 (plain x0-MSE) until stage 2 on top of a weighted model is measured: on the CPU toy
        RAS picked the preferred mode in 0.75 of held-out states against 0.8+ with W = 1.
    model / diffusion / augment: None = the task's defaults.
    """

    epochs: int | None = None
    batch_size: int = 30
    lr: float | None = None
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 100
    grad_clip: float | None = 1.0
    ema_decay: float | None = 0.999
    val_fraction: float = 0.1
    save_every: int = 10
    seed: int = 0
    device: str = "auto"
    progress: bool = True
    resume: bool = True
    init_from: str | None = None
    noise_draws: int = 4
    low_noise_weight: float = 1.0
    model: ModelConfig | None = None
    diffusion: DiffusionConfig | None = None
    augment: AugmentConfig | None = None

    def __post_init__(self) -> None:
        if not self.low_noise_weight >= 1.0:  # written so that NaN fails too
            raise ConfigError(f"low_noise_weight must be >= 1 (1 = plain x0-MSE), got {self.low_noise_weight}")

    def resolved(self, task: TaskSpec, device: torch.device) -> TrainConfig:
        """Fill in every default that depends on the task or device."""
        epochs = self.epochs
        if epochs is None:
            epochs = GPU_DEFAULT_EPOCHS if device.type == "cuda" else CPU_DEFAULT_EPOCHS
        lr = self.lr
        if lr is None:
            lr = GPU_DEFAULT_LR if device.type == "cuda" else CPU_DEFAULT_LR
        return replace(self, epochs=int(epochs), lr=float(lr), model=self.model or ModelConfig.for_task(task),
                       diffusion=self.diffusion or DiffusionConfig(),
                       augment=self.augment or AugmentConfig.for_task(task, (self.model or ModelConfig.for_task(task)).canonical_yaw))


# -- loss --------------------------------------------------------------------------------------------

def _generator(*key: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(np.random.SeedSequence(list(key)).generate_state(1)[0]))


def noise_and_timesteps(shape: torch.Size, train_steps: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Independent noise and timestep for every action of every state (drawn on CPU: device-independent)."""
    noise = torch.randn(shape, generator=gen)
    t = torch.randint(0, train_steps, shape[:2], generator=gen)
    return noise, t


def sl_loss(net: torch.nn.Module, diffusion: Diffusion, batch: Batch, noise: torch.Tensor, t: torch.Tensor,
            parallel: bool = True, self_condition: bool = False, low_noise_weight: float = 1.0) -> torch.Tensor:
    """Masked ε-MSE (x0-MSE for an x0-predicting model). ``parallel``: all actions of a state in one pass
    over one encoder call; otherwise a loop over the actions, re-encoding the cloud each time (the
    benchmark's baseline). ``self_condition``: this batch conditions on a no-grad first estimate."""
    x_t = diffusion.add_noise(batch.actions, noise, t)
    cfg = _cfg(net)
    centre = batch.centre if cfg.condition_on_centre else None
    if cfg.prediction == "sample":  # x0-MSE on the raw output (the ε it implies explodes at t -> 0)
        inner = net.module if hasattr(net, "module") else net
        if parallel and inner is net:
            x0 = net.predict(batch.xyz, x_t, t, centre, self_condition)[1]
        else:  # DDP wraps forward only: the raw prediction from the ε it returns
            eps = (net(batch.xyz, x_t, t, centre, self_condition) if parallel else
                   torch.cat([net(batch.xyz, x_t[:, k:k + 1], t[:, k:k + 1], centre) for k in range(x_t.shape[1])], dim=1))
            a = diffusion.alphas_cumprod(eps.device)[t][..., None, None]
            x0 = (x_t - (1.0 - a).sqrt() * eps) / a.sqrt()
        per_action = (x0 - batch.actions).square().mean(dim=(-1, -2))
        if low_noise_weight > 1.0:  # clamp(SNR, 1, w): more weight where precision is made (TrainConfig)
            a = diffusion.alphas_cumprod(per_action.device)[t].float()
            per_action = per_action * (a / (1.0 - a)).clamp(1.0, low_noise_weight)
        return (per_action * batch.mask).sum() / batch.mask.sum().clamp(min=1.0)
    if parallel:
        eps = net(batch.xyz, x_t, t, centre)
    else:
        eps = torch.cat([net(batch.xyz, x_t[:, k:k + 1], t[:, k:k + 1], centre) for k in range(x_t.shape[1])], dim=1)
    per_action = (eps - noise).square().mean(dim=(-1, -2))
    return (per_action * batch.mask).sum() / batch.mask.sum().clamp(min=1.0)


def _cfg(net: torch.nn.Module) -> ModelConfig:
    return (net.module if hasattr(net, "module") else net).cfg


# -- EMA ---------------------------------------------------------------------------------------------

class EMA:
    """Shadow weights with the usual warm-up: decay_t = min(decay, (1 + t) / (10 + t))."""

    def __init__(self, net: torch.nn.Module, decay: float):
        self.decay = decay
        self.shadow = {k: v.detach().clone() for k, v in net.state_dict().items()}

    @torch.no_grad()
    def update(self, net: torch.nn.Module, step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))
        for k, v in net.state_dict().items():
            if v.dtype.is_floating_point:
                self.shadow[k].mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                self.shadow[k].copy_(v)

    def copy_to(self, net: torch.nn.Module) -> None:
        net.load_state_dict(self.shadow)


# -- training state on disk (safetensors + JSON, never pickle) ------------------------------------

def _flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"opt.{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(pid), {})[k] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for name, v in tensors.items():
        if name.startswith("opt."):
            _, pid, key = name.split(".", 2)
            state.setdefault(int(pid), {})[key] = v
    for pid, kv in meta["scalars"].items():
        state.setdefault(int(pid), {}).update(kv)
    groups = [{**g, "betas": tuple(g["betas"])} if "betas" in g else g for g in meta["param_groups"]]
    return {"state": state, "param_groups": groups}


def save_train_state(out: Path, net: PolicyNet, ema: EMA | None, opt: torch.optim.Optimizer, info: dict) -> None:
    tensors = {f"net.{k}": v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    if ema is not None:
        tensors.update({f"ema.{k}": v.detach().cpu().contiguous() for k, v in ema.shadow.items()})
    opt_t, opt_meta = _flatten_optimizer(opt)
    tensors.update(opt_t)
    blob = st_save(tensors)
    info = {**info, "optimizer": opt_meta, "bytes": len(blob), "sha256": digest(blob)}
    atomic_write(out / TRAIN_STATE_FILE, blob)
    atomic_write(out / TRAIN_META_FILE, (json.dumps(info, indent=2) + "\n").encode())


def load_train_state(out: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    meta_path, blob_path = out / TRAIN_META_FILE, out / TRAIN_STATE_FILE
    try:
        info = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"training state {meta_path} cannot be read ({exc}); remove {out} or set resume=False") from None
    blob = blob_path.read_bytes() if blob_path.is_file() else b""
    if len(blob) != info.get("bytes") or digest(blob) != info.get("sha256"):
        raise CheckpointError(f"training state {blob_path} is missing, truncated or corrupt "
                              f"({len(blob)} bytes, expected {info.get('bytes')}); remove it or set resume=False")
    return st_load(blob), info


# -- plotting ----------------------------------------------------------------------------------------

# -- the trainer -------------------------------------------------------------------------------------

@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    created: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_pref: str) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() and device_pref != "cpu"
    created = False
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
        created = True
    return _Dist(rank=rank, world=world, local_rank=local, created=created)


@contextlib.contextmanager
def distributed(device_pref: str) -> Iterator[_Dist]:
    """The process group of a torchrun launch (or a single-process stand-in), torn down afterwards
    if this process created it: shared by the stage-1 and DPO trainers."""
    dd = _init_distributed(device_pref)
    try:
        yield dd
    finally:
        if dd.created and dist.is_initialized():
            dist.destroy_process_group()


def rank_device(pref: str, dd: _Dist) -> torch.device:
    """Under torchrun each rank takes its local GPU (or the CPU); else the configured device."""
    if dd.world <= 1:
        return resolve_device(pref)
    if torch.cuda.is_available() and pref != "cpu":
        dev = torch.device(f"cuda:{dd.local_rank}")
        torch.cuda.set_device(dev)
        return dev
    return torch.device("cpu")


def lr_at(step: int, total: int, cfg: TrainConfig) -> float:
    """Linear warm-up then cosine decay to zero."""
    warm = min(cfg.warmup_steps, max(1, total // 20))
    if step < warm:
        return cfg.lr * (step + 1) / warm
    progress = (step - warm) / max(1, total - warm)
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


@torch.no_grad()
def validation_loss(net: PolicyNet, diffusion: Diffusion, prepared, idx: list[int], cfg: TrainConfig,
                    device: torch.device, scale: float) -> float | None:
    """Mean ε-MSE on held-out states with fixed subsamples, noise and timesteps (comparable across epochs)."""
    if not idx:
        return None
    net.eval()
    rng = np.random.default_rng([cfg.seed, 7_000_001])
    gen = _generator(cfg.seed, 7_000_002)
    total, count = 0.0, 0.0
    for s in range(0, len(idx), cfg.batch_size):
        part = [prepared[i] for i in idx[s:s + cfg.batch_size]]
        batch = collate(part, cfg.model.n_points, rng, None, scale, True)
        noise, t = noise_and_timesteps(batch.actions.shape, cfg.diffusion.train_steps, gen)
        batch = batch.to(device)
        loss = sl_loss(net, diffusion, batch, noise.to(device), t.to(device))
        n = float(batch.mask.sum())
        total += float(loss) * n
        count += n
    return total / max(count, 1.0)


EpochHook = Callable[[int, DiffusionPolicy], "dict[str, float] | None"]


def train(states: list[SLState], task: TaskSpec | str, out_dir, config: TrainConfig | None = None,
          on_epoch: EpochHook | None = None) -> dict[str, Any]:
    """Train (or resume) a stage-1 policy on ``states``; writes the checkpoint, training state and
    ``loss.png`` into ``out_dir`` and returns the training summary (also stored in policy.json).

    ``states``: a sequence of ``SLState``, or an object with a ``states`` attribute (``SLDataset``).
    ``on_epoch(epoch, policy)``: called on rank 0 after each epoch's validation with the model being
    evaluated (the EMA); the numbers it returns join that epoch's history and the progress bar (sample
    fidelity beside the loss, since ε-MSE alone does not say whether samples land on the object)."""
    states = list(getattr(states, "states", states))
    task = get_task(task) if isinstance(task, str) else task
    cfg0 = config or TrainConfig()
    with distributed(cfg0.device) as dd:
        return _train(states, task, Path(out_dir), cfg0, dd, on_epoch)


def _train(states, task: TaskSpec, out: Path, cfg0: TrainConfig, dd: _Dist,
           on_epoch: EpochHook | None = None) -> dict[str, Any]:
    device = rank_device(cfg0.device, dd)
    if cfg0.resume and (out / TRAIN_META_FILE).exists() and (cfg0.model is None or cfg0.diffusion is None):
        # Resuming without naming a shape: continue with the checkpoint's own configs.
        meta = read_meta(out)
        legacy = meta["format_version"] == 1
        cfg0 = replace(cfg0, model=cfg0.model or read_config(ModelConfig, meta["model"], "model", legacy)[0],
                       diffusion=cfg0.diffusion or read_config(DiffusionConfig, meta["diffusion"], "diffusion",
                                                               legacy)[0])
    cfg = cfg0.resolved(task, device)
    if not states:
        raise UsageError("no training states given")
    policy = DiffusionPolicy(task, cfg.model, cfg.diffusion, net=build_net(cfg.model, cfg.seed), device=device)
    net, diffusion = policy.net, policy.diffusion
    if cfg.init_from is not None:
        warm_start(net, Path(cfg.init_from), task, cfg.model)
    prepared = prepare_states(states, policy.normalizer)
    train_idx, val_idx = split_by_trial(states, cfg.val_fraction, cfg.seed)
    scale, ordered = policy.normalizer.xy_scale, task.primitive.ordered

    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay, foreach=True)
    ema = EMA(net, cfg.ema_decay) if cfg.ema_decay else None
    history: list[dict] = []
    start_epoch, step, prior_wall = 0, 0, 0.0
    resumed_from = None

    if cfg.resume and (out / TRAIN_META_FILE).exists():
        where = f"training state in {out}"
        check_compatible(read_meta(out), task, cfg.model, f"checkpoint {out}")
        tensors, info = load_train_state(out)
        compare(describe(policy), info["identity"], "identity", where)
        net.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("net.")})
        if ema is not None:
            if not any(k.startswith("ema.") for k in tensors):
                raise CheckpointError(f"{where} has no EMA weights but ema_decay is set")
            ema.shadow = {k[4:]: v.to(device) for k, v in tensors.items() if k.startswith("ema.")}
        opt.load_state_dict(_unflatten_optimizer(tensors, info["optimizer"]))
        start_epoch, step, history = info["epoch"], info["step"], info["history"]
        prior_wall = info.get("train_wall_s", 0.0)
        resumed_from = start_epoch

    model = net
    if dd.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        model = DDP(net, device_ids=[device.index] if device.type == "cuda" else None)

    per_batch = cfg.batch_size
    n_batches = max(1, math.ceil(len(train_idx) / per_batch))
    total_steps = cfg.epochs * n_batches
    eval_net = build_net(cfg.model).to(device) if ema is not None else net
    states_seen, steps_run, wall = 0, 0, 0.0

    with progress_bar(cfg.progress and dd.main) as bar:
        job = bar.add_task(f"train sl {task.name}", total=total_steps, completed=start_epoch * n_batches,
                           loss=history[-1]["train_loss"] if history else float("nan"),
                           val=f"{history[-1]['val_loss']:.4f}" if history and history[-1].get("val_loss") is not None else "-",
                           its=0.0)
        for epoch in range(start_epoch, cfg.epochs):
            net.train()
            perm = np.random.default_rng([cfg.seed, epoch]).permutation(train_idx)
            loss_sum, loss_n = 0.0, 0
            for it in range(n_batches):
                glob = perm[it * per_batch:(it + 1) * per_batch]
                if len(glob) < dd.world:
                    continue
                mine = np.array_split(glob, dd.world)[dd.rank]
                t0 = time.perf_counter()
                rng = np.random.default_rng([cfg.seed, epoch, it, dd.rank])
                batch = collate([prepared[i] for i in mine], cfg.model.n_points, rng, cfg.augment, scale, ordered)
                batch = batch.repeat_actions(cfg.noise_draws)
                noise, t = noise_and_timesteps(batch.actions.shape, cfg.diffusion.train_steps,
                                               _generator(cfg.seed, epoch, it, dd.rank, 1))
                batch = batch.to(device)
                for g in opt.param_groups:
                    g["lr"] = lr_at(step, total_steps, cfg)
                sc = cfg.model.self_condition and bool(np.random.default_rng([cfg.seed, epoch, it, 3]).random() < 0.5)
                loss = sl_loss(model, diffusion, batch, noise.to(device), t.to(device), self_condition=sc,
                               low_noise_weight=cfg.low_noise_weight)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip:
                    torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
                opt.step()
                step += 1
                if ema is not None:
                    ema.update(net, step)
                lv = float(loss.detach())
                dt = time.perf_counter() - t0
                wall += dt
                states_seen += len(glob)
                steps_run += 1
                loss_sum += lv
                loss_n += 1
                bar.update(job, advance=1, loss=lv, its=steps_run / max(wall, 1e-9))
            train_loss = loss_sum / max(loss_n, 1)
            if dd.world > 1:
                tl = torch.tensor([train_loss], dtype=torch.float64, device=device)
                dist.all_reduce(tl)
                train_loss = float(tl) / dd.world
            if ema is not None:
                ema.copy_to(eval_net)
            val = validation_loss(eval_net, diffusion, prepared, val_idx, cfg, device, scale)
            entry = {"epoch": epoch + 1, "step": step, "train_loss": train_loss, "val_loss": val,
                     "lr": lr_at(max(step - 1, 0), total_steps, cfg)}
            extra = None
            if on_epoch is not None and dd.main:
                extra = on_epoch(epoch + 1, DiffusionPolicy(task, cfg.model, cfg.diffusion, net=eval_net, device=device))
                entry.update(extra or {})
            history.append(entry)
            shown = "-" if val is None else f"{val:.4f}"
            if extra:
                shown += " " + " ".join(f"{k} {v:.3g}" for k, v in extra.items())
            bar.update(job, val=shown)
            last = epoch + 1 == cfg.epochs
            if dd.main and (last or (epoch + 1) % max(1, cfg.save_every) == 0):
                summary = _summary(task, cfg, history, step, epoch + 1, train_idx, val_idx, states, prior_wall + wall,
                                   states_seen, wall, device, dd, resumed_from)
                _save_all(out, policy, net, ema, eval_net, opt, cfg, history, step, epoch + 1, prior_wall + wall, summary)
            if dd.world > 1:
                dist.barrier()

    summary = _summary(task, cfg, history, step, cfg.epochs, train_idx, val_idx, states, prior_wall + wall,
                       states_seen, wall, device, dd, resumed_from)
    summary["checkpoint"] = str(out)
    summary["net_digest"] = digest(weights_bytes(net))[:16]
    if dd.main and history:
        plot_losses(history, out / "loss.png", f"stage-1 SL, {task.name}")
        summary["loss_plot"] = str(out / "loss.png")
    if (out / "policy.json").exists():
        summary["model_id"] = read_meta(out)["model_id"]
    return summary


def warm_start(net: torch.nn.Module, checkpoint: Path, task: TaskSpec, model: ModelConfig) -> None:
    """Load a stage-1 checkpoint's weights into ``net`` (refused, naming the field, for another task or shape)."""
    meta = read_meta(checkpoint)
    check_compatible(meta, task, model, f"init_from checkpoint {checkpoint}")
    src = DiffusionPolicy.load(checkpoint, task=task, device="cpu")
    net.load_state_dict(src.net.state_dict())


def _summary(task, cfg, history, step, epochs_done, train_idx, val_idx, states, total_wall, seen, wall, device, dd,
             resumed_from) -> dict[str, Any]:
    vals = [h["val_loss"] for h in history if h.get("val_loss") is not None]
    return {
        "task": task.name,
        "epochs": epochs_done,
        "steps": step,
        "states_train": len(train_idx),
        "states_val": len(val_idx),
        "trials_train": len({trial_of(states[i]) for i in train_idx}),
        "trials_val": len({trial_of(states[i]) for i in val_idx}),
        "actions_per_state_max": 1 + int(max(len(np.asarray(s.auxiliary)) for s in states)),
        "final_train_loss": history[-1]["train_loss"] if history else None,
        "final_val_loss": vals[-1] if vals else None,
        "best_val_loss": min(vals) if vals else None,
        "train_wall_s": total_wall,
        "states_per_s": seen / wall if wall > 0 else None,
        "device": str(device),
        "world_size": dd.world,
        "resumed_from_epoch": resumed_from,
        "config": {k: v for k, v in to_dict(cfg).items() if k not in ("model", "diffusion")},
    }


def _save_all(out: Path, policy: DiffusionPolicy, net: PolicyNet, ema: EMA | None, eval_net: PolicyNet,
              opt: torch.optim.Optimizer, cfg: TrainConfig, history: list[dict], step: int, epoch: int,
              total_wall: float, summary: dict) -> None:
    """The inference checkpoint (EMA weights when on) and the full training state."""
    infer = DiffusionPolicy(policy.task, cfg.model, cfg.diffusion, net=eval_net if ema is not None else net,
                            device=policy.device)
    save_policy(infer, out, training=summary)
    save_train_state(out, net, ema, opt, {
        "identity": describe(policy), "epoch": epoch, "step": step, "history": history,
        "train_wall_s": total_wall, "config": {k: v for k, v in to_dict(cfg).items() if k not in ("model", "diffusion")},
    })


