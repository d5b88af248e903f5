"""Stage-2 benchmarks as library calls (behind benchmarks/policy_score.py and ``deformpam bench policy``).

``bench_score``: latency of scoring N candidates with the implicit reward (batched, and the naive
per-candidate-per-draw loop), of the whole decision (propose + score + select), and of the paper
code's settings (100 DDIM steps, 100 draws) on the same run. ``draws_tradeoff``: how the reward's
noise and its ranking stability fall with the number of draws M, against latency (how M was chosen).
Medians over interleaved repeats, so a shared machine's load affects every figure alike.
"""

from __future__ import annotations

import copy
import statistics
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from deformpam_toys import sheet_cloud
from hardware.tasks import get_task
from policy.config import ModelConfig
from policy.methods import METHODS, Method
from policy.model import DiffusionPolicy
from policy.rewards import DEFAULT_DRAWS, ImplicitScorer, ranking_auc

PAPER_STEPS = 100
PAPER_DRAWS = 100


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def perturbed_copy(policy: DiffusionPolicy, scale: float = 0.01, seed: int = 1) -> DiffusionPolicy:
    """A copy of ``policy`` with seeded weight noise: a stand-in DPO model where only latency matters
    (its rewards mean nothing; the caller's policy and the global RNG are untouched)."""
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = copy.deepcopy(policy.net)
        for p in net.parameters():
            p.add_(torch.randn_like(p) * scale)
    return DiffusionPolicy(policy.task, policy.model_config, policy.diffusion_config, net=net, device=policy.device)


def default_pair(task: str = "tshirt", n_points: int = 3000, device: str = "auto", seed: int = 0,
                 model: ModelConfig | None = None):
    """An untrained SL model (default size unless ``model``) and a perturbed copy standing in for its DPO
    model (latency only)."""
    t = get_task(task)
    sl = DiffusionPolicy(t, model or ModelConfig.for_task(t, n_points=n_points), device=device, seed=seed)
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed + 1)
        for p in sl.net.parameters():  # the denoiser's zero-initialised output would make every ε equal
            p.add_(torch.randn_like(p) * 0.02)
        dpo_net = copy.deepcopy(sl.net)
        for p in dpo_net.parameters():
            p.add_(torch.randn_like(p) * 0.01)
    sl.refresh_id()
    dpo = DiffusionPolicy(t, sl.model_config, sl.diffusion_config, net=dpo_net, device=sl.device)
    return sl, dpo


