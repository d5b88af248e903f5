"""The explicit-reward baseline: a Bradley–Terry reward head on the SL network (``sl+explicit-ras``).

As in the paper, a head "similar to the action diffusion head" sits on the stage-1 encoder: the
action's two point tokens (Fourier features + role embedding) run through AdaLN blocks conditioned
on the pooled cloud, self-attend within the action and cross-attend to the cloud tokens, and their
mean gives one scalar. Trained with −log σ(r_w − r_l) on the same pairs as DPO. By default the SL
encoder stays frozen (the head learns from the features the SL model already has, and the scorer's
encoder is exactly the proposer's); ``train_encoder=True`` finetunes a copy.

Checkpoint: ``reward.json`` + ``reward.safetensors`` (encoder and head), recording the SL model_id.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hardware.errors import UsageError
from hardware.tasks import TaskSpec, get_task
from policy import checkpoint_io as ckpt
from policy.checkpoint import CheckpointError, load_policy
from policy.config import ModelConfig, read_config, to_dict
from policy.data import AugmentConfig
from policy.model import DiffusionPolicy, resolve_device
from policy.network import Context, DenoiserBlock, PointCloudEncoder, fourier
from policy.normalize import Normalizer
from policy.pairs import PairConfig
from policy.prefdata import (
    BatchKey,
    PairBatch,
    PairLoop,
    pair_training_fields,
    plot_history,
    prepare_preference_states,
    split_states,
    train_pair_epochs,
    validate_pairs,
)
from policy.rewards import candidate_points, cloud_points, default_seed
from policy.train_sl import lr_at

FORMAT = "deformpam-reward"
FORMAT_VERSION = 1
META_FILE = "reward.json"
WEIGHTS_FILE = "reward.safetensors"
REQUIRED = ("task", "model", "normalization", "weights")


class RewardHead(nn.Module):
    """Clean action (B, A, 2, 3) + encoded cloud -> reward (B, A); actions never see each other."""

    def __init__(self, cfg: ModelConfig, layers: int = 2):
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.inp = nn.Linear(3 + 6 * cfg.fourier_bands, d)
        self.role = nn.Parameter(torch.randn(2, d) * 0.02)
        self.cond = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.centre_proj = nn.Linear(2, d) if cfg.condition_on_centre else None
        self.blocks = nn.ModuleList(DenoiserBlock(d, cfg.n_heads, cfg.ff_mult) for _ in range(layers))
        self.ada = nn.Linear(d, 9 * layers * d)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)
        self.out = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d), nn.GELU(), nn.Linear(d, 1))

    def forward(self, ctx: Context, x: torch.Tensor, centre: torch.Tensor | None = None) -> torch.Tensor:
        h = self.inp(fourier(x, self.cfg.fourier_bands)) + self.role
        c = self.cond(ctx.pooled)[:, None, :]
        if self.centre_proj is not None:
            if centre is None:
                raise ValueError("this model conditions on the cloud centre: pass centre (B, 2)")
            c = c + self.centre_proj(centre)[:, None, :]
        mods = self.ada(F.silu(c))[:, :, None, :].chunk(9 * len(self.blocks), dim=-1)
        for i, blk in enumerate(self.blocks):
            h = blk(h, mods[9 * i:9 * i + 9], blk.context_kv(ctx.tokens))
        return self.out(h.mean(dim=2))[..., 0]


class RewardNet(nn.Module):
    """Encoder (a copy of the SL encoder) + reward head."""

    def __init__(self, cfg: ModelConfig, layers: int = 2):
        super().__init__()
        self.cfg = cfg
        self.encoder = PointCloudEncoder(cfg)
        self.head = RewardHead(cfg, layers)

    def forward(self, xyz: torch.Tensor, x: torch.Tensor, centre: torch.Tensor | None = None) -> torch.Tensor:
        return self.head(self.encoder(xyz), x, centre)


@dataclass(frozen=True)
class RewardConfig:
    """Explicit reward training settings (saved in ``reward.json``).

    epochs / batch_size / lr / weight_decay: AdamW with warm-up then cosine (batch = states, all their pairs).
    head_layers: AdaLN blocks of the head. train_encoder: finetune the encoder copy too (default frozen).
    pairs / augment / val_fraction / seed / device / progress: as for DPO.
    """

    epochs: int = 40
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 20
    grad_clip: float | None = 1.0
    head_layers: int = 2
    train_encoder: bool = False
    val_fraction: float = 0.1
    pairs: PairConfig | None = None
    augment: AugmentConfig | None = None
    seed: int = 0
    device: str = "auto"
    progress: bool = True


class ExplicitRewardModel:
    """A trained reward network for one task, with its identity (``model_id``) and its SL model's."""

    def __init__(self, task: TaskSpec | str, model: ModelConfig, net: RewardNet, *, sl_model_id: str | None,
                 head_layers: int = 2, device="auto", meta: dict | None = None, encoder_of: str | None = None):
        self.task = get_task(task) if isinstance(task, str) else task
        self.model_config = model
        self.head_layers = head_layers
        self.normalizer = Normalizer.for_task(self.task, model.n_points, model.canonical_yaw)
        self.device = resolve_device(device)
        self.net = net.to(self.device).eval()
        self.sl_model_id = sl_model_id
        self.encoder_of = encoder_of  # model_id of the policy whose encoder ours equals bit for bit (frozen training)
        self.meta = meta
        self._model_id: str | None = None

    @property
    def model_id(self) -> str:
        if self._model_id is None:
            self._model_id = ckpt.digest(ckpt.weights_bytes(self.net))[:16]
        return self._model_id

    @classmethod
    def from_sl(cls, sl: DiffusionPolicy, head_layers: int = 2, seed: int = 0) -> ExplicitRewardModel:
        """A fresh head on a copy of the SL encoder (seeded initialisation, global RNG untouched)."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = RewardNet(sl.model_config, head_layers)
        net.encoder.load_state_dict(copy.deepcopy(sl.net.encoder.state_dict()))
        return cls(sl.task, sl.model_config, net, sl_model_id=sl.model_id, head_layers=head_layers, device=sl.device,
                   encoder_of=sl.model_id)

    @torch.no_grad()
    def score(self, cloud, candidates, *, seed: int | None = None, encoded: dict | None = None) -> np.ndarray:
        """float32 (n,) rewards; the seed fixes the cloud's subsample. ``encoded`` (by model_id) may hold
        the proposer's encoding, reused when this head sits on that very encoder (``encoder_of``)."""
        cands = candidate_points(candidates)
        s = default_seed(candidates, seed)
        self.net.eval()
        given = (encoded or {}).get(self.encoder_of) if self.encoder_of else None
        if given is not None:  # the proposer's encoding, by an encoder bitwise equal to ours
            frame, ctx, centre = given.frame, given.ctx.without_kv(), given.centre
        else:  # subsampled exactly as propose(cloud, seed=s) does
            xyz_np, frame = self.normalizer.prepare(cloud_points(cloud), np.random.default_rng(s))
            ctx = self.net.encoder(torch.from_numpy(xyz_np)[None].to(self.device))
            centre = (torch.from_numpy(frame.centre_feature())[None].to(self.device)
                      if self.model_config.condition_on_centre else None)
        x = torch.from_numpy(frame.to_norm(cands).astype(np.float32))[None].to(self.device)
        return self.net.head(ctx, x, centre)[0].cpu().numpy().astype(np.float32)

    def save(self, directory, training: dict | None = None) -> str:
        blob = ckpt.weights_bytes(self.net)
        weights = ckpt.weights_record(self.net, blob, WEIGHTS_FILE)
        meta = {
            "format": FORMAT, "format_version": FORMAT_VERSION, "task": self.task.name,
            "primitive": self.task.primitive.value, "model": to_dict(self.model_config),
            "head_layers": self.head_layers, "normalization": to_dict(self.normalizer),
            "model_id": weights["sha256"][:16], "sl_model_id": self.sl_model_id, "encoder_of": self.encoder_of,
            "weights": weights, "training": training or {}, "code_version": ckpt.code_version().to_json(),
            "saved_at": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        ckpt.write_checkpoint(directory, meta, blob, meta_file=META_FILE)
        self._model_id = weights["sha256"][:16]
        return self._model_id

    @classmethod
    def load(cls, directory, task: TaskSpec | str | None = None, *, device="auto") -> ExplicitRewardModel:
        """Load a reward checkpoint (JSON + safetensors only; size and sha256 checked first)."""
        where = f"reward checkpoint {directory}"
        meta = ckpt.read_meta(directory, meta_file=META_FILE, fmt=FORMAT, versions=(FORMAT_VERSION,),
                              required=REQUIRED, kind="reward")
        want = get_task(task) if isinstance(task, str) else task
        try:
            task_spec = want or get_task(meta["task"])
            ckpt.check_compatible(meta, task_spec, None, where)
            mcfg = read_config(ModelConfig, meta["model"], "model", legacy=True)[0]
        except (KeyError, ValueError, TypeError) as exc:
            if isinstance(exc, CheckpointError):
                raise
            raise CheckpointError(f"{where}: {exc}") from None
        net = RewardNet(mcfg, int(meta.get("head_layers", 2)))
        tensors = ckpt.read_weights(directory, meta, default_file=WEIGHTS_FILE, meta_file=META_FILE)
        ckpt.load_state_checked(net, tensors, where)
        model = cls(task_spec, mcfg, net, sl_model_id=meta.get("sl_model_id"), head_layers=int(meta.get("head_layers", 2)),
                    device=device, meta=meta, encoder_of=meta.get("encoder_of"))
        model._model_id = meta["weights"]["sha256"][:16]
        return model


class ExplicitScorer:
    """``Scorer`` over an ``ExplicitRewardModel`` (the ``sl+explicit-ras`` baseline)."""

    def __init__(self, model: ExplicitRewardModel):
        self.model = model

    @classmethod
    def from_checkpoint(cls, directory, *, device="auto") -> ExplicitScorer:
        return cls(ExplicitRewardModel.load(directory, device=device))

    @property
    def identity(self) -> str:
        return f"explicit(reward={self.model.model_id},sl={self.model.sl_model_id})"

    def score(self, cloud, candidates, *, seed: int | None = None, encoded: dict | None = None) -> np.ndarray:
        return self.model.score(cloud, candidates, seed=seed, encoded=encoded)


def bt_loss(r_w: torch.Tensor, r_l: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Bradley–Terry: masked mean of −log σ(r_w − r_l)."""
    return (-F.logsigmoid(r_w - r_l) * mask).sum() / mask.sum().clamp(min=1.0)


def _pair_rewards(net: RewardNet, batch: PairBatch, frozen_encoder: bool) -> tuple[torch.Tensor, torch.Tensor]:
    q = batch.win.shape[1]
    if frozen_encoder:
        with torch.no_grad():
            ctx = net.encoder(batch.xyz)
    else:
        ctx = net.encoder(batch.xyz)
    r = net.head(ctx, torch.cat([batch.win, batch.lose], dim=1), batch.centre if net.cfg.condition_on_centre else None)
    return r[:, :q], r[:, q:]


def _accuracy(r_w, r_l, mask) -> float:
    return float((((r_w - r_l) > 0).float() * mask).sum() / mask.sum().clamp(min=1.0))


def train_reward(sl_checkpoint_or_policy, pref_states, out_dir, config: RewardConfig | None = None) -> dict[str, Any]:
    """Train the explicit reward head on ``pref_states``' pairs; write ``reward.json`` +
    ``reward.safetensors`` + ``reward.png`` into ``out_dir``; return the summary."""
    states = list(getattr(pref_states, "states", pref_states))
    if not states:
        raise UsageError("no preference states given")
    cfg = config or RewardConfig()
    dev = resolve_device(cfg.device)
    sl = sl_checkpoint_or_policy if isinstance(sl_checkpoint_or_policy, DiffusionPolicy) else load_policy(
        sl_checkpoint_or_policy, device=dev)
    cfg = replace(cfg, pairs=cfg.pairs or PairConfig(), augment=cfg.augment or AugmentConfig.for_task(sl.task, sl.model_config.canonical_yaw))
    model = ExplicitRewardModel.from_sl(sl, cfg.head_layers, cfg.seed)
    model.device = dev
    net = model.net.to(dev)
    net.encoder.requires_grad_(cfg.train_encoder)
    if cfg.train_encoder:
        model.encoder_of = None
    params = [p for p in net.parameters() if p.requires_grad]
    scale, ordered = sl.normalizer.xy_scale, sl.task.primitive.ordered
    prepared, kept = prepare_preference_states(states, sl.normalizer, cfg.pairs)
    train_idx, val_idx = split_states(states, kept, cfg.val_fraction, cfg.seed)
    if not train_idx:
        raise UsageError("every preference state is in the validation split: nothing to train on")
    opt = torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay, foreach=True)
    frozen = not cfg.train_encoder
    loop = PairLoop(prepared, train_idx, sl.model_config.n_points, cfg.augment, scale, ordered, cfg.batch_size,
                    cfg.epochs, cfg.seed, dev)

    def step_fn(batch: PairBatch, key: BatchKey) -> tuple[torch.Tensor, float]:
        r_w, r_l = _pair_rewards(net, batch, frozen)
        return bt_loss(r_w, r_l, batch.mask), _accuracy(r_w.detach(), r_l.detach(), batch.mask)

    def held_out(batch: PairBatch) -> tuple[torch.Tensor, float]:
        batch = batch.to(dev)
        r_w, r_l = _pair_rewards(net, batch, True)
        return bt_loss(r_w, r_l, batch.mask), _accuracy(r_w, r_l, batch.mask)

    def validate() -> dict[str, float] | None:
        """Held-out BT loss and pair accuracy with fixed subsamples (comparable across epochs)."""
        net.eval()
        return validate_pairs(prepared, val_idx, batch_size=cfg.batch_size, n_points=sl.model_config.n_points,
                              scale=scale, ordered=ordered, seed=(cfg.seed, 9_000_001), pair_fn=held_out)

    st = train_pair_epochs(loop, net, opt, params, step_fn, validate, lambda step, total: lr_at(step, total, cfg),
                           grad_clip=cfg.grad_clip, description=f"train reward {sl.task.name}", metric="acc",
                           progress=cfg.progress)
    history, step, wall = st.history, st.step, st.wall_s
    net.eval()
    net.requires_grad_(False)
    summary = {
        "stage": "reward", "task": sl.task.name, "sl_model_id": sl.model_id,
        "sl_checkpoint": None if isinstance(sl_checkpoint_or_policy, DiffusionPolicy) else str(sl_checkpoint_or_policy),
        "epochs": cfg.epochs, "steps": step,
        **pair_training_fields(history, states, kept, train_idx, val_idx, cfg.pairs),
        "train_wall_s": wall, "device": str(dev),
        "config": to_dict(cfg),
        "history": history,
    }
    out = Path(out_dir)
    model_id = model.save(out, training=summary)
    plot_history(history, out / "reward.png", f"explicit reward (Bradley–Terry), {sl.task.name}", "pair accuracy")
    return {**summary, "checkpoint": str(out), "model_id": model_id, "loss_plot": str(out / "reward.png")}


def reward_describe(model: ExplicitRewardModel) -> dict[str, Any]:
    """Identity fields, as ``describe`` gives them for policies (for the CLI's info output)."""
    return {"task": model.task.name, "model": to_dict(model.model_config), "normalization": to_dict(model.normalizer),
            "head_layers": model.head_layers, "sl_model_id": model.sl_model_id, "model_id": model.model_id}

