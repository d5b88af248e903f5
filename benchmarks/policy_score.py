"""Stage-2 figures (prints JSON; keys as in docs/BENCHMARKS.md, "Policy, stage 2").

    latency   score_ms (N = 8, default M), score_unbatched_ms, decision_ms (propose + score + argmax),
              and the paper code's settings (100 DDIM steps, 100 draws), default-size T-shirt models:
              .venv/bin/python benchmarks/policy_score.py latency --threads 1
    draws     trains toy SL + DPO models (knob strips; --size default|tiny), then the reward's noise,
              argmax stability and AUC against the number of draws M (how DEFAULT_DRAWS was chosen):
              .venv/bin/python benchmarks/policy_score.py draws --out runs/bench/stage2
    dpo-sweep DPO with each --lr x --beta from the same SL model: held-out reward AUC, DPO validation
              loss/accuracy and forgetting (SL ε-MSE of the DPO model vs the SL model's own):
              .venv/bin/python benchmarks/policy_score.py dpo-sweep --out runs/bench/stage2 --lr 1e-5 1e-4
    evaluate  the same held-out figures for existing DPO checkpoints of the toy SL model in --out
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from deformpam_toys import assign_modes, toy_preference_states, toy_sl_states
from policy.bench_score import bench_score, draws_tradeoff
from policy.checkpoint import load_policy
from policy.config import ModelConfig
from policy.data import collate, prepare_states
from policy.dpo import DPOConfig, evaluate_dpo, train_dpo
from policy.pairs import preference_pairs
from policy.rewards import DEFAULT_DRAWS, ImplicitScorer, ranking_auc
from policy.train_sl import TrainConfig, _generator, noise_and_timesteps, sl_loss, train


def model_cfg(size: str) -> ModelConfig:
    return ModelConfig.tiny() if size == "tiny" else ModelConfig()


def toy_data(a, sl=None):
    """SL states, preference states (candidates near the modes, or the SL model's own with ``sl``), held-out."""
    pts = 400 if a.size == "tiny" else 1500
    return (toy_sl_states(n_states=a.sl_states, n_points=pts, seed=0),
            toy_preference_states(n_states=a.pref_states, n_points=pts, seed=1, policy=sl),
            toy_preference_states(n_states=a.eval_states, n_points=pts, seed=2, split="validation"))


def ensure_sl(a, sl_states) -> tuple[Path, dict | None]:
    out = Path(a.out) / f"sl-{a.size}"
    if (out / "policy.json").exists():
        return out, None
    cfg = TrainConfig(epochs=a.sl_epochs, batch_size=12, lr=1e-3 if a.size != "tiny" else 3e-3, model=model_cfg(a.size),
                      val_fraction=0.0, save_every=10_000, progress=a.progress, device="cpu", resume=False)
    t0 = time.perf_counter()
    s = train(sl_states, "rope", out, cfg)
    return out, {"epochs": s["epochs"], "steps": s["steps"], "final_train_loss": s["final_train_loss"],
                 "wall_s": time.perf_counter() - t0}


def sl_mse(policy, states, seed: int = 0) -> float:
    """ε-MSE on stage-1 labels with fixed noise (the same for every model compared): forgetting proxy."""
    prep = prepare_states(states, policy.normalizer)
    batch = collate(prep, policy.model_config.n_points, np.random.default_rng(seed), None, policy.normalizer.xy_scale, True)
    noise, t = noise_and_timesteps(batch.actions.shape, policy.diffusion_config.train_steps, _generator(seed, 5))
    with torch.no_grad():
        return float(sl_loss(policy.net.eval(), policy.diffusion, batch, noise, t))


def good(points, modes, tolerance: float = 0.04):
    """Candidates the toy judge would rank: the knob end, within ``tolerance`` of its mode."""
    idx, dist = assign_modes(points, modes)
    return (idx == 0) & (dist < tolerance)


def held_out(dpo, sl, held, sl_states, base_mse: float, seeds: int = 4) -> dict:
    """Held-out figures of one DPO model: reward AUC (mean over states and seeds, default M), how often RAS
    picks a good candidate (knob end, within 4 cm) among the SL model's 8 proposals (vs the SL model's
    first sample, and for the DPO model's own proposals), DPO loss/accuracy, and forgetting (SL ε-MSE relative to the SL model's)."""
    sc = ImplicitScorer(dpo, sl, draws=DEFAULT_DRAWS)
    aucs = [ranking_auc(sc.score(s.points, s.candidates, seed=k), s.preferred) for s in held for k in range(seeds)]
    ras, first, dpo_first, dpo_ras = [], [], [], []
    for i, s in enumerate(held):
        for k in range(seeds):
            c = sl.propose(s.points, 8, seed=100 * i + k)
            modes = good(c.points, s.modes)
            ras.append(modes[int(np.argmax(sc.score(s.points, c)))])
            first.append(modes[0])
            cd = dpo.propose(s.points, 8, seed=100 * i + k)
            dm = good(cd.points, s.modes)
            dpo_first.append(dm[0])
            dpo_ras.append(dm[int(np.argmax(sc.score(s.points, cd)))])
    ev = evaluate_dpo(dpo, sl, held)
    return {"held_auc": float(np.mean(aucs)), "good_pick_deformpam": float(np.mean(ras)),
            "good_pick_sl_first": float(np.mean(first)), "good_pick_dpo_first": float(np.mean(dpo_first)),
            "good_pick_dpo_ras": float(np.mean(dpo_ras)), "held_dpo_loss": ev["loss"], "held_implicit_acc": ev["acc"],
            "sl_mse_ratio": sl_mse(dpo, sl_states) / base_mse}


def run_dpo(a, sl_dir, pref, lr, beta, tag):
    out = Path(a.out) / f"dpo-{a.size}{'-onpolicy' if a.on_policy else ''}-{tag}"
    cfg = DPOConfig(epochs=a.dpo_epochs, lr=lr, beta=beta, batch_size=8, progress=a.progress, device="cpu",
                    val_fraction=0.0)
    t0 = time.perf_counter()
    s = train_dpo(sl_dir, pref, out, cfg)
    return out, {"lr": lr, "beta": beta, "steps": s["steps"], "wall_s": time.perf_counter() - t0,
                 "first_loss": s["first_step_loss"], "final_train_loss": s["final_train_loss"],
                 "final_train_acc": s["final_train_acc"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", nargs="?", default="latency", choices=["latency", "draws", "dpo-sweep", "evaluate"])
    p.add_argument("--checkpoints", nargs="*", default=[],
                   help="evaluate: DPO checkpoint folders; draws: use the first instead of training one")
    p.add_argument("--independent-noise", action="store_true", help="draws: independent draws per candidate")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--task", default="tshirt", help="latency: task whose default model is timed")
    p.add_argument("--n", type=int, default=8)
    p.add_argument("--draws", type=int, default=DEFAULT_DRAWS)
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--no-paper", action="store_true", help="latency: skip the paper-settings figures")
    p.add_argument("--out", default="runs/bench/stage2")
    p.add_argument("--size", default="default", choices=["default", "tiny"])
    p.add_argument("--sl-states", type=int, default=24)
    p.add_argument("--pref-states", type=int, default=32)
    p.add_argument("--eval-states", type=int, default=16)
    p.add_argument("--sl-epochs", type=int, default=150)
    p.add_argument("--dpo-epochs", type=int, default=40)
    p.add_argument("--lr", type=float, nargs="+", default=[1e-4])
    p.add_argument("--beta", type=float, nargs="+", default=[1.0])
    p.add_argument("--draws-list", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32, 64, 100])
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--on-policy", action="store_true",
                   help="preference candidates = the SL model's own proposals, judged by the toy rule (the method)")
    p.add_argument("--progress", action="store_true")
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.mode == "latency":
        print(json.dumps(bench_score(task=a.task, n=a.n, draws=a.draws, repeats=a.repeats, paper=not a.no_paper),
                         indent=1))
        return
    sl_states, pref, held = toy_data(a)
    sl_dir, sl_summary = ensure_sl(a, sl_states)
    sl = load_policy(sl_dir, device="cpu")
    if a.on_policy:
        pref = toy_data(a, sl)[1]
    result = {"size": a.size, "sl": sl_summary, "threads": torch.get_num_threads(), "on_policy": a.on_policy,
              "pref_pairs": sum(len(preference_pairs(s.annotation)) for s in pref)}
    if a.mode == "draws":
        if a.checkpoints:
            dpo_dir, info = a.checkpoints[0], {"checkpoint": a.checkpoints[0]}
        else:
            dpo_dir, info = run_dpo(a, sl_dir, pref, a.lr[0], a.beta[0], f"lr{a.lr[0]:g}-b{a.beta[0]:g}")
        dpo = load_policy(dpo_dir, device="cpu")
        result.update(dpo=info, common_noise=not a.independent_noise,
                      draws=draws_tradeoff(dpo, sl, held, a.draws_list, seeds=a.seeds,
                                           common_noise=not a.independent_noise))
    elif a.mode == "evaluate":
        base = sl_mse(sl, sl_states)
        result.update(sl_mse=base, evaluate=[{"checkpoint": c, **held_out(load_policy(c, device="cpu"), sl, held,
                                                                          sl_states, base)} for c in a.checkpoints])
    else:
        base = sl_mse(sl, sl_states)
        rows = []
        for lr in a.lr:
            for beta in a.beta:
                dpo_dir, info = run_dpo(a, sl_dir, pref, lr, beta, f"lr{lr:g}-b{beta:g}")
                rows.append({**info, **held_out(load_policy(dpo_dir, device="cpu"), sl, held, sl_states, base)})
        result.update(sl_mse=base, sweep=rows)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
