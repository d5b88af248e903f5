"""The paper's methods by name, for runs and evaluation: who proposes, who scores, how one is chosen.

==================  ==========  =====================  =======  =================================================
name                proposes    scores                 rule     checkpoints (roles)
==================  ==========  =====================  =======  =================================================
sl                  SL          -                      first    sl
sl+sl               SL+SL       -                      first    sl+sl (SL retrained with the stage-2 a0s)
dpo+implicit-ras    DPO         implicit (DPO vs SL)   argmax   dpo, sl
sl+explicit-ras     SL          explicit BT head       argmax   sl, reward
deformpam           SL          implicit (DPO vs SL)   argmax   sl, dpo
random              SL          -                      random   sl
heatmap             heatmap     -                      first    heatmap (policy.heatmap; not the paper's)
heatmap-pam         heatmap     implicit (its DPO)     argmax   heatmap, heatmap-dpo (policy.heatmap_dpo)
==================  ==========  =====================  =======  =================================================

``sl`` tries its samples in proposal order, which is a random choice in distribution; ``random``
records an explicit seeded draw. Any RAS method can take ``rule="softmax"`` with a temperature.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from hardware.errors import ConfigError
from hardware.primitives import Action
from policy.checkpoint import CheckpointError, load_policy
from policy.method_specs import METHODS, ROLES, MethodSpec
from policy.model import Candidates, DiffusionPolicy, EncodedState
from policy.rewards import DEFAULT_DRAWS, ImplicitScorer, Prefetching, Scorer
from policy.selection import RULES, SafetyCheck, SelectionResult, select, selection_order, selection_rng


@dataclass(frozen=True, eq=False)
class Decision:
    """One step's decision: candidates, their rewards (None without a scorer), the selection and timings.

    scorer: the scorer's identity string (None without one). identities: model_id per checkpoint role.
    timings_ms: propose, score, select (the safety checks included) and total.
    """

    method: str
    candidates: Candidates
    rewards: np.ndarray | None
    scorer: str | None
    selection: SelectionResult
    seed: int
    identities: dict[str, str] = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def index(self) -> int | None:
        return self.selection.index

    @property
    def ok(self) -> bool:
        return self.selection.ok

    @property
    def action(self) -> Action | None:
        return None if self.index is None else self.candidates.action(self.index)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record (candidates as nested lists)."""
        return {"method": self.method, "seed": self.seed, "candidates": self.candidates.points.tolist(),
                "proposer_model_id": self.candidates.model_id,
                "rewards": None if self.rewards is None else [float(r) for r in self.rewards],
                "scorer": self.scorer, "selection": self.selection.to_dict(), "identities": dict(self.identities),
                "timings_ms": dict(self.timings_ms)}


