"""Stage-2 Diffusion-DPO finetuning of the SL policy on preference pairs.

Loss of the method (DESIGN §3), with m the margin of a pair (winner w, loser l):

    m = −βT [(‖ε − ε_θ(a_w,t)‖² − ‖ε − ε_ref(a_w,t)‖²) − (‖ε − ε_θ(a_l,t)‖² − ‖ε − ε_ref(a_l,t)‖²)]
    L = −log σ(m)          (``loss="logsigmoid"``, the paper)   or   L = −σ(m)   (``"sigmoid"``, its code)

ε-MSEs are means over an action's 6 coordinates. One noise ε and one timestep t per pair serve
winner and loser, policy and reference (both networks get the same x_t from the same ε and t). The
reference is a frozen copy of the SL network (eval mode, no gradients); the policy starts equal
to it, so every margin is 0 at step 0 (to float rounding: autograd may pick other kernels).
``train_dpo(...)`` is behind ``deformpam train dpo``; it resumes from its output folder and runs under
``torchrun`` (DDP) with stage 1's machinery.
"""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
import torch.nn.functional as F

from hardware.errors import ConfigError, UsageError
from policy.checkpoint import CheckpointError, compare, describe, load_policy, read_meta, save_policy
from policy.config import to_dict
from policy.data import AugmentConfig
from policy.diffusion import LOW_NOISE_FRACTION, Diffusion
from policy.model import DiffusionPolicy, digest, weights_bytes
from policy.pairs import PairConfig, count_pairs
from policy.prefdata import (
    BatchKey,
    PairBatch,
    PairLoop,
    PairProgress,
    generator,
    plot_history,
    prepare_preference_states,
    split_states,
    train_pair_epochs,
    validate_pairs,
)
from policy.train_sl import (  # stage 1's training-state files and torchrun set-up, reused as they are
    TRAIN_META_FILE,
    _Dist,
    _unflatten_optimizer,
    distributed,
    load_train_state,
    lr_at,
    rank_device,
    save_train_state,
)

#: The paper's 200 DPO epochs are a GPU figure; on a CPU the default is shorter (docs/decisions/0050-dpo-beta-1-lr-1e-5.md).
GPU_DEFAULT_EPOCHS = 200
CPU_DEFAULT_EPOCHS = 40
#: The paper's lr on CUDA. On the CPU's 40 epochs (a fifth of the paper's 200) it moves DPO too little from its
#: reference: on the tasks' states 1e-4 with the timesteps in the reward's band ranks unseen rope and pile states
#: better and T-shirt states no worse (docs/decisions/0083-cpu-dpo-defaults.md; on the toy of 0050, 1e-4
#: alone had ranked no better).
GPU_DEFAULT_LR = 1e-5
CPU_DEFAULT_LR = 1e-4
#: Where DPO draws its timesteps: Diffusion-DPO's whole schedule on CUDA (the paper), the implicit reward's
#: lowest-noise band on the CPU (0083), the same constant the reward reads.
GPU_DEFAULT_T_FRACTION = 1.0
CPU_DEFAULT_T_FRACTION = LOW_NOISE_FRACTION
#: β of the loss. βT = 100 at T = 100 is the value the paper's code multiplied the ε-MSE difference by.
DEFAULT_BETA = 1.0
LOSS_FORMS = ("logsigmoid", "sigmoid")


