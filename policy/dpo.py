"""Stage-2 Diffusion-DPO finetuning of the SL policy on preference pairs.

Loss of the method (DESIGN §3), with m the margin of a pair (winner w, loser l):

    m = −βT [(‖ε − ε_θ(a_w,t)‖² − ‖ε − ε_ref(a_w,t)‖²) − (‖ε − ε_θ(a_l,t)‖² − ‖ε − ε_ref(a_l,t)‖²)]
    L = −log σ(m)          (``loss="logsigmoid"``, the paper)   or   L = −σ(m)   (``"sigmoid"``, its code)

ε-MSEs are means over an action's 6 coordinates. One noise ε and one timestep t per pair serve
winner and loser, policy and reference (both networks get the same x_t from the same ε and t). The
reference is a frozen copy of the SL network (eval mode, no gradients); the policy starts equal
to it, so every margin is 0 at step 0 (to float rounding: autograd may pick other kernels).
``train_dpo(...)`` is behind ``deformpam train dpo``.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from policy.checkpoint import load_policy, save_policy
from policy.config import from_dict, to_dict
from policy.data import AugmentConfig
from policy.diffusion import Diffusion
from policy.model import DiffusionPolicy, digest, resolve_device, weights_bytes
from policy.pairs import PairConfig, count_pairs
from policy.prefdata import (
    PairBatch,
    collate_pairs,
    generator,
    plot_history,
    prepare_preference_states,
    progress_bar,
    split_states,
)
from policy.train_sl import lr_at

#: The paper's 200 DPO epochs are a GPU figure; on a CPU the default is shorter (docs/ARCHITECTURE.md).
GPU_DEFAULT_EPOCHS = 200
CPU_DEFAULT_EPOCHS = 40
#: The paper's lr on every device: unlike stage 1 (training from scratch), finetuning from the SL model
#: needs no larger CPU lr (measured on the toy: 1e-4 ranked no better and drifted more; docs/ARCHITECTURE.md).
GPU_DEFAULT_LR = 1e-5
CPU_DEFAULT_LR = 1e-5
#: β of the loss. βT = 100 at T = 100 is the value the paper's code multiplied the ε-MSE difference by.
DEFAULT_BETA = 1.0
LOSS_FORMS = ("logsigmoid", "sigmoid")


@dataclass(frozen=True)
class DPOConfig:
    """Stage-2 DPO settings (saved in the checkpoint's training summary).

    epochs: passes over the training states; None = 200 on CUDA (the paper), ``CPU_DEFAULT_EPOCHS`` on CPU.
    batch_size: states per optimiser step; each state brings all its pairs (capped by ``pairs``).
    lr: AdamW learning rate (warm-up then cosine); None = the paper's 1e-5 (on CPU too: measured).
    beta: β of the loss and of the implicit reward (the margin is scaled by βT, T = train steps).
    loss: "logsigmoid" (−log σ(m), the method) or "sigmoid" (−σ(m), the paper's code).
    pairs: which pairs and how many per state (most distant first under a cap).
    augment: None = the task's stage-1 augmentation (rotation about z, shift, fling swap).
    val_fraction: share of trials held out (a ``split`` on every state is used as given).
    train_encoder: finetune the point-cloud encoder too (the method; default). False keeps it bitwise the
        SL encoder, so scoring needs one encoder pass for both models (measured, docs/ARCHITECTURE.md).
    """

    epochs: int | None = None
    batch_size: int = 8
    lr: float | None = None
    beta: float = DEFAULT_BETA
    loss: str = "logsigmoid"
    weight_decay: float = 0.0  # decay would pull the policy towards zero, not towards the reference
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 20
    grad_clip: float | None = 1.0
    val_fraction: float = 0.1
    train_encoder: bool = True
    pairs: PairConfig | None = None
    augment: AugmentConfig | None = None
    seed: int = 0
    device: str = "auto"
    progress: bool = True

    def __post_init__(self) -> None:
        if self.loss not in LOSS_FORMS:
            raise ValueError(f"loss must be one of {LOSS_FORMS}, got {self.loss!r}")
        if not self.beta > 0:
            raise ValueError(f"beta must be positive, got {self.beta}")

    def resolved(self, policy: DiffusionPolicy, device: torch.device) -> DPOConfig:
        cuda = device.type == "cuda"
        return replace(self,
                       epochs=int(self.epochs if self.epochs is not None else (GPU_DEFAULT_EPOCHS if cuda else CPU_DEFAULT_EPOCHS)),
                       lr=float(self.lr if self.lr is not None else (GPU_DEFAULT_LR if cuda else CPU_DEFAULT_LR)),
                       pairs=self.pairs or PairConfig(), augment=self.augment or AugmentConfig.for_task(policy.task))


def config_to_dict(cfg: DPOConfig) -> dict[str, Any]:
    d = to_dict(cfg)
    for k in ("pairs", "augment"):
        v = getattr(cfg, k)
        d[k] = None if v is None else to_dict(v)
    return d


def config_from_dict(data: dict[str, Any]) -> DPOConfig:
    """DPOConfig from its JSON form (nested pair/augment configs included)."""
    d = dict(data)
    if d.get("pairs") is not None:
        d["pairs"] = from_dict(PairConfig, d["pairs"])
    if d.get("augment") is not None:
        d["augment"] = from_dict(AugmentConfig, d["augment"])
    if "betas" in d:
        d["betas"] = tuple(d["betas"])
    return from_dict(DPOConfig, d)


# -- the loss ------------------------------------------------------------------------------------------

def pair_noise(batch: PairBatch, train_steps: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """One ε (B, Q, 2, 3) and one t (B, Q) per pair, drawn on the CPU (device-independent)."""
    noise = torch.randn(batch.win.shape, generator=gen)
    t = torch.randint(0, train_steps, batch.win.shape[:2], generator=gen)
    return noise, t


def pair_errors(nets: list[torch.nn.Module], diffusion: Diffusion, batch: PairBatch, noise: torch.Tensor,
                t: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per network, the ε-MSE of winners and losers (B, Q) each, all from the same x_t, ε and t."""
    q = batch.win.shape[1]
    x0 = torch.cat([batch.win, batch.lose], dim=1)
    eps = torch.cat([noise, noise], dim=1)
    tt = torch.cat([t, t], dim=1)
    x_t = diffusion.add_noise(x0, eps, tt)
    out = []
    for net in nets:
        cfg = (net.module if hasattr(net, "module") else net).cfg
        pred = net(batch.xyz, x_t, tt, batch.centre if cfg.condition_on_centre else None)
        mse = (pred - eps).square().mean(dim=(-1, -2))
        out.append((mse[:, :q], mse[:, q:]))
    return out


def dpo_margin(policy_err: tuple[torch.Tensor, torch.Tensor], ref_err: tuple[torch.Tensor, torch.Tensor],
               beta_t: float) -> torch.Tensor:
    """m = −βT[(θ_w − ref_w) − (θ_l − ref_l)]: positive when the policy moved towards the winner."""
    (pw, pl), (rw, rl) = policy_err, ref_err
    return -beta_t * ((pw - rw) - (pl - rl))


def dpo_loss(margin: torch.Tensor, mask: torch.Tensor, form: str = "logsigmoid") -> torch.Tensor:
    """Masked mean of −log σ(m) (the method) or −σ(m) (the paper's code)."""
    per = -F.logsigmoid(margin) if form == "logsigmoid" else -torch.sigmoid(margin)
    return (per * mask).sum() / mask.sum().clamp(min=1.0)


def implicit_accuracy(margin: torch.Tensor, mask: torch.Tensor) -> float:
    """Share of pairs with a positive margin (0 at the start, where policy = reference)."""
    return float(((margin > 0).float() * mask).sum() / mask.sum().clamp(min=1.0))


# -- the trainer ---------------------------------------------------------------------------------------

def frozen_copy(net: torch.nn.Module) -> torch.nn.Module:
    """A deep copy in eval mode with gradients off: the DPO reference."""
    ref = copy.deepcopy(net)
    ref.eval()
    ref.requires_grad_(False)
    return ref


def _load_sl(sl, device: torch.device) -> tuple[DiffusionPolicy, str | None]:
    if isinstance(sl, DiffusionPolicy):
        return sl, None
    return load_policy(sl, device=device), str(sl)


@torch.no_grad()
def _validate(net, ref, diffusion, prepared, idx, cfg: DPOConfig, device, scale, ordered) -> dict[str, float] | None:
    """Held-out loss and implicit accuracy with fixed subsamples, noise and timesteps (comparable across epochs)."""
    if not idx:
        return None
    net.eval()
    rng = np.random.default_rng([cfg.seed, 9_000_001])
    gen = generator(cfg.seed, 9_000_002)
    beta_t = cfg.beta * diffusion.cfg.train_steps
    loss_sum = acc_sum = count = 0.0
    for s in range(0, len(idx), cfg.batch_size):
        batch = collate_pairs([prepared[i] for i in idx[s:s + cfg.batch_size]], net.cfg.n_points, rng, None, scale,
                              ordered)
        noise, t = pair_noise(batch, diffusion.cfg.train_steps, gen)
        batch = batch.to(device)
        pe, re = pair_errors([net, ref], diffusion, batch, noise.to(device), t.to(device))
        m = dpo_margin(pe, re, beta_t)
        n = float(batch.mask.sum())
        loss_sum += float(dpo_loss(m, batch.mask, cfg.loss)) * n
        acc_sum += implicit_accuracy(m, batch.mask) * n
        count += n
    return {"loss": loss_sum / count, "acc": acc_sum / count}


def train_dpo(sl_checkpoint_or_policy, pref_states, out_dir, config: DPOConfig | None = None) -> dict[str, Any]:
    """Finetune a copy of the SL policy with Diffusion-DPO on ``pref_states``; write the checkpoint
    (``policy.json`` + ``model.safetensors``, recording the reference's model_id) and ``dpo.png``
    into ``out_dir``; return the summary (also stored in policy.json under ``training``).

    ``sl_checkpoint_or_policy``: a stage-1 checkpoint folder or a loaded ``DiffusionPolicy`` (never
    modified). ``pref_states``: ``PreferenceState``s, or an object with ``states`` (``PreferenceDataset``).
    """
    states = list(getattr(pref_states, "states", pref_states))
    if not states:
        raise ValueError("no preference states given")
    cfg0 = config or DPOConfig()
    dev = resolve_device(cfg0.device)
    sl, sl_path = _load_sl(sl_checkpoint_or_policy, dev)
    cfg = cfg0.resolved(sl, dev)
    out = Path(out_dir)
    ref = frozen_copy(sl.net).to(dev)
    net = copy.deepcopy(sl.net).to(dev)
    net.requires_grad_(True)
    net.encoder.requires_grad_(cfg.train_encoder)
    ref_id = sl.model_id
    diffusion = Diffusion(sl.diffusion_config)
    beta_t = cfg.beta * sl.diffusion_config.train_steps
    task, scale, ordered = sl.task, sl.normalizer.xy_scale, sl.task.primitive.ordered

    prepared, kept = prepare_preference_states(states, sl.normalizer, cfg.pairs)
    train_idx, val_idx = split_states(states, kept, cfg.val_fraction, cfg.seed)
    if not train_idx:
        raise ValueError("every preference state is in the validation split: nothing to train on")
    params = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay, foreach=True)
    n_batches = max(1, math.ceil(len(train_idx) / cfg.batch_size))
    total = cfg.epochs * n_batches
    history: list[dict] = []
    step, wall, pairs_seen = 0, 0.0, 0
    first_loss = None

    with progress_bar(cfg.progress, "acc") as bar:
        job = bar.add_task(f"train dpo {task.name}", total=total, loss=float("nan"), acc=0.0, val="-", its=0.0)
        for epoch in range(cfg.epochs):
            net.train()
            perm = np.random.default_rng([cfg.seed, epoch]).permutation(train_idx)
            loss_sum = acc_sum = n_sum = 0.0
            for it in range(n_batches):
                part = perm[it * cfg.batch_size:(it + 1) * cfg.batch_size]
                t0 = time.perf_counter()
                rng = np.random.default_rng([cfg.seed, epoch, it])
                batch = collate_pairs([prepared[i] for i in part], sl.model_config.n_points, rng, cfg.augment, scale,
                                      ordered)
                noise, t = pair_noise(batch, diffusion.cfg.train_steps, generator(cfg.seed, epoch, it, 1))
                batch = batch.to(dev)
                for g in opt.param_groups:
                    g["lr"] = lr_at(step, total, cfg)
                pe, = pair_errors([net], diffusion, batch, noise.to(dev), t.to(dev))
                with torch.no_grad():
                    re, = pair_errors([ref], diffusion, batch, noise.to(dev), t.to(dev))
                m = dpo_margin(pe, re, beta_t)
                loss = dpo_loss(m, batch.mask, cfg.loss)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip:
                    torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
                opt.step()
                step += 1
                lv, acc, n = float(loss.detach()), implicit_accuracy(m.detach(), batch.mask), float(batch.mask.sum())
                first_loss = lv if first_loss is None else first_loss
                wall += time.perf_counter() - t0
                pairs_seen += int(n)
                loss_sum, acc_sum, n_sum = loss_sum + lv * n, acc_sum + acc * n, n_sum + n
                bar.update(job, advance=1, loss=lv, acc=acc, its=step / max(wall, 1e-9))
            val = _validate(net, ref, diffusion, prepared, val_idx, cfg, dev, scale, ordered)
            history.append({"epoch": epoch + 1, "step": step, "train_loss": loss_sum / n_sum, "train_acc": acc_sum / n_sum,
                            "val_loss": val and val["loss"], "val_acc": val and val["acc"],
                            "lr": lr_at(max(step - 1, 0), total, cfg)})
            bar.update(job, val="-" if val is None else f"{val['loss']:.4f}/{val['acc']:.2f}")

    net.eval()
    net.requires_grad_(False)
    policy = DiffusionPolicy(task, sl.model_config, sl.diffusion_config, net=net, device=dev)
    summary = {
        "stage": "dpo",
        "task": task.name,
        "reference_model_id": ref_id,
        "reference_checkpoint": sl_path,
        "beta": cfg.beta,
        "beta_t": beta_t,
        "loss_form": cfg.loss,
        "epochs": cfg.epochs,
        "steps": step,
        "states_train": len(train_idx),
        "states_val": len(val_idx),
        "states_without_pairs": len(states) - len(kept),
        "pairs_train": int(sum(len(prepared[i].pairs) for i in train_idx)),
        "pairs_val": int(sum(len(prepared[i].pairs) for i in val_idx)),
        "pair_groups": count_pairs([states[kept[i]] for i in train_idx], cfg.pairs),
        "first_step_loss": first_loss,
        "final_train_loss": history[-1]["train_loss"],
        "final_train_acc": history[-1]["train_acc"],
        "final_val_loss": history[-1]["val_loss"],
        "final_val_acc": history[-1]["val_acc"],
        "train_wall_s": wall,
        "pairs_per_s": pairs_seen / wall if wall > 0 else None,
        "device": str(dev),
        "config": config_to_dict(cfg),
        "history": history,
        "reference_digest": digest(weights_bytes(ref))[:16],
    }
    model_id = save_policy(policy, out, training=summary)
    plot_history(history, out / "dpo.png", f"stage-2 DPO, {task.name} (β = {cfg.beta:g}, βT = {beta_t:g})",
                 "implicit accuracy (margin > 0)")
    return {**summary, "checkpoint": str(out), "model_id": model_id, "loss_plot": str(out / "dpo.png")}


def dpo_reference_id(policy: DiffusionPolicy) -> str | None:
    """The SL model_id a DPO checkpoint was finetuned from (None for a checkpoint that is not DPO)."""
    training = (policy.checkpoint_meta or {}).get("training") or {}
    return training.get("reference_model_id") if training.get("stage") == "dpo" else None


def dpo_beta(policy: DiffusionPolicy) -> float | None:
    """The β a DPO checkpoint was trained with (None when not recorded)."""
    training = (policy.checkpoint_meta or {}).get("training") or {}
    return training.get("beta") if training.get("stage") == "dpo" else None


def evaluate_dpo(policy: DiffusionPolicy, reference: DiffusionPolicy, pref_states, *, beta: float | None = None,
                 loss: str = "logsigmoid", pairs: PairConfig | None = None, seed: int = 0,
                 batch_size: int = 8) -> dict[str, float]:
    """DPO loss and implicit accuracy of ``policy`` against ``reference`` on every pair of ``pref_states``,
    with fixed subsamples, noise and timesteps (no augmentation): log 2 and 0 when the two are equal."""
    states = list(getattr(pref_states, "states", pref_states))
    cfg = DPOConfig(beta=beta if beta is not None else (dpo_beta(policy) or DEFAULT_BETA), loss=loss, pairs=pairs,
                    seed=seed, batch_size=batch_size)
    prepared, _ = prepare_preference_states(states, reference.normalizer, pairs)
    res = _validate(policy.net, reference.net, reference.diffusion, prepared, list(range(len(prepared))), cfg,
                    reference.device, reference.normalizer.xy_scale, reference.task.primitive.ordered)
    return {**(res or {"loss": float("nan"), "acc": float("nan")}),
            "pairs": int(sum(len(p.pairs) for p in prepared))}
