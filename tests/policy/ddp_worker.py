"""Run by test_ddp.py under torchrun (2 processes, gloo): a tiny stage-1 training."""

import json
import os
import sys

import torch

from deformpam_toys import toy_states
from policy.config import ModelConfig
from policy.train_sl import TrainConfig, train

if __name__ == "__main__":
    torch.set_num_threads(1)
    out = sys.argv[1]
    states = toy_states("rope", 8, n_trials=4, n_points=300, seed=0)
    cfg = TrainConfig(epochs=2, batch_size=4, lr=1e-3, model=ModelConfig.tiny(), device="cpu", progress=False,
                      val_fraction=0.25)
    summary = train(states, "rope", out, cfg)
    rank = os.environ["RANK"]
    with open(os.path.join(out, f"rank{rank}.json"), "w") as f:
        json.dump({"summary": summary, "world": torch.distributed.is_initialized()}, f)