@dataclass(frozen=True)
class DPOConfig:
    """Stage-2 DPO settings (saved in the checkpoint's training summary).

    epochs: passes over the training states; None = 200 on CUDA (the paper), ``CPU_DEFAULT_EPOCHS`` on CPU.
    batch_size: states per optimiser step; each state brings all its pairs (capped by ``pairs``).
    lr: AdamW learning rate (warm-up then cosine); None = the paper's 1e-5 on CUDA, 1e-4 on the CPU's shorter
        schedule (measured: docs/decisions/0083-cpu-dpo-defaults.md).
    beta: β of the loss and of the implicit reward (the margin is scaled by βT, T = train steps).
    loss: "logsigmoid" (−log σ(m), the method) or "sigmoid" (−σ(m), the paper's code).
    pairs: which pairs and how many per state (most distant first under a cap).
    augment: None = the task's stage-1 augmentation (rotation about z, shift, fling swap).
    val_fraction: share of trials held out (a ``split`` on every state is used as given).
    t_fraction: draw the training timesteps from the lowest ``t_fraction`` of the schedule. 1 is
        Diffusion-DPO's uniform draw over all of it; the implicit reward reads only the lowest 10 %
        (``policy.diffusion.LOW_NOISE_FRACTION``), so 0.1 spends every pair on the band the reward uses.
        None = 1 on CUDA (the paper), 0.1 on the CPU (0083).
    train_encoder: finetune the point-cloud encoder too (the method; default). False keeps it bitwise the
        SL encoder, so scoring needs one encoder pass for both models (measured, docs/decisions/0051-implicit-reward-common-draws.md).
    save_every: epochs between saved training states (the last epoch is always saved).
    resume: continue from ``out_dir`` when it holds this run's training state (same reference, config and
        data size; ``epochs`` may grow); another run's state is refused naming the field.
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
    t_fraction: float | None = None
    pairs: PairConfig | None = None
    augment: AugmentConfig | None = None
    seed: int = 0
    device: str = "auto"
    progress: bool = True
    save_every: int = 10
    resume: bool = True

    def __post_init__(self) -> None:
        if self.loss not in LOSS_FORMS:
            raise ConfigError(f"loss must be one of {LOSS_FORMS}, got {self.loss!r}")
        if not self.beta > 0:
            raise ConfigError(f"beta must be positive, got {self.beta}")
        if self.t_fraction is not None and not 0 < self.t_fraction <= 1:
            raise ConfigError(f"t_fraction must be in (0, 1], got {self.t_fraction}")

    def resolved(self, policy: DiffusionPolicy, device: torch.device) -> DPOConfig:
        cuda = device.type == "cuda"
        return replace(self,
                       epochs=int(self.epochs if self.epochs is not None else (GPU_DEFAULT_EPOCHS if cuda else CPU_DEFAULT_EPOCHS)),
                       lr=float(self.lr if self.lr is not None else (GPU_DEFAULT_LR if cuda else CPU_DEFAULT_LR)),
                       t_fraction=float(self.t_fraction if self.t_fraction is not None
                                        else (GPU_DEFAULT_T_FRACTION if cuda else CPU_DEFAULT_T_FRACTION)),
                       pairs=self.pairs or PairConfig(), augment=self.augment or AugmentConfig.for_task(policy.task, policy.model_config.canonical_yaw))


# -- the loss ------------------------------------------------------------------------------------------

def pair_noise(batch: PairBatch, train_steps: int, gen: torch.Generator,
               t_fraction: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """One ε (B, Q, 2, 3) and one t (B, Q) per pair, drawn on the CPU (device-independent); t uniform over
    the lowest ``t_fraction`` of the ``train_steps`` timesteps (at least one)."""
    noise = torch.randn(batch.win.shape, generator=gen)
    t = torch.randint(0, max(1, round(t_fraction * train_steps)), batch.win.shape[:2], generator=gen)
    return noise, t


def pair_errors(nets: list[torch.nn.Module], diffusion: Diffusion, batch: PairBatch, noise: torch.Tensor,
                t: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per network, the denoising loss of winners and losers (B, Q) each, all from the same x_t, ε and t:
    the ε-MSE, in the units the network was trained on (``ActionDenoiser.error_weight``)."""
    q = batch.win.shape[1]
    x0 = torch.cat([batch.win, batch.lose], dim=1)
    eps = torch.cat([noise, noise], dim=1)
    tt = torch.cat([t, t], dim=1)
    x_t = diffusion.add_noise(x0, eps, tt)
    out = []
    for net in nets:
        inner = net.module if hasattr(net, "module") else net
        pred = net(batch.xyz, x_t, tt, batch.centre if inner.cfg.condition_on_centre else None)
        mse = (pred - eps).square().mean(dim=(-1, -2)) * inner.denoiser.error_weight(tt)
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
    net.eval()
    gen = generator(cfg.seed, 9_000_002)
    beta_t = cfg.beta * diffusion.cfg.train_steps

    def held_out(batch):
        noise, t = pair_noise(batch, diffusion.cfg.train_steps, gen, cfg.t_fraction)
        batch = batch.to(device)
        pe, re = pair_errors([net, ref], diffusion, batch, noise.to(device), t.to(device))
        m = dpo_margin(pe, re, beta_t)
        return dpo_loss(m, batch.mask, cfg.loss), implicit_accuracy(m, batch.mask)

    return validate_pairs(prepared, idx, batch_size=cfg.batch_size, n_points=net.cfg.n_points, scale=scale,
                          ordered=ordered, seed=(cfg.seed, 9_000_001), pair_fn=held_out)


