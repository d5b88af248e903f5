"""Median latency of ``propose`` (N candidates in one pass) vs N single-candidate passes, plus training
throughput with parallel auxiliary actions vs a loop over them. Prints JSON (keys as in docs/BENCHMARKS.md).

    .venv/bin/python benchmarks/policy_propose.py --threads 2
    .venv/bin/python benchmarks/policy_propose.py --threads 1 2   # both, one after the other, keyed "threads_N"
"""

from __future__ import annotations

import argparse
import json

import torch

from policy.bench import bench_propose, bench_train


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="tshirt", help="task whose default model is timed (default tshirt)")
    p.add_argument("--n", type=int, default=8, help="candidates per proposal (default 8)")
    p.add_argument("--points", type=int, default=3000, help="points per input cloud (default 3000)")
    p.add_argument("--steps", type=int, default=None, help="DDIM steps (default: the model's default)")
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--train-repeats", type=int, default=5)
    p.add_argument("--threads", type=int, nargs="+", default=None,
                   help="torch threads (default: torch's choice); several values run one after the other")
    p.add_argument("--device", default="auto")
    p.add_argument("--no-train", action="store_true", help="skip the training-throughput figures")
    a = p.parse_args()
    def run() -> dict:
        out = bench_propose(task=a.task, n=a.n, n_points=a.points, steps=a.steps, repeats=a.repeats, device=a.device)
        if not a.no_train:
            out.update(bench_train(repeats=a.train_repeats, device=a.device))
        return out

    if not a.threads:
        print(json.dumps(run(), indent=1))
        return
    results = {}
    for n in a.threads:
        torch.set_num_threads(n)
        results[f"threads_{n}"] = run()
    print(json.dumps(results if len(results) > 1 else results[f"threads_{a.threads[0]}"], indent=1))


if __name__ == "__main__":
    main()
