"""Stage-1 training throughput: all K + 1 actions of a state in one pass vs a loop over them (JSON).

    .venv/bin/python benchmarks/policy_train.py --threads 2
"""

from __future__ import annotations

import argparse
import json

import torch

from policy.bench import bench_train


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=30, help="states per step (default 30)")
    p.add_argument("--k", type=int, default=9, help="auxiliary actions per state (default 9)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--device", default="auto")
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    print(json.dumps(bench_train(batch_states=a.batch, k_aux=a.k, repeats=a.repeats, device=a.device), indent=1))


if __name__ == "__main__":
    main()
