"""Stage 2 for the heatmap head: DPO on its exact log-likelihood, and the implicit reward it gives.

The paper aligns the diffusion head with Diffusion-DPO, whose per-action likelihood is a noisy ELBO
(noise draws, a timestep band). The heatmap head (``policy.heatmap``) scores an action in closed form
(minus its training loss, ``action_scores``), so DPO's loss is the original one on that score:
−log σ(β [(s_θ(w) − s_ref(w)) − (s_θ(l) − s_ref(l))]) over the same preference pairs as the paper's
stage 2, with the SL head frozen as the reference; the implicit reward of a candidate is
s_θ(a) − s_ref(a), computed in one pass, no noise draws. Method ``heatmap-pam``: the SL heatmap proposes,
this reward picks (not the paper's; docs/decisions/0091-heatmap-dpo.md).
"""

from __future__ import annotations

import copy
from concurrent.futures import Future
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from hardware.errors import UsageError
from policy.checkpoint import CheckpointError, load_policy
from policy.config import to_dict
from policy.data import AugmentConfig
from policy.heatmap import HeatmapPolicy, action_scores
from policy.model import resolve_device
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
from policy.rewards import SideWorker, candidate_points, cloud_points, default_seed


@dataclass(frozen=True)
class HeatmapDPOConfig:
    """DPO of the heatmap head (AdamW, warm-up then cosine; batch = states, all their pairs).

    beta: scale of the score differences in the loss (scores are in nats of the head's loss).
    """

    epochs: int = 40
    batch_size: int = 8
    lr: float = 1e-4
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 20
    grad_clip: float | None = 1.0
    beta: float = 1.0
    val_fraction: float = 0.1
    pairs: PairConfig | None = None
    augment: AugmentConfig | None = None
    seed: int = 0
    device: str = "auto"
    progress: bool = True


def _sl(value, device) -> HeatmapPolicy:
    sl = value if isinstance(value, HeatmapPolicy) else load_policy(value, device=device)
    if not isinstance(sl, HeatmapPolicy):
        raise UsageError("heatmap DPO finetunes a heatmap head: the SL checkpoint is a diffusion policy "
                         "(use 'deformpam train dpo' for it)")
    return sl


def _margins(net, ref, batch: PairBatch, sigma: float, beta: float, centred: bool) -> torch.Tensor:
    q = batch.win.shape[1]
    acts = torch.cat([batch.win, batch.lose], dim=1)
    centre = batch.centre if centred else None
    s = action_scores(net, batch.xyz, acts, centre, sigma)
    with torch.no_grad():
        r = action_scores(ref, batch.xyz, acts, centre, sigma)
    d = s - r
    return beta * (d[:, :q] - d[:, q:])


