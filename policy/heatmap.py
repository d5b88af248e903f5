"""A second stage-1 head beside the paper's diffusion head: a per-point heatmap for the first point of an
action and a mixture density for the second, relative to the first (issue 12's "different head").

Why: the diffusion head regresses both points from pooled features and, after every network change
measured (docs/decisions/0041-0047), still lands a median 2-4 cm from its labels and generalises poorly
to new states. A heatmap scores every cloud point with the same per-point function, so what it learns
at one place of the object transfers to every other place (the translation equivariance of the grid
U-Net reaches the output), and its first point always lies exactly on the observed cloud.

- first point (pick, sweep start, left grasp): a softmax over the input cloud's points, trained with
  cross-entropy against a soft target (a Gaussian of ``pick_sigma_m`` around each label's point,
  every label of a state averaged: the K + 1 labels are modes, not noise);
- second point (place, sweep end, right grasp): a mixture of ``mixtures`` axis-aligned Gaussians over its
  offset from the first point, conditioned on the first point's own feature, the cloud's global feature
  and (where the target is fixed on the table) the cloud's centre; trained by its likelihood with the
  label's own first point (teacher forcing).

Proposals: N first points drawn from the heatmap, each with the mean of one mixture component drawn from
its weights, ordered by their joint log-likelihood (so ``sl``'s rule, "first", executes the most likely of
the N; or of ``HeatmapConfig.best_of`` draws where that is set, decision 0097). Checkpoint:
``heatmap.json`` + ``heatmap.safetensors``; ``policy.checkpoint.load_policy`` loads either kind of stage-1
model from a folder.
"""

from __future__ import annotations

import math
import secrets
import time
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hardware.cloud import PointCloud
from hardware.errors import ConfigError, UsageError
from hardware.tasks import TaskSpec, get_task
from policy import checkpoint_io as ckpt
from policy.checkpoint_io import CheckpointError
from policy.config import ModelConfig, from_dict, read_config, to_dict
from policy.data import AugmentConfig, check_state, collate, prepare_states, split_by_trial
from policy.model import Candidates, EncodedState, network_input, resolve_device
from policy.network import Context, PointCloudEncoder, fourier, table_frame
from policy.normalize import Normalizer

FORMAT = "deformpam-heatmap"
FORMAT_VERSION = 1
META_FILE = "heatmap.json"
WEIGHTS_FILE = "heatmap.safetensors"
REQUIRED = ("task", "model", "heatmap", "normalization", "weights")
HEAD = "heatmap"
# HeatmapConfig.best_of per task, where it was measured on unseen seeds against n draws (decision 0097).
BEST_OF = {"rope": 32}


