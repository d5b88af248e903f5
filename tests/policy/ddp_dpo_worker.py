"""Run by test_dpo_resume.py under torchrun (2 processes, gloo): a tiny DPO finetuning."""

import json
import os
import sys

import torch

from deformpam_toys import toy_preference_states
from policy.dpo import DPOConfig, train_dpo

if __name__ == "__main__":
    torch.set_num_threads(1)
    sl_dir, out = sys.argv[1], sys.argv[2]
    pref = toy_preference_states(n_states=6, n_points=300, seed=1)
    cfg = DPOConfig(epochs=2, batch_size=4, lr=1e-3, device="cpu", progress=False, val_fraction=0.0)
    summary = train_dpo(sl_dir, pref, out, cfg)
    with open(os.path.join(out, f"rank{os.environ['RANK']}.json"), "w") as f:
        json.dump({"summary": summary, "world": torch.distributed.is_initialized()}, f)
