"""The multi-GPU path (torchrun + DistributedDataParallel), exercised on CPU with gloo and two processes."""

import json
import os
import subprocess
import sys
from pathlib import Path

from policy.checkpoint import load_policy
from tests.waiting import deadline

WORKER = Path(__file__).with_name("ddp_worker.py")
ROOT = Path(__file__).resolve().parents[2]


def test_two_process_gloo_training(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node=2", "--standalone",
           str(WORKER), str(tmp_path)]
    proc = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=deadline(480))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r0 = json.loads((tmp_path / "rank0.json").read_text())["summary"]
    r1 = json.loads((tmp_path / "rank1.json").read_text())["summary"]
    assert r0["world_size"] == r1["world_size"] == 2
    # Gradients were all-reduced: both replicas end with the same weights.
    assert r0["net_digest"] == r1["net_digest"]
    assert r0["steps"] == r1["steps"] == 4  # 6 training states, global batch 4: 2 steps per epoch
    assert r0["states_val"] == 2 and r0["final_val_loss"] is not None
    pol = load_policy(tmp_path, task="rope", device="cpu")
    assert pol.checkpoint_meta["training"]["world_size"] == 2
    assert (tmp_path / "loss.png").stat().st_size > 1000