def train_dpo(sl_checkpoint_or_policy, pref_states, out_dir, config: DPOConfig | None = None) -> dict[str, Any]:
    """Finetune a copy of the SL policy with Diffusion-DPO on ``pref_states``; write the checkpoint
    (``policy.json`` + ``model.safetensors``, recording the reference's model_id), a resumable training
    state and ``dpo.png`` into ``out_dir``; return the summary (also stored in policy.json under ``training``).

    ``sl_checkpoint_or_policy``: a stage-1 checkpoint folder or a loaded ``DiffusionPolicy`` (never
    modified). ``pref_states``: ``PreferenceState``s, or an object with ``states`` (``PreferenceDataset``).
    With ``resume`` (default) a run continues from the last epoch saved in ``out_dir``. Under ``torchrun``
    the network is wrapped in DistributedDataParallel and each rank takes its slice of every batch.
    """
    states = list(getattr(pref_states, "states", pref_states))
    if not states:
        raise UsageError("no preference states given")
    cfg0 = config or DPOConfig()
    with distributed(cfg0.device) as dd:
        return _train_dpo(sl_checkpoint_or_policy, states, Path(out_dir), cfg0, dd)


def _train_dpo(sl_arg, states: list, out: Path, cfg0: DPOConfig, dd: _Dist) -> dict[str, Any]:
    dev = rank_device(cfg0.device, dd)
    sl, sl_path = _load_sl(sl_arg, dev)
    if sl_path is not None and out.resolve() == Path(sl_path).resolve():
        raise UsageError(f"the DPO output folder {out} is the SL checkpoint itself: choose another folder")
    cfg = cfg0.resolved(sl, dev)
    ref = frozen_copy(sl.net).to(dev)
    net = copy.deepcopy(sl.net).to(dev)
    net.requires_grad_(True)
    net.encoder.requires_grad_(cfg.train_encoder)
    diffusion = Diffusion(sl.diffusion_config)
    beta_t = cfg.beta * sl.diffusion_config.train_steps
    task, scale, ordered = sl.task, sl.normalizer.xy_scale, sl.task.primitive.ordered

    prepared, kept = prepare_preference_states(states, sl.normalizer, cfg.pairs)
    train_idx, val_idx = split_states(states, kept, cfg.val_fraction, cfg.seed)
    if not train_idx:
        raise UsageError("every preference state is in the validation split: nothing to train on")
    params = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay, foreach=True)
    identity = _run_identity(sl, cfg, prepared, train_idx, val_idx)
    progress, resumed_from = PairProgress(), None
    if cfg.resume and (out / TRAIN_META_FILE).exists():
        progress = _resume(out, net, opt, identity)
        resumed_from = progress.epoch
    model = net
    if dd.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        model = DDP(net, device_ids=[dev.index] if dev.type == "cuda" else None)
    loop = PairLoop(prepared, train_idx, sl.model_config.n_points, cfg.augment, scale, ordered, cfg.batch_size,
                    cfg.epochs, cfg.seed, dev, dd.rank, dd.world)

    def step_fn(batch: PairBatch, key: BatchKey) -> tuple[torch.Tensor, float]:
        noise, t = pair_noise(batch, diffusion.cfg.train_steps, generator(*key.seed(cfg.seed, 1)), cfg.t_fraction)
        noise, t = noise.to(dev), t.to(dev)
        pe, = pair_errors([model], diffusion, batch, noise, t)
        with torch.no_grad():
            re, = pair_errors([ref], diffusion, batch, noise, t)
        m = dpo_margin(pe, re, beta_t)
        return dpo_loss(m, batch.mask, cfg.loss), implicit_accuracy(m.detach(), batch.mask)

    def summary_of(st: PairProgress) -> dict[str, Any]:
        return _summary(sl, sl_path, cfg, st, beta_t, states, kept, prepared, train_idx, val_idx, dev, dd, resumed_from,
                        ref)

    def save(st: PairProgress) -> None:
        """Inference checkpoint + training state at every ``save_every`` epochs (the last one is saved below)."""
        if dd.main and st.epoch < cfg.epochs and st.epoch % max(1, cfg.save_every) == 0:
            _save(out, sl, net, opt, identity, st, summary_of(st))
        if dd.world > 1:
            dist.barrier()

    progress = train_pair_epochs(
        loop, net, opt, params, step_fn,
        lambda: _validate(net, ref, diffusion, prepared, val_idx, cfg, dev, scale, ordered),
        lambda step, total: lr_at(step, total, cfg), grad_clip=cfg.grad_clip, description=f"train dpo {task.name}",
        metric="acc", progress=cfg.progress, state=progress, on_epoch=save)

    net.eval()
    net.requires_grad_(False)
    summary = summary_of(progress)
    result = {**summary, "checkpoint": str(out), "net_digest": digest(weights_bytes(net))[:16],
              "loss_plot": str(out / "dpo.png")}
    if dd.main:
        result["model_id"] = _save(out, sl, net, opt, identity, progress, summary)
        plot_history(progress.history, out / "dpo.png",
                     f"stage-2 DPO, {task.name} (β = {cfg.beta:g}, βT = {beta_t:g})", "implicit accuracy (margin > 0)")
    if dd.world > 1:
        dist.barrier()
    if "model_id" not in result:
        result["model_id"] = read_meta(out)["model_id"]
    return result