def bench_score(sl: DiffusionPolicy | None = None, dpo: DiffusionPolicy | None = None, *, task: str = "tshirt",
                n: int = 8, draws: int = DEFAULT_DRAWS, n_points: int = 3000, steps: int | None = None,
                repeats: int = 15, warmup: int = 2, unbatched_repeats: int = 3, paper: bool = True,
                device: str = "auto", seed: int = 0, model: ModelConfig | None = None,
                extra: Mapping[str, Method] | None = None) -> dict[str, Any]:
    """Median ms of ``score`` (N candidates × M draws batched), ``score_unbatched`` (one forward per
    candidate, draw and model), ``decision`` (the ``deformpam`` method's propose + score + argmax, reusing
    the proposal's encoding), ``decision_shared_encoder`` (the same with a DPO model whose encoder was
    kept frozen), and with ``paper`` the paper code's settings (100 DDIM steps, 100 draws). Without models,
    an untrained pair (``default_pair``: default size unless ``model``); an SL model alone gets a perturbed
    copy as its DPO model. ``extra``: other methods (name -> ``Method``, e.g. the heatmap head's) whose
    propose + score + argmax is timed in the same repeats, interleaved (``extra_decision_ms``)."""
    extra = dict(extra or {})
    if sl is None:
        sl, dpo = default_pair(task, n_points, device, seed, model)
    elif dpo is None:
        dpo = perturbed_copy(sl, seed=seed + 1)
    scorer = ImplicitScorer(dpo, sl, draws=draws, check_reference=False)
    method = Method(METHODS["deformpam"], sl, scorer, steps=steps)
    cloud = sheet_cloud(seed=seed)
    paper_scorer = ImplicitScorer(dpo, sl, draws=PAPER_DRAWS, check_reference=False)
    paper_method = Method(METHODS["deformpam"], sl, paper_scorer, steps=PAPER_STEPS)
    # A DPO model finetuned with train_encoder=False: its encoder is the SL one, so one encoder pass serves all.
    shared = copy.deepcopy(dpo)
    shared.net.encoder.load_state_dict(sl.net.encoder.state_dict())
    shared.refresh_id()
    shared_method = Method(METHODS["deformpam"], sl, ImplicitScorer(shared, sl, draws=draws, check_reference=False),
                           steps=steps)
    rows: dict[str, list[float]] = {k: [] for k in ("propose", "score", "decision", "decision_shared", "paper_propose",
                                                    "paper_score", "paper_decision")}
    rows.update({f"extra:{name}": [] for name in extra})

    def timed(fn, *args, **kw) -> float:
        _sync(sl.device)
        t0 = time.perf_counter()
        fn(*args, **kw)
        _sync(sl.device)
        return (time.perf_counter() - t0) * 1e3

    for r in range(warmup + repeats):
        cands = sl.propose(cloud, n, seed=r, steps=steps)
        got = {
            "propose": timed(sl.propose, cloud, n, seed=r, steps=steps),
            "score": timed(scorer.score, cloud, cands, seed=r),
            "decision": timed(method.propose_and_select, cloud, n, seed=r),
            "decision_shared": timed(shared_method.propose_and_select, cloud, n, seed=r),
        }
        if paper:
            got["paper_propose"] = timed(sl.propose, cloud, n, seed=r, steps=PAPER_STEPS)
            got["paper_score"] = timed(paper_scorer.score, cloud, cands, seed=r)
            got["paper_decision"] = timed(paper_method.propose_and_select, cloud, n, seed=r)
        for name, m in extra.items():
            got[f"extra:{name}"] = timed(m.propose_and_select, cloud, n, seed=r)
        if r >= warmup:
            for k, v in got.items():
                rows[k].append(v)
    cands = sl.propose(cloud, n, seed=0, steps=steps)
    unb = [timed(scorer.score_unbatched, cloud, cands, seed=r) for r in range(unbatched_repeats)]
    med = {k: statistics.median(v) for k, v in rows.items() if v}
    out = {
        "score_ms": med["score"],
        "score_unbatched_ms": statistics.median(unb) if unb else None,
        "score_speedup": (statistics.median(unb) / med["score"]) if unb else None,
        "decision_ms": med["decision"],
        "decision_shared_encoder_ms": med["decision_shared"],
        "propose_ms": med["propose"],
        "n": n,
        "draws": draws,
        "ddim_steps": steps or sl.diffusion_config.inference_steps,
        "n_points": sl.model_config.n_points,
        "repeats": repeats,
        "unbatched_repeats": unbatched_repeats,
        "device": str(sl.device),
        "threads": torch.get_num_threads(),
        "n_params": sum(p.numel() for p in sl.net.parameters()),
        "extra_decision_ms": {name: med[f"extra:{name}"] for name in extra},
    }
    if paper:
        out.update({"paper_propose_ms": med["paper_propose"], "paper_score_ms": med["paper_score"],
                    "paper_decision_ms": med["paper_decision"], "paper_ddim_steps": PAPER_STEPS,
                    "paper_draws": PAPER_DRAWS})
    return out


def draws_tradeoff(dpo: DiffusionPolicy, sl: DiffusionPolicy, states, draws_list=(1, 2, 4, 8, 16, 32, 64, 100),
                   seeds: int = 8, reference_draws: int = 512, repeats: int = 5,
                   common_noise: bool = True) -> list[dict[str, Any]]:
    """Per M: median score latency (N = the states' candidate count), the reward's seed-to-seed noise
    relative to the spread between candidates, how often the argmax agrees with a ``reference_draws``
    estimate, and (for states with ``preferred``) the ranking AUC. ``common_noise`` applies to the
    scorers measured (the reference estimate always shares its draws)."""
    ref_scorer = ImplicitScorer(dpo, sl, draws=reference_draws, check_reference=False)
    refs = [ref_scorer.score(s.points, s.candidates, seed=10_000) for s in states]
    rows = []
    for m in draws_list:
        sc = ImplicitScorer(dpo, sl, draws=m, check_reference=False, common_noise=common_noise)
        noise, top1, aucs = [], [], []
        for s, ref in zip(states, refs, strict=True):
            runs = np.stack([sc.score(s.points, s.candidates, seed=k) for k in range(seeds)])
            spread = float(np.std(ref)) or 1e-12
            noise.append(float(np.mean(np.std(runs, axis=0))) / spread)
            top1 += [float(int(np.argmax(r)) == int(np.argmax(ref))) for r in runs]
            if getattr(s, "preferred", None) is not None:
                aucs += [ranking_auc(r, s.preferred) for r in runs]
        times = []
        s0 = states[0]
        for k in range(repeats + 1):
            t0 = time.perf_counter()
            sc.score(s0.points, s0.candidates, seed=k)
            if k:
                times.append((time.perf_counter() - t0) * 1e3)
        rows.append({"draws": m, "score_ms": statistics.median(times), "noise_to_spread": float(np.mean(noise)),
                     "top1_agreement": float(np.mean(top1)), "auc": float(np.nanmean(aucs)) if aucs else None})
    return rows
