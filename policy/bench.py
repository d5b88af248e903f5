"""Policy benchmarks as library calls (behind ``deformpam bench policy`` and benchmarks/policy_*.py).

Figures are medians over repeats, and each ratio compares two paths measured side by
side, interleaved in the same process, so the load of a shared machine affects both.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np
import torch

from deformpam_toys import assign_modes, sheet_cloud, toy_states
from hardware.tasks import get_task
from policy.config import ModelConfig
from policy.data import AugmentConfig, collate, prepare_states
from policy.model import DiffusionPolicy, resolve_device
from policy.train_sl import _generator, noise_and_timesteps, sl_loss


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_propose(policy: DiffusionPolicy | None = None, *, task: str = "tshirt", n: int = 8, n_points: int = 3000,
                  steps: int | None = None, repeats: int = 15, warmup: int = 2, device: str = "auto",
                  seed: int = 0, model: ModelConfig | None = None) -> dict[str, Any]:
    """Median ms of ``propose(cloud, n)`` in one pass, and of the same n candidates as n single-candidate
    calls (each re-encodes the cloud, as a naive loop would); interleaved repeats. Without ``policy``, an
    untrained model of ``task`` (``model``, default its default size)."""
    if policy is None:
        t = get_task(task)
        policy = DiffusionPolicy(t, model or ModelConfig.for_task(t, n_points=n_points), device=device, seed=seed)
    cloud = sheet_cloud(seed=seed)
    one, seq = [], []
    for r in range(warmup + repeats):
        _sync(policy.device)
        t0 = time.perf_counter()
        policy.propose(cloud, n, seed=r, steps=steps)
        _sync(policy.device)
        t1 = time.perf_counter()
        for i in range(n):
            policy.propose(cloud, 1, seed=r * n + i, steps=steps)
        _sync(policy.device)
        t2 = time.perf_counter()
        if r >= warmup:
            one.append((t1 - t0) * 1e3)
            seq.append((t2 - t1) * 1e3)
    pm, sm = statistics.median(one), statistics.median(seq)
    return {
        "propose_ms": pm,
        "propose_sequential_ms": sm,
        "propose_speedup": sm / pm,
        "n": n,
        "n_points": policy.model_config.n_points,
        "ddim_steps": steps or policy.diffusion_config.inference_steps,
        "repeats": repeats,
        "device": str(policy.device),
        "threads": torch.get_num_threads(),
        "n_params": sum(p.numel() for p in policy.net.parameters()),
    }


def bench_train(*, task: str = "rope", batch_states: int = 30, k_aux: int = 9, model: ModelConfig | None = None,
                repeats: int = 5, warmup: int = 1, device: str = "auto", seed: int = 0) -> dict[str, Any]:
    """States per second of one optimiser step (forward, backward, AdamW) with all K + 1 actions of each
    state in one pass over a shared encoder, against a loop over the actions; interleaved repeats."""
    t = get_task(task)
    dev = resolve_device(device)
    mcfg = model or ModelConfig.for_task(t)
    policy = DiffusionPolicy(t, mcfg, device=dev, seed=seed)
    net = policy.net.train()
    prepared = prepare_states(toy_states(t, batch_states, k_aux=k_aux, n_points=4000, seed=seed), policy.normalizer)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4, foreach=True)
    rng = np.random.default_rng(seed)

    def step(parallel: bool) -> float:
        batch = collate(prepared, mcfg.n_points, rng, AugmentConfig.for_task(t, mcfg.canonical_yaw), policy.normalizer.xy_scale,
                        t.primitive.ordered)
        noise, tt = noise_and_timesteps(batch.actions.shape, policy.diffusion_config.train_steps, _generator(seed))
        _sync(dev)
        t0 = time.perf_counter()
        batch = batch.to(dev)
        loss = sl_loss(net, policy.diffusion, batch, noise.to(dev), tt.to(dev), parallel=parallel)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        _sync(dev)
        return time.perf_counter() - t0

    par, loop = [], []
    for r in range(warmup + repeats):
        a, b = step(True), step(False)
        if r >= warmup:
            par.append(a)
            loop.append(b)
    ps, ls = batch_states / statistics.median(par), batch_states / statistics.median(loop)
    return {
        "train_states_per_s_parallel": ps,
        "train_states_per_s_loop": ls,
        "train_parallel_speedup": ps / ls,
        "train_step_s_parallel": statistics.median(par),
        "batch_states": batch_states,
        "actions_per_state": k_aux + 1,
        "device": str(dev),
        "threads": torch.get_num_threads(),
    }


def bench_policy(**kw) -> dict[str, Any]:
    """All policy figures in one dict (propose latency and training throughput)."""
    out = bench_propose(**{k: v for k, v in kw.items() if k in ("task", "n", "n_points", "steps", "repeats", "device")})
    out.update(bench_train(**{k: v for k, v in kw.items() if k in ("device",)}))
    return out


def ddim_quality(policy: DiffusionPolicy, states, steps_list=(2, 5, 10, 20, 50, 100), n: int = 32,
                 tol: float = 0.03, eta: float = 0.0, repeats: int = 3) -> list[dict[str, Any]]:
    """Speed and quality of DDIM sampling per step count on toy states with known modes.

    precision: share of candidates within ``tol`` (mean point distance, m) of a true mode;
    both_modes: share of states where both modes received a candidate within ``tol``;
    median_err_m: median distance of candidates to their nearest mode.
    """
    rows = []
    for steps in steps_list:
        errs, hits, times = [], [], []
        for i, s in enumerate(states):
            c = policy.propose(s.points, n, seed=1000 + i, steps=steps, eta=eta)
            idx, d = assign_modes(c.points, s.modes)
            errs.append(d)
            hits.append(all(((idx == m) & (d < tol)).any() for m in range(len(s.modes))))
        cloud = states[0].points
        for r in range(repeats):
            t0 = time.perf_counter()
            policy.propose(cloud, 8, seed=r, steps=steps, eta=eta)
            times.append((time.perf_counter() - t0) * 1e3)
        e = np.concatenate(errs)
        rows.append({"steps": steps, "eta": eta, "propose8_ms": statistics.median(times),
                     "precision": float((e < tol).mean()), "both_modes": float(np.mean(hits)),
                     "median_err_m": float(np.median(e))})
    return rows