#: Config fields a resumed run may change: they do not alter what the saved epochs computed.
_RESUME_FREE = ("epochs", "save_every", "resume", "progress", "device")


def _run_identity(sl: DiffusionPolicy, cfg: DPOConfig, prepared, train_idx, val_idx) -> dict[str, Any]:
    """What a training state must match to be continued: the reference, its shape, the config, the data's size."""
    return json.loads(json.dumps({  # JSON-normalised (tuples -> lists), as the saved state reads back
        "stage": "dpo",
        "reference_model_id": sl.model_id,
        "policy": describe(sl),
        "config": {k: v for k, v in to_dict(cfg).items() if k not in _RESUME_FREE},
        "data": {"states_train": len(train_idx), "states_val": len(val_idx),
                 "pairs_train": int(sum(len(prepared[i].pairs) for i in train_idx))},
    }))


def _resume(out: Path, net: torch.nn.Module, opt: torch.optim.Optimizer, identity: dict[str, Any]) -> PairProgress:
    """Weights, optimiser and counters from ``out``'s training state, after checking it is this run's."""
    where = f"DPO training state in {out}"
    tensors, info = load_train_state(out)
    if info.get("stage") != "dpo":
        raise CheckpointError(f"{out} holds a {info.get('stage', 'stage-1 SL')!r} training state, not a DPO one: "
                              "choose another output folder")
    if info.get("reference_model_id") != identity["reference_model_id"]:
        raise CheckpointError(f"{where} was finetuned from SL model {info.get('reference_model_id')}, not "
                              f"{identity['reference_model_id']} (start over with resume=False / --no-resume)")
    try:
        for key in ("policy", "config", "data"):
            compare(identity[key], info.get(key, {}), key, where)
    except CheckpointError as exc:  # e.g. a run started under other defaults (docs/decisions/0083-cpu-dpo-defaults.md)
        raise CheckpointError(f"{exc}: continue it with the settings it was started with, start over with "
                              "resume=False (--no-resume), or write to another folder") from None
    net.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("net.")})
    opt.load_state_dict(_unflatten_optimizer(tensors, info["optimizer"]))
    return PairProgress(history=info["history"], step=info["step"], wall_s=info["train_wall_s"],
                        pairs_seen=info["pairs_seen"], first_loss=info["first_step_loss"])


def _save(out: Path, sl: DiffusionPolicy, net: torch.nn.Module, opt: torch.optim.Optimizer, identity: dict[str, Any],
          st: PairProgress, summary: dict[str, Any]) -> str:
    """The inference checkpoint and the training state (safetensors + JSON); returns the model_id."""
    policy = DiffusionPolicy(sl.task, sl.model_config, sl.diffusion_config, net=net, device=net_device(net))
    model_id = save_policy(policy, out, training=summary)
    save_train_state(out, net, None, opt, {**identity, "epoch": st.epoch, "step": st.step, "history": st.history,
                                           "train_wall_s": st.wall_s, "pairs_seen": st.pairs_seen,
                                           "first_step_loss": st.first_loss})
    return model_id


