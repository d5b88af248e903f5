"""DDIM step count vs speed and sample quality, on the toy task with known modes (prints JSON).

Trains a default-size policy on toy strips (or loads --checkpoint), then samples held-out
strips at each step count. This is how the default ``DiffusionConfig.inference_steps`` was chosen.

    .venv/bin/python benchmarks/policy_ddim_steps.py --out runs/bench/ddim --epochs 400
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from deformpam_toys import toy_states
from policy.bench import ddim_quality
from policy.config import ModelConfig
from policy.model import DiffusionPolicy
from policy.train_sl import TrainConfig, train


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", default="runs/bench/ddim", help="checkpoint folder (trained here unless --checkpoint)")
    p.add_argument("--checkpoint", help="evaluate this checkpoint instead of training")
    p.add_argument("--states", type=int, default=40)
    p.add_argument("--epochs", type=int, default=400)
    p.add_argument("--batch", type=int, default=20)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--eval-states", type=int, default=20)
    p.add_argument("--steps", type=int, nargs="+", default=[2, 5, 10, 20, 50, 100])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--progress", action="store_true")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    summary = None
    if a.checkpoint is None:
        states = toy_states("rope", a.states, n_trials=a.states, seed=0)
        cfg = TrainConfig(epochs=a.epochs, batch_size=a.batch, lr=a.lr, model=ModelConfig(),
                          val_fraction=0.1, save_every=50, progress=a.progress, device="cpu")
        t0 = time.perf_counter()
        summary = train(states, "rope", a.out, cfg)
        summary["wall_s"] = time.perf_counter() - t0
    policy = DiffusionPolicy.load(a.checkpoint or a.out, device="cpu")
    held_out = toy_states("rope", a.eval_states, seed=12345)
    rows = ddim_quality(policy, held_out, steps_list=a.steps)
    print(json.dumps({"training": summary and {k: summary[k] for k in ("epochs", "steps", "final_train_loss",
                      "final_val_loss", "train_wall_s")}, "ddim": rows}, indent=1))


if __name__ == "__main__":
    main()