class Method:
    """A proposer, an optional scorer and a selection rule; ``propose_and_select`` is one decision."""

    def __init__(self, spec: MethodSpec, proposer: DiffusionPolicy, scorer: Scorer | None = None, *,
                 rule: str | None = None, temperature: float = 1.0, steps: int | None = None,
                 eta: float | None = None, identities: dict[str, str] | None = None):
        rule = rule or spec.rule
        if rule not in RULES:
            raise ConfigError(f"rule must be one of {RULES}, got {rule!r}")
        if rule in ("argmax", "softmax") and scorer is None:
            raise ConfigError(f"rule {rule!r} needs a scorer; method {spec.name!r} has none")
        self.spec, self.proposer, self.scorer = spec, proposer, scorer
        self.rule, self.temperature, self.steps, self.eta = rule, float(temperature), steps, eta
        self.identities = dict(identities or {})

    @property
    def name(self) -> str:
        return self.spec.name

    def proposal_note(self, n: int) -> str:
        """How this method draws its ``n`` candidates, in words (the console's preamble says it)."""
        p = self.proposer
        if getattr(p, "head", None) == "heatmap":
            return p.describe_proposal(n, best_of=self._best_of)  # type: ignore[attr-defined]
        return f"{n} samples of {self.steps or p.diffusion_config.inference_steps} denoising steps"

    @property
    def _best_of(self) -> bool:
        """Nothing but the proposal order chooses (rule "first"): a heatmap head may offer its most likely."""
        return self.rule == "first"

    def propose_and_score(self, cloud, n: int = 8, seed: int | None = None) -> Scored:
        """Propose ``n`` candidates and score them (if the method scores); the rule's order of trial.
        One seed drives proposal, scoring and the order (drawn and recorded when None). The scorer
        reuses the proposer's encoding of the cloud."""
        seed = secrets.randbits(63) if seed is None else int(seed)
        t0 = time.perf_counter()
        # A scorer that can encode ahead does so beside the proposal (its encoder pass is then free).
        ahead = (self.scorer.prefetch(cloud, seed, have=self.proposer.model_id)
                 if isinstance(self.scorer, Prefetching) else None)
        state = self.proposer.encode(cloud, seed)
        cands = propose_encoded(self.proposer, state, n, seed, steps=self.steps, eta=self.eta,
                                best_of=self._best_of)
        encoded = {self.proposer.model_id: state} | (ahead.result() if ahead is not None else {})
        t1 = time.perf_counter()
        rewards = None
        if self.scorer is not None:
            rewards = np.asarray(self.scorer.score(cloud, cands, seed=seed, encoded=encoded))
        t2 = time.perf_counter()
        order = selection_order(rewards, n, self.rule, temperature=self.temperature, rng=selection_rng(seed))
        return Scored(cands, rewards, order, seed, {"propose": (t1 - t0) * 1e3, "score": (t2 - t1) * 1e3})

    def propose_and_select(self, cloud, n: int = 8, seed: int | None = None,
                           check: SafetyCheck | None = None, *, max_tries: int | None = None) -> Decision:
        """Propose ``n`` candidates, score them (if the method scores), and pick the first of the rule's
        order that passes ``check``. One seed drives proposal, scoring and selection (drawn and
        recorded when None)."""
        scored = self.propose_and_score(cloud, n, seed)
        t2 = time.perf_counter()
        sel = select(scored.candidates, scored.rewards, self.rule, check=check, temperature=self.temperature,
                     seed=scored.seed, max_tries=max_tries)
        ms = dict(scored.timings_ms) | {"select": (time.perf_counter() - t2) * 1e3}
        ms["total"] = ms["propose"] + ms["score"] + ms["select"]
        return Decision(self.name, scored.candidates, scored.rewards,
                        None if self.scorer is None else self.scorer.identity, sel, scored.seed, self.identities, ms)


@dataclass(frozen=True, eq=False)
class Scored:
    """A method's candidates for one state, their rewards (None without a scorer) and the order in which
    its rule would try them: what a front end shows before the operator or the selector decides."""

    candidates: Candidates
    rewards: np.ndarray | None
    order: tuple[int, ...]
    seed: int
    timings_ms: dict[str, float] = field(default_factory=dict)


def propose_encoded(policy: DiffusionPolicy, state: EncodedState, n: int, seed: int, *, steps: int | None = None,
                    eta: float | None = None, best_of: bool = False) -> Candidates:
    """``policy.propose(cloud, n, seed)`` from ``state = policy.encode(cloud, seed)`` (bit for bit the
    same candidates; tested), so the scorer can reuse the proposer's encoding of the cloud. ``best_of``:
    nothing but the proposal order will choose (rule "first"), so a heatmap head may offer the most likely
    of more draws (``HeatmapConfig.best_of``); a diffusion policy ignores it."""
    if n < 1:
        raise ConfigError(f"n must be at least 1, got {n}")
    if getattr(policy, "head", None) == "heatmap":  # another stage-1 head, its own sampler (policy.heatmap)
        return policy.propose_state(state, n, seed, best_of=best_of)  # type: ignore[attr-defined]
    steps = policy.diffusion_config.inference_steps if steps is None else int(steps)
    eta = policy.diffusion_config.eta if eta is None else float(eta)
    gen = torch.Generator().manual_seed(int(seed))
    noise = torch.randn((n, 2, 3), generator=gen)
    norm = policy.sample(state, noise, steps=steps, eta=eta, generator=gen)
    world = policy.task.clip_to_workspace(state.frame.to_world(norm.cpu().numpy()))
    return Candidates(points=world, primitive=policy.task.primitive, task=policy.task.name, model_id=policy.model_id,
                      seed=int(seed), steps=steps, eta=eta)