def net_device(net: torch.nn.Module) -> torch.device:
    return next(net.parameters()).device


def _summary(sl, sl_path, cfg: DPOConfig, st: PairProgress, beta_t: float, states, kept, prepared, train_idx, val_idx,
             dev, dd: _Dist, resumed_from: int | None, ref) -> dict[str, Any]:
    last = st.history[-1] if st.history else {}
    return {
        "stage": "dpo",
        "task": sl.task.name,
        "reference_model_id": sl.model_id,
        "reference_checkpoint": sl_path,
        "beta": cfg.beta,
        "beta_t": beta_t,
        "loss_form": cfg.loss,
        "epochs": st.epoch,
        "steps": st.step,
        "states_train": len(train_idx),
        "states_val": len(val_idx),
        "states_without_pairs": len(states) - len(kept),
        "pairs_train": int(sum(len(prepared[i].pairs) for i in train_idx)),
        "pairs_val": int(sum(len(prepared[i].pairs) for i in val_idx)),
        "pair_groups": count_pairs([states[kept[i]] for i in train_idx], cfg.pairs),
        "first_step_loss": st.first_loss,
        "final_train_loss": last.get("train_loss"),
        "final_train_acc": last.get("train_acc"),
        "final_val_loss": last.get("val_loss"),
        "final_val_acc": last.get("val_acc"),
        "train_wall_s": st.wall_s,
        "pairs_per_s": st.pairs_seen / st.wall_s if st.wall_s > 0 else None,
        "device": str(dev),
        "world_size": dd.world,
        "resumed_from_epoch": resumed_from,
        "config": to_dict(cfg),
        "history": st.history,
        "reference_digest": digest(weights_bytes(ref))[:16],
    }


def dpo_reference_id(policy: DiffusionPolicy) -> str | None:
    """The SL model_id a DPO checkpoint was finetuned from (None for a checkpoint that is not DPO)."""
    training = (policy.checkpoint_meta or {}).get("training") or {}
    return training.get("reference_model_id") if training.get("stage") == "dpo" else None


def dpo_beta(policy: DiffusionPolicy) -> float | None:
    """The β a DPO checkpoint was trained with (None when not recorded)."""
    training = (policy.checkpoint_meta or {}).get("training") or {}
    return training.get("beta") if training.get("stage") == "dpo" else None


def dpo_t_fraction(policy: DiffusionPolicy) -> float | None:
    """The timestep band a DPO checkpoint was trained on (1 for one from before the field; None when not DPO)."""
    training = (policy.checkpoint_meta or {}).get("training") or {}
    if training.get("stage") != "dpo":
        return None
    return float((training.get("config") or {}).get("t_fraction", 1.0))


def evaluate_dpo(policy: DiffusionPolicy, reference: DiffusionPolicy, pref_states, *, beta: float | None = None,
                 loss: str = "logsigmoid", pairs: PairConfig | None = None, seed: int = 0,
                 batch_size: int = 8, t_fraction: float | None = None) -> dict[str, float]:
    """DPO loss and implicit accuracy of ``policy`` against ``reference`` on every pair of ``pref_states``,
    with fixed subsamples, noise and timesteps (no augmentation): log 2 and 0 when the two are equal.
    Timesteps come from the lowest ``t_fraction`` of the schedule; None = the band ``policy`` was trained
    on (all of it for a policy that is not a DPO checkpoint)."""
    states = list(getattr(pref_states, "states", pref_states))
    if t_fraction is None:
        t_fraction = dpo_t_fraction(policy) or 1.0
    cfg = DPOConfig(beta=beta if beta is not None else (dpo_beta(policy) or DEFAULT_BETA), loss=loss, pairs=pairs,
                    seed=seed, batch_size=batch_size, t_fraction=t_fraction)
    prepared, _ = prepare_preference_states(states, reference.normalizer, pairs)
    res = _validate(policy.net, reference.net, reference.diffusion, prepared, list(range(len(prepared))), cfg,
                    reference.device, reference.normalizer.xy_scale, reference.task.primitive.ordered)
    return {**(res or {"loss": float("nan"), "acc": float("nan")}),
            "pairs": int(sum(len(p.pairs) for p in prepared))}