@dataclass(frozen=True)
class HeatmapConfig:
    """The heads on the shared point-cloud encoder (saved with the weights).

    hidden: width of the per-point and mixture MLPs. mixtures: Gaussians of the second point's offset.
    pick_sigma_m: width (m) of the soft target around a label's first point. min_sigma_m: the mixture's
    smallest standard deviation (m), so one label cannot collapse a component to a point.
    temperature: proposals draw first points and mixture components from the softmax of their logits
    divided by this (1 = the learned distribution; lower concentrates the N draws on the modes).
    max_refine_m: each point also predicts an offset (at most this far, m) from itself to the first point
    of a label near it, so the first point is not limited to the input cloud's spacing (about 1 cm on
    the rope at 1,024 points); 0 = none (the first checkpoints of this head).
    second: how the second point is chosen: "mixture" (an offset mixture; it may leave the cloud: a place,
    a sweep's end) or "points" (a second heatmap over the cloud's points, conditioned on the first point:
    both grasps of a fling lie on the cloth). ``for_task`` picks it from the primitive.
    world_xy: every point also sees its own position in the table's frame (Fourier features of the
    cloud's centre plus its offset), not only its offset from the centre: where the target is fixed on
    the table (the pile's T), whether material lies inside it decides where a sweep starts, and the
    centre alone, added once to the pooled feature, left the per-point scores blind to it (decision
    0092). Needs a model that conditions on the centre and does not turn the cloud (``for_task`` sets it
    where the task's target does not move with the object).
    best_of: where no reward chooses (the ``heatmap`` method, rule "first"), the head draws this many
    proposals (n if more) at ``best_of_temperature`` and offers the n most likely (0: n draws at
    ``temperature``, as every scored use does). Its own likelihood then chooses among more of its own
    samples from the learned distribution, which on the rope beats n draws concentrated on one mode at
    temperature 0.1 (decision 0097). ``for_task`` sets it where it was measured to help.
    """

    hidden: int = 128
    mixtures: int = 8
    pick_sigma_m: float = 0.01
    min_sigma_m: float = 0.003
    temperature: float = 0.1
    max_refine_m: float = 0.03
    second: str = "mixture"
    world_xy: bool = False
    best_of: int = 0
    best_of_temperature: float = 1.0

    @classmethod
    def for_task(cls, task: TaskSpec, **overrides) -> HeatmapConfig:
        """Points for a primitive whose two points are interchangeable grasps (the fling), else the mixture;
        table-frame positions where the target is fixed on the table. The fling's proposals draw from the
        learned distribution itself (temperature 1): at 0.1 its N grasp pairs were one pair, and where that
        pair could not be executed no candidate could (39 % of the T-shirt's steps; 0.7 % at 1, decision
        0093). ``best_of`` from ``BEST_OF``."""
        fling = not task.primitive.ordered
        return cls(**{"second": "points" if fling else "mixture", "world_xy": task.align == "none",
                      **({"temperature": 1.0} if fling else {}), "best_of": BEST_OF.get(task.name, 0),
                      **overrides})

    def __post_init__(self) -> None:
        if self.mixtures < 1 or self.hidden < 1:
            raise ConfigError(f"mixtures and hidden must be >= 1, got {self.mixtures}, {self.hidden}")
        if not (self.pick_sigma_m > 0 and self.min_sigma_m > 0):
            raise ConfigError(f"pick_sigma_m and min_sigma_m must be > 0, got {self.pick_sigma_m}, {self.min_sigma_m}")
        if not self.max_refine_m >= 0:
            raise ConfigError(f"max_refine_m must be >= 0, got {self.max_refine_m}")
        if self.second not in ("mixture", "points"):
            raise ConfigError(f"second must be 'mixture' or 'points', got {self.second!r}")
        if not (self.temperature > 0 and self.best_of_temperature > 0):
            raise ConfigError(f"temperature and best_of_temperature must be > 0, got {self.temperature}, "
                              f"{self.best_of_temperature}")
        if self.best_of < 0:
            raise ConfigError(f"best_of must be >= 0 (0: off), got {self.best_of}")