def _masked(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


def train_heatmap_dpo(sl_checkpoint_or_policy, pref_states, out_dir,
                      config: HeatmapDPOConfig | None = None) -> dict[str, Any]:
    """DPO-finetune a copy of the SL heatmap head on ``pref_states``' pairs; write the checkpoint
    (``heatmap.json`` recording the SL model_id) and ``dpo.png`` into ``out_dir``; return the summary."""
    from policy.train_sl import lr_at

    states = list(getattr(pref_states, "states", pref_states))
    if not states:
        raise UsageError("no preference states given")
    cfg = config or HeatmapDPOConfig()
    dev = resolve_device(cfg.device)
    sl = _sl(sl_checkpoint_or_policy, dev)
    cfg = replace(cfg, pairs=cfg.pairs or PairConfig(),
                  augment=cfg.augment or AugmentConfig.for_task(sl.task, sl.model_config.canonical_yaw))
    ref = sl.net.to(dev).eval().requires_grad_(False)
    policy = HeatmapPolicy(sl.task, sl.model_config, sl.heatmap_config, net=copy.deepcopy(sl.net), device=dev)
    net = policy.net.requires_grad_(True)
    params = list(net.parameters())
    prepared, kept = prepare_preference_states(states, sl.normalizer, cfg.pairs)
    train_idx, val_idx = split_states(states, kept, cfg.val_fraction, cfg.seed)
    if not train_idx:
        raise UsageError("every preference state is in the validation split: nothing to train on")
    opt = torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay, foreach=True)
    centred = sl.model_config.condition_on_centre
    loop = PairLoop(prepared, train_idx, sl.model_config.n_points, cfg.augment, sl.normalizer.xy_scale,
                    sl.task.primitive.ordered, cfg.batch_size, cfg.epochs, cfg.seed, dev)

    def step_fn(batch: PairBatch, key: BatchKey) -> tuple[torch.Tensor, float]:
        m = _margins(net, ref, batch, sl.sigma, cfg.beta, centred)
        return _masked(-F.logsigmoid(m), batch.mask), float(_masked((m.detach() > 0).float(), batch.mask))

    def held_out(batch: PairBatch) -> tuple[torch.Tensor, float]:
        batch = batch.to(dev)
        m = _margins(net, ref, batch, sl.sigma, cfg.beta, centred)
        return _masked(-F.logsigmoid(m), batch.mask), float(_masked((m > 0).float(), batch.mask))

    def validate() -> dict[str, float] | None:
        net.eval()
        return validate_pairs(prepared, val_idx, batch_size=cfg.batch_size, n_points=sl.model_config.n_points,
                              scale=sl.normalizer.xy_scale, ordered=sl.task.primitive.ordered,
                              seed=(cfg.seed, 9_000_003), pair_fn=held_out)

    st = train_pair_epochs(loop, net, opt, params, step_fn, validate, lambda step, total: lr_at(step, total, cfg),
                           grad_clip=cfg.grad_clip, description=f"train heatmap DPO {sl.task.name}", metric="acc",
                           progress=cfg.progress)
    net.eval().requires_grad_(False)
    h = st.history
    summary = {
        "stage": "dpo", "head": "heatmap", "task": sl.task.name, "sl_model_id": sl.model_id,
        "sl_checkpoint": None if isinstance(sl_checkpoint_or_policy, HeatmapPolicy) else str(sl_checkpoint_or_policy),
        "epochs": cfg.epochs, "steps": st.step, **pair_training_fields(h, states, kept, train_idx, val_idx, cfg.pairs),
        "train_wall_s": st.wall_s,
        "device": str(dev), "config": to_dict(cfg), "history": h,
    }
    out = Path(out_dir)
    policy.refresh_id()
    model_id = policy.save(out, training=summary)
    plot_history(h, out / "dpo.png", f"heatmap DPO, {sl.task.name}", "implicit accuracy")
    return {**summary, "checkpoint": str(out), "model_id": model_id, "loss_plot": str(out / "dpo.png")}


class HeatmapImplicitScorer(SideWorker):
    """The implicit reward of a DPO-finetuned heatmap head against its SL reference: s_θ(a) − s_ref(a).

    parallel: the DPO head encodes beside the proposal (``prefetch``) and scores on a worker thread
    beside the SL head (None: on a CPU with two usable cores); the rewards are the same either way."""

    def __init__(self, dpo: HeatmapPolicy, sl: HeatmapPolicy, *, check_reference: bool = True,
                 parallel: bool | None = None):
        made_from = ((dpo.checkpoint_meta or {}).get("training") or {}).get("sl_model_id")
        if check_reference and made_from is not None and made_from != sl.model_id:
            raise CheckpointError(f"the heatmap DPO model was finetuned from SL model {made_from}, not "
                                  f"{sl.model_id} (or pass check_reference=False)")
        self.dpo, self.sl = dpo, sl
        super().__init__(sl.device, parallel)

    @property
    def identity(self) -> str:
        return f"heatmap-implicit(dpo={self.dpo.model_id},sl={self.sl.model_id})"

    def prefetch(self, cloud, seed: int, *, have: str | None = None) -> Future[dict]:
        """Start encoding ``cloud`` with the head(s) the caller does not encode itself (``have``)."""
        todo = [p for p in (self.dpo, self.sl) if p.model_id != have]
        return self._run(lambda: {p.model_id: p.encode(cloud_points(cloud), int(seed)) for p in todo})

    def score(self, cloud, candidates, *, seed: int | None = None, encoded: dict | None = None) -> np.ndarray:
        """float32 (n,) rewards; both heads see the same subsample of the cloud (the proposer's, when given)."""
        s = default_seed(candidates, seed)
        pts = candidate_points(candidates)
        encoded = encoded or {}

        def state(p: HeatmapPolicy):
            return encoded.get(p.model_id) or p.encode(cloud_points(cloud), s)

        mine = self._run(lambda: self.dpo.log_likelihood(state(self.dpo), pts))
        ref = self.sl.log_likelihood(state(self.sl), pts)  # here, while the worker scores the DPO head
        return (mine.result() - ref).astype(np.float32)
