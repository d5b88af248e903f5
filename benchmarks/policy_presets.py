"""Training throughput and proposal latency of the network presets, side by side in one run.

    .venv/bin/python benchmarks/policy_presets.py [--task rope] [--rounds 3]

Why: the end-to-end experiment (``deformpam bench pipeline``) trains the paper's data sizes on a
2-core CPU with ``ModelConfig.small()``; this measures what that preset buys against the default
network. Rounds alternate the presets so the machine's load falls on both alike; medians are printed.
"""

from __future__ import annotations

import argparse
import json
import statistics

from hardware.tasks import get_task
from policy.bench import bench_propose, bench_train
from policy.config import ModelConfig
from policy.model import DiffusionPolicy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="rope")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    task = get_task(args.task)
    centre = ModelConfig.for_task(task).condition_on_centre
    presets = {"default": ModelConfig.for_task(task), "small": ModelConfig.small(condition_on_centre=centre)}
    train: dict[str, list[float]] = {k: [] for k in presets}
    propose: dict[str, list[float]] = {k: [] for k in presets}
    for _ in range(args.rounds):
        for name, cfg in presets.items():
            train[name].append(bench_train(task=task.name, model=cfg, repeats=2)["train_states_per_s_parallel"])
            pol = DiffusionPolicy(task, cfg, seed=0)
            propose[name].append(bench_propose(pol, repeats=5)["propose_ms"])
    out = {name: {"train_states_per_s": statistics.median(train[name]), "propose_ms": statistics.median(propose[name]),
                  "n_params": sum(p.numel() for p in DiffusionPolicy(task, cfg, seed=0).net.parameters()),
                  "n_points": cfg.n_points} for name, cfg in presets.items()}
    out["small_vs_default_train"] = out["small"]["train_states_per_s"] / out["default"]["train_states_per_s"]
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