class HeatmapNet(nn.Module):
    """Encoder -> per-point logits (B, P) and, for given first points, the second point's mixture."""

    def __init__(self, cfg: ModelConfig, head: HeatmapConfig, xy_scale: float):
        super().__init__()
        if not cfg.local_k:
            raise ConfigError("the heatmap head needs per-point features: a model with local_k > 0")
        self.cfg, self.head_cfg = cfg, head
        d, h = cfg.d_model, head.hidden
        self.encoder = PointCloudEncoder(cfg)
        self.centre_proj = nn.Linear(2, d) if cfg.condition_on_centre else None
        if cfg.world_xy:  # it would be ignored: this head's own switch is HeatmapConfig.world_xy
            raise ConfigError("ModelConfig.world_xy is the diffusion denoiser's; the heatmap head takes "
                              "HeatmapConfig.world_xy")
        if head.world_xy and (not cfg.condition_on_centre or cfg.canonical_yaw):
            raise ConfigError("world_xy needs a model that conditions on the cloud centre and keeps its yaw "
                              "(condition_on_centre true, canonical_yaw false)")
        fdim = (3 + 6 * cfg.fourier_bands) * (2 if head.world_xy else 1)
        self.point_in = nn.Linear(cfg.local_dim + fdim, d)
        self.attend = nn.MultiheadAttention(d, cfg.n_heads, batch_first=True)
        self.point_mlp = nn.Sequential(nn.LayerNorm(2 * d), nn.Linear(2 * d, h), nn.GELU(), nn.Linear(h, h), nn.GELU())
        self.logit = nn.Linear(h, 1)
        self.max_refine = head.max_refine_m / xy_scale
        self.refine = nn.Linear(h, 3) if head.max_refine_m > 0 else None
        k = head.mixtures
        self.place = nn.Sequential(nn.Linear(h + d, h), nn.GELU(), nn.Linear(h, h), nn.GELU(), nn.Linear(h, k * 7))
        self.points_second = head.second == "points"
        if self.points_second:  # the second grasp's logit at every point, given the first grasp
            self.pair_at, self.pair_from = nn.Linear(h, 64), nn.Linear(h, 64)
            self.pair_offset = nn.Linear(4, 64)
            self.pair_out = nn.Sequential(nn.GELU(), nn.Linear(64, 64), nn.GELU(), nn.Linear(64, 1))
        self.log_min_sigma = math.log(head.min_sigma_m / xy_scale)

    def context(self, ctx: Context, centre: torch.Tensor | None) -> torch.Tensor:
        g = ctx.pooled
        if self.centre_proj is not None:
            if centre is None:
                raise ValueError("this model conditions on the cloud centre: pass centre (B, 2)")
            g = g + self.centre_proj(centre)
        return g

    def point_hidden(self, ctx: Context, glob: torch.Tensor, centre: torch.Tensor | None) -> torch.Tensor:
        """(B, P, hidden): every point's local feature and position (and, with ``world_xy``, its position
        in the table's frame), after attending to the cloud tokens."""
        feats = [ctx.point_feats, fourier(ctx.points, self.cfg.fourier_bands)]
        if self.head_cfg.world_xy:
            if centre is None:
                raise ValueError("this head places points in the table's frame: pass centre (B, 2)")
            feats.append(fourier(table_frame(ctx.points, centre), self.cfg.fourier_bands))
        q = self.point_in(torch.cat(feats, dim=-1))
        att = self.attend(q, ctx.tokens, ctx.tokens, need_weights=False)[0]
        both = torch.cat([q + att, glob[:, None, :].expand_as(q)], dim=-1)
        return self.point_mlp(both)

    def refined(self, xyz_at: torch.Tensor, hidden_at: torch.Tensor) -> torch.Tensor:
        """The first point chosen at cloud points ``xyz_at`` (..., 3), moved by their bounded offsets."""
        if self.refine is None:
            return xyz_at
        return xyz_at + self.max_refine * torch.tanh(self.refine(hidden_at))

    def second_logits(self, xyz: torch.Tensor, hid: torch.Tensor, first: torch.Tensor,
                      hidden_first: torch.Tensor) -> torch.Tensor:
        """(B, A, P) logits of the second point at every cloud point, for A first points (B, A, 3)."""
        off = xyz[:, None, :, :] - first[:, :, None, :]  # (B, A, P, 3)
        geo = torch.cat([off, off.norm(dim=-1, keepdim=True)], dim=-1)
        z = self.pair_at(hid)[:, None] + self.pair_from(hidden_first)[:, :, None] + self.pair_offset(geo)
        return self.pair_out(z)[..., 0]

    def mixture(self, hidden_at: torch.Tensor, glob: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(log weights (B, A, K), means (B, A, K, 3), log sigmas (B, A, K, 3)) of the second point's offset."""
        b, a, _ = hidden_at.shape
        out = self.place(torch.cat([hidden_at, glob[:, None, :].expand(b, a, -1)], dim=-1))
        out = out.reshape(b, a, self.head_cfg.mixtures, 7)
        logw = torch.log_softmax(out[..., 0], dim=-1)
        mean = out[..., 1:4]
        log_sigma = self.log_min_sigma + F.softplus(out[..., 4:7])
        return logw, mean, log_sigma

    def forward(self, xyz: torch.Tensor, centre: torch.Tensor | None = None):
        ctx = self.encoder(xyz)
        glob = self.context(ctx, centre)
        hid = self.point_hidden(ctx, glob, centre)
        return ctx, glob, hid, self.logit(hid)[..., 0]


def mixture_log_prob(logw, mean, log_sigma, x: torch.Tensor) -> torch.Tensor:
    """log p(x) under the diagonal mixture; x (B, A, 3) -> (B, A)."""
    z = (x[:, :, None, :] - mean) / log_sigma.exp()
    comp = -0.5 * z.square().sum(-1) - log_sigma.sum(-1) - 1.5 * math.log(2 * math.pi)
    return torch.logsumexp(logw + comp, dim=-1)


def _gather(hid: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """hid (B, P, H), idx (B, A) -> (B, A, H)."""
    return torch.gather(hid, 1, idx[..., None].expand(-1, -1, hid.shape[-1]))


def action_terms(net: HeatmapNet, xyz: torch.Tensor, hid: torch.Tensor, glob: torch.Tensor, logits: torch.Tensor,
                 actions: torch.Tensor, sigma: float) -> dict[str, torch.Tensor]:
    """Each action's loss terms (B, A): the first point's cross-entropy against its soft target, the second
    point's (mixture NLL or cross-entropy), and the refinement error in units of sigma (when refined).
    Their negated sum is the head's log-likelihood score of the action (stage 2 compares it)."""
    first, second = actions[:, :, 0], actions[:, :, 1]
    d2 = torch.cdist(first, xyz).square()  # (B, A, P)
    target = torch.softmax(-d2 / (2.0 * sigma * sigma), dim=-1)
    terms = {"pick_ce": -(target * torch.log_softmax(logits, dim=-1)[:, None, :]).sum(-1)}
    # the second point, conditioned on the cloud point nearest the action's first point
    near = d2.argmin(-1)
    at = _gather(hid, near)
    d2b = torch.cdist(second, xyz).square()
    if net.points_second:  # cross-entropy of the second point's soft target
        target2 = torch.softmax(-d2b / (2.0 * sigma * sigma), dim=-1)
        terms["place_nll"] = -(target2 * torch.log_softmax(net.second_logits(xyz, hid, first, at), dim=-1)).sum(-1)
    else:
        logw, mean, log_sigma = net.mixture(at, glob)
        terms["place_nll"] = -mixture_log_prob(logw, mean, log_sigma, second - first)
    if net.refine is not None:  # the nearest point's offset onto the action's first point
        err = (net.refined(torch.gather(xyz, 1, near[..., None].expand(-1, -1, 3)), at) - first).square().sum(-1)
        if net.points_second:  # the second grasp is refined from its nearest point the same way
            near2 = d2b.argmin(-1)
            err = err + (net.refined(torch.gather(xyz, 1, near2[..., None].expand(-1, -1, 3)), _gather(hid, near2))
                         - second).square().sum(-1)
        terms["refine"] = err / (2.0 * sigma * sigma)
    return terms


def action_scores(net: HeatmapNet, xyz: torch.Tensor, actions: torch.Tensor, centre: torch.Tensor | None,
                  sigma: float) -> torch.Tensor:
    """The head's log-likelihood score (B, A) of ``actions`` (normalised) on clouds ``xyz``: minus its training
    loss, action by action (what Diffusion-DPO's ELBO is for the diffusion head, here exact)."""
    _, glob, hid, logits = net(xyz, centre)
    return -sum(action_terms(net, xyz, hid, glob, logits, actions, sigma).values())


def heatmap_loss(net: HeatmapNet, xyz: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor,
                 centre: torch.Tensor | None, sigma: float) -> tuple[torch.Tensor, dict[str, float]]:
    """The training loss: every term of ``action_terms`` averaged over the labelled actions."""
    _, glob, hid, logits = net(xyz, centre)
    n = mask.sum().clamp(min=1.0)
    terms = {k: (v * mask).sum() / n for k, v in action_terms(net, xyz, hid, glob, logits, actions, sigma).items()}
    return sum(terms.values()), {k: float(v.detach()) for k, v in terms.items()}


class HeatmapPolicy:
    """A trained heatmap head for one task: the same ``encode`` / ``propose`` as ``DiffusionPolicy``."""

    head = HEAD

    def __init__(self, task: TaskSpec | str, model: ModelConfig, head: HeatmapConfig | None = None, *,
                 net: HeatmapNet | None = None, device="auto", seed: int = 0):
        self.task = get_task(task) if isinstance(task, str) else task
        self.model_config, self.heatmap_config = model, head or HeatmapConfig.for_task(self.task)
        self.normalizer = Normalizer.for_task(self.task, model.n_points, model.canonical_yaw)
        self.device = resolve_device(device)
        if net is None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                net = HeatmapNet(model, self.heatmap_config, self.normalizer.xy_scale)
        self.net = net.to(self.device).eval()
        self._model_id: str | None = None
        self.checkpoint_meta: dict | None = None
        self.temperature = self.heatmap_config.temperature  # may be changed for one use (bench, sweeps)

    @property
    def model_id(self) -> str:
        if self._model_id is None:
            self._model_id = ckpt.digest(ckpt.weights_bytes(self.net))[:16]
        return self._model_id

    def refresh_id(self) -> None:
        self._model_id = None

    @torch.no_grad()
    def encode(self, points: np.ndarray | PointCloud, seed: int = 0) -> EncodedState:
        xyz, frame, centre = network_input(self.normalizer, self.model_config, points, seed, self.device)
        self.net.eval()
        return EncodedState(ctx=self.net.encoder(xyz), frame=frame, centre=centre, xyz=xyz)

    @torch.no_grad()
    def sample_state(self, state: EncodedState, n: int, seed: int, *,
                     temperature: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(normalised actions (n, 2, 3), joint log-likelihoods (n,)), most likely first; drawn at
        ``temperature`` (None: ``self.temperature``)."""
        gen = torch.Generator().manual_seed(int(seed))
        glob, hid = self.features(state)
        tau = self.temperature if temperature is None else float(temperature)
        logp = torch.log_softmax(self.net.logit(hid)[0, :, 0], dim=-1).cpu()
        idx = torch.multinomial(torch.softmax(logp / tau, dim=-1), n, replacement=True, generator=gen)
        at = idx.to(self.device)
        first = self.net.refined(state.xyz[:, at], hid[:, at])[0].cpu()
        rows = torch.arange(n)
        if self.net.points_second:
            logp2 = torch.log_softmax(self.net.second_logits(state.xyz, hid, state.xyz[:, at], hid[:, at])[0],
                                      dim=-1).cpu()
            idx2 = torch.multinomial(torch.softmax(logp2 / tau, dim=-1), 1, generator=gen)[:, 0]
            at2 = idx2.to(self.device)
            second = self.net.refined(state.xyz[:, at2], hid[:, at2])[0].cpu()
            score = logp[idx] + logp2[rows, idx2]
        else:
            logw, mean, _ = self.net.mixture(hid[:, at], glob)
            logw, mean = logw[0].cpu(), mean[0].cpu()
            comp = torch.multinomial(torch.softmax(logw / tau, dim=-1), 1, generator=gen)[:, 0]
            second = first + mean[rows, comp]
            score = logp[idx] + logw[rows, comp]
        acts = torch.stack([first, second], dim=1)
        order = torch.argsort(score, descending=True, stable=True)
        return acts[order].numpy(), score[order].numpy()

    @torch.no_grad()
    def features(self, state: EncodedState) -> tuple[torch.Tensor, torch.Tensor]:
        """(global context, per-point hidden features) of ``state``: computed once, then reused by the
        proposal and the implicit reward's score of the same state (``EncodedState.derived``)."""
        hit = state.derived.get(self.model_id)
        if hit is None:
            self.net.eval()
            glob = self.net.context(state.ctx, state.centre)
            hit = state.derived[self.model_id] = (glob, self.net.point_hidden(state.ctx, glob, state.centre))
        return hit

    @property
    def sigma(self) -> float:
        """The soft target's width in normalised units (what the scores are measured with)."""
        return self.heatmap_config.pick_sigma_m / self.normalizer.xy_scale

    @torch.no_grad()
    def log_likelihood(self, state: EncodedState, points: np.ndarray) -> np.ndarray:
        """The head's log-likelihood score (n,) of actions ``points`` (n, 2, 3), world frame, on ``state``."""
        x = torch.from_numpy(state.frame.to_norm(np.asarray(points, np.float32)).astype(np.float32))[None]
        glob, hid = self.features(state)
        terms = action_terms(self.net, state.xyz, hid, glob, self.net.logit(hid)[..., 0], x.to(self.device),
                             self.sigma)
        return (-sum(terms.values()))[0].cpu().numpy().astype(np.float32)

    def propose_state(self, state: EncodedState, n: int, seed: int, *, best_of: bool = False) -> Candidates:
        """``n`` candidates, most likely first. ``best_of`` (where nothing else will choose among them):
        the n most likely of max(n, the config's ``best_of``) draws at its ``best_of_temperature``;
        without it, or where the config's ``best_of`` is 0, n draws at ``self.temperature``."""
        if n < 1:
            raise ConfigError(f"n must be at least 1, got {n}")
        draws, tau = self._draws(n, best_of)
        acts = self.sample_state(state, draws, seed, temperature=tau)[0][:n]
        world = self.task.clip_to_workspace(state.frame.to_world(acts))
        return Candidates(points=world, primitive=self.task.primitive, task=self.task.name, model_id=self.model_id,
                          seed=int(seed), steps=0, eta=0.0)

    def _draws(self, n: int, best_of: bool) -> tuple[int, float]:
        """(how many proposals to draw, at which temperature) for ``n`` candidates (``propose_state``)."""
        cfg = self.heatmap_config
        return (max(n, cfg.best_of), cfg.best_of_temperature) if best_of and cfg.best_of > 0 else (n, self.temperature)

    def describe_proposal(self, n: int, best_of: bool = False) -> str:
        """How ``propose_state(..., n, ..., best_of=best_of)`` draws its candidates, in words."""
        draws, tau = self._draws(n, best_of)
        return f"the {n} most likely of {draws} draws at temperature {tau:g}" if draws > n else \
            f"{n} draws at temperature {tau:g}"

    def propose(self, cloud, n: int = 8, seed: int | None = None, *, steps: int | None = None,
                eta: float | None = None) -> Candidates:
        """``n`` candidates for the state in ``cloud`` (world frame); ``steps`` / ``eta`` mean nothing here."""
        seed = secrets.randbits(63) if seed is None else int(seed)
        return self.propose_state(self.encode(cloud, seed), n, seed)

    def save(self, directory, training: dict | None = None) -> str:
        blob = ckpt.weights_bytes(self.net)
        weights = ckpt.weights_record(self.net, blob, WEIGHTS_FILE)
        meta = {
            "format": FORMAT, "format_version": FORMAT_VERSION, "head": HEAD, "task": self.task.name,
            "primitive": self.task.primitive.value, "model": to_dict(self.model_config),
            "heatmap": to_dict(self.heatmap_config), "normalization": to_dict(self.normalizer),
            "model_id": weights["sha256"][:16], "weights": weights, "training": training or {},
            "code_version": ckpt.code_version().to_json(), "saved_at": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        ckpt.write_checkpoint(directory, meta, blob, meta_file=META_FILE)
        self._model_id = weights["sha256"][:16]
        self.checkpoint_meta = meta
        return self._model_id

    @classmethod
    def load(cls, directory, task: TaskSpec | str | None = None, *, device="auto") -> HeatmapPolicy:
        """Load a heatmap checkpoint (JSON + safetensors only; size and sha256 checked first)."""
        where = f"heatmap checkpoint {directory}"
        meta = ckpt.read_meta(directory, meta_file=META_FILE, fmt=FORMAT, versions=(FORMAT_VERSION,),
                              required=REQUIRED, kind="heatmap policy")
        want = get_task(task) if isinstance(task, str) else task
        try:
            task_spec = want or get_task(meta["task"])
            ckpt.check_compatible(meta, task_spec, None, where)
            mcfg = read_config(ModelConfig, meta["model"], "model", legacy=False)[0]
            hcfg = from_dict(HeatmapConfig, meta["heatmap"])
        except (KeyError, ValueError, TypeError) as exc:
            if isinstance(exc, CheckpointError):
                raise
            raise CheckpointError(f"{where}: {exc}") from None
        net = HeatmapNet(mcfg, hcfg, Normalizer.for_task(task_spec, mcfg.n_points, mcfg.canonical_yaw).xy_scale)
        ckpt.load_state_checked(net, ckpt.read_weights(directory, meta, default_file=WEIGHTS_FILE,
                                                       meta_file=META_FILE), where)
        policy = cls(task_spec, mcfg, hcfg, net=net, device=device)
        policy._model_id = meta["weights"]["sha256"][:16]
        policy.checkpoint_meta = meta
        return policy


def is_heatmap_checkpoint(directory) -> bool:
    """A folder that holds a heatmap head (and no diffusion policy)."""
    d = Path(directory)
    return (d / META_FILE).is_file() and not (d / ckpt.META_FILE).is_file()


# -- training ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class HeatmapTrainConfig:
    """Training of the heatmap head (AdamW, linear warm-up then cosine; batch = states, all their labels).

    The same data, split, augmentation and network preset as stage-1 SL, so the two heads are compared on
    equal terms. ``eval_every``: epochs between held-out sample-fidelity checks (0 = only at the end).
    ``a0_weight``: the share of a state's training weight on its optimal action a0, the rest shared by its
    auxiliary actions (None: every label weighs the same, the paper's stage-1 objective; a state without
    auxiliary actions is unaffected). Each state keeps its total weight, and the validation loss stays
    unweighted so it compares across settings.
    """

    epochs: int = 150
    batch_size: int = 30
    lr: float = 1e-3
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    grad_clip: float | None = 1.0
    val_fraction: float = 0.1
    seed: int = 0
    device: str = "auto"
    progress: bool = True
    model: ModelConfig | None = None
    head: HeatmapConfig | None = None
    augment: AugmentConfig | None = None
    a0_weight: float | None = None

    def __post_init__(self) -> None:
        if self.a0_weight is not None and not 0.0 < self.a0_weight <= 1.0:
            raise ConfigError(f"a0_weight must be in (0, 1], got {self.a0_weight}")


def label_weights(mask: torch.Tensor, a0_weight: float | None) -> torch.Tensor:
    """Per-label training weights (B, A) from the label mask: a state's first label (its a0) gets
    ``a0_weight`` of the state's k labels' total weight k, its other k - 1 labels share the rest; None (or a
    state with one label) leaves the mask as it is."""
    if a0_weight is None:
        return mask
    k = mask.sum(dim=1, keepdim=True)
    many = k > 1
    aux = torch.where(many, (1.0 - a0_weight) * k / (k - 1).clamp(min=1.0), torch.ones_like(k))
    w = mask * aux
    w[:, :1] = torch.where(many, a0_weight * k, mask[:, :1])
    return w


def _lr(step: int, total: int, cfg: HeatmapTrainConfig) -> float:
    warm = min(cfg.warmup_steps, max(1, total // 20))
    if step < warm:
        return cfg.lr * (step + 1) / warm
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm))))


def train_heatmap(states, task: TaskSpec | str, out_dir, config: HeatmapTrainConfig | None = None,
                  on_epoch=None) -> dict[str, Any]:
    """Train the heatmap head on stage-1 ``states`` (``SLState``s or an ``SLDataset``); writes
    ``heatmap.json`` + ``heatmap.safetensors`` + ``heatmap.png`` into ``out_dir``; returns the summary.
    ``on_epoch(epoch, policy)``: as for ``policy.train_sl.train`` (sample fidelity beside the loss)."""
    from policy.training_ui import plot_losses, progress_bar

    states = list(getattr(states, "states", states))
    if not states:
        raise UsageError("no stage-1 states given: nothing to train the heatmap head on")
    task = get_task(task) if isinstance(task, str) else task
    cfg = config or HeatmapTrainConfig()
    model = cfg.model or ModelConfig.preset("small", task)
    cfg = replace(cfg, model=model, head=cfg.head or HeatmapConfig.for_task(task),
                  augment=cfg.augment or AugmentConfig.for_task(task, model.canonical_yaw))
    dev = resolve_device(cfg.device)
    for i, s in enumerate(states):
        check_state(s, i)
    policy = HeatmapPolicy(task, model, cfg.head, device=dev, seed=cfg.seed)
    net, norm = policy.net, policy.normalizer
    prepared = prepare_states(states, norm)
    train_idx, val_idx = split_by_trial(states, cfg.val_fraction, cfg.seed)
    if not train_idx:
        raise UsageError("every state is in the validation split: nothing to train on")
    sigma = cfg.head.pick_sigma_m / norm.xy_scale
    ordered = task.primitive.ordered
    per_epoch = math.ceil(len(train_idx) / cfg.batch_size)
    total = per_epoch * cfg.epochs
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, foreach=True)
    rng = np.random.default_rng([cfg.seed, 11])
    centre_of = (lambda b: b.centre) if model.condition_on_centre else (lambda b: None)

    @torch.no_grad()
    def validate() -> dict[str, float] | None:
        if not val_idx:
            return None
        net.eval()
        vrng = np.random.default_rng([cfg.seed, 12])
        sums, n = {k: 0.0 for k in ("pick_ce", "place_nll", "refine")[:3 if net.refine is not None else 2]}, 0.0
        for s in range(0, len(val_idx), cfg.batch_size):
            b = collate([prepared[i] for i in val_idx[s:s + cfg.batch_size]], model.n_points, vrng, None,
                        norm.xy_scale, ordered).to(dev)
            _, parts = heatmap_loss(net, b.xyz, b.actions, b.mask, centre_of(b), sigma)
            w = float(b.mask.sum())
            sums = {k: v + parts[k] * w for k, v in sums.items()}
            n += w
        return {k: v / n for k, v in sums.items()}

    history: list[dict[str, Any]] = []
    step, t0 = 0, time.perf_counter()
    with progress_bar(cfg.progress) as bar:
        job = bar.add_task(f"train heatmap {task.name}", total=total, loss=float("nan"), val="-", its=0.0)
        for epoch in range(cfg.epochs):
            net.train()
            order = rng.permutation(train_idx)
            losses = []
            for s in range(0, len(order), cfg.batch_size):
                b = collate([prepared[i] for i in order[s:s + cfg.batch_size]], model.n_points, rng, cfg.augment,
                            norm.xy_scale, ordered).to(dev)
                for g in opt.param_groups:
                    g["lr"] = _lr(step, total, cfg)
                loss, _ = heatmap_loss(net, b.xyz, b.actions, label_weights(b.mask, cfg.a0_weight), centre_of(b),
                                       sigma)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip:
                    torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
                opt.step()
                losses.append(float(loss.detach()))
                step += 1
                bar.update(job, advance=1, loss=losses[-1], its=step / max(time.perf_counter() - t0, 1e-9))
            val = validate()
            val_total = None if val is None else sum(val.values())
            history.append({"epoch": epoch + 1, "step": step, "train_loss": float(np.mean(losses)),
                            "val_loss": val_total, **({f"val_{k}": v for k, v in val.items()} if val else {})})
            if on_epoch is not None:
                policy.refresh_id()
                history[-1].update(on_epoch(epoch + 1, policy) or {})
            bar.update(job, val="-" if val_total is None else f"{val_total:.3f}")
    net.eval()
    wall = time.perf_counter() - t0
    summary = {
        "stage": "sl", "head": HEAD, "task": task.name, "epochs": cfg.epochs, "steps": step,
        "states_train": len(train_idx), "states_val": len(val_idx),
        "labels_train": int(sum(len(prepared[i].actions) for i in train_idx)),
        "final_train_loss": history[-1]["train_loss"], "final_val_loss": history[-1]["val_loss"],
        "train_wall_s": wall, "device": str(dev), "config": to_dict(cfg), "history": history,
    }
    out = Path(out_dir)
    model_id = policy.save(out, training=summary)
    plot_losses(history, out / "heatmap.png", f"heatmap head, {task.name}", log=False,
                ylabel="loss (first-point cross-entropy + second-point NLL)")
    return {**summary, "checkpoint": str(out), "model_id": model_id, "loss_plot": str(out / "heatmap.png")}