def method_spec(name: str) -> MethodSpec:
    try:
        return METHODS[name]
    except KeyError:
        raise ConfigError(f"unknown method {name!r}; choose one of {sorted(METHODS)}") from None


def _load(role: str, value, device):
    if role == "reward":
        from policy.explicit import ExplicitRewardModel

        return value if isinstance(value, ExplicitRewardModel) else ExplicitRewardModel.load(value, device=device)
    return value if isinstance(value, DiffusionPolicy) or hasattr(value, "propose_state") else load_policy(
        value, device=device)


def build_method(name: str, checkpoints: Mapping[str, Any], *, device="auto", draws: int = DEFAULT_DRAWS,
                 rule: str | None = None, temperature: float = 1.0, steps: int | None = None,
                 eta: float | None = None, check_reference: bool = True) -> Method:
    """Build method ``name`` from ``checkpoints``: role ("sl", "dpo", "sl+sl", "reward") -> checkpoint
    folder or loaded model. Only the roles the method needs are loaded; a missing one is named.
    ``check_reference``: refuse a DPO model or reward head made from another SL model than the given one.
    """
    spec = method_spec(name)
    unknown = sorted(set(checkpoints) - set(ROLES))
    if unknown:
        raise ConfigError(f"unknown checkpoint role(s) {unknown}; roles are {list(ROLES)}")
    missing = [r for r in spec.requires if checkpoints.get(r) is None]
    if missing:
        raise ConfigError(f"method {name!r} needs checkpoints for roles {list(spec.requires)}; missing: {missing}")
    models = {r: _load(r, checkpoints[r], device) for r in spec.requires}
    heatmaps = [r for r, m in models.items() if getattr(m, "head", None) == "heatmap"]
    for role in ("heatmap", "heatmap-dpo"):
        if role in models and role not in heatmaps:
            raise ConfigError(f"the '{role}' checkpoint is a diffusion policy, not a heatmap head (train one with "
                              f"'deformpam train {role}', or give this one as the SL or DPO policy)")
    if heatmaps and spec.scorer == "implicit":
        raise ConfigError(f"method {name!r} scores with the implicit reward, which compares two diffusion models; "
                          f"the {'/'.join(heatmaps)} checkpoint is a heatmap head (run it with method 'sl' or 'random')")
    scorer: Scorer | None = None
    if spec.scorer == "implicit":
        scorer = ImplicitScorer(models["dpo"], models["sl"], draws=draws, check_reference=check_reference)
    elif spec.scorer == "heatmap-implicit":
        from policy.heatmap_dpo import HeatmapImplicitScorer

        scorer = HeatmapImplicitScorer(models["heatmap-dpo"], models["heatmap"], check_reference=check_reference)
    elif spec.scorer == "explicit":
        from policy.explicit import ExplicitScorer

        reward = models["reward"]
        if check_reference and reward.sl_model_id is not None and reward.sl_model_id != models["sl"].model_id:
            raise CheckpointError(f"the reward head was trained on SL model {reward.sl_model_id}, not "
                                  f"{models['sl'].model_id} (or pass check_reference=False)")
        scorer = ExplicitScorer(reward)
    identities = {r: m.model_id for r, m in models.items()}
    return Method(spec, models[spec.proposer], scorer, rule=rule, temperature=temperature, steps=steps, eta=eta,
                  identities=identities)
