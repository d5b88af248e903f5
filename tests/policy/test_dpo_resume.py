"""DPO training state: an interrupted run resumed from its folder equals the uninterrupted run, another
run's state is refused, and the torchrun (DDP, gloo on CPU) path keeps both replicas equal."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import policy.dpo as dpo_mod
from deformpam_toys import toy_preference_states, toy_sl_states
from policy.checkpoint import CheckpointError, load_policy
from policy.config import ModelConfig
from policy.dpo import DPOConfig, train_dpo
from policy.train_sl import TrainConfig, train
from tests.waiting import deadline

ROOT = Path(__file__).resolve().parents[2]
WORKER = Path(__file__).with_name("ddp_dpo_worker.py")


@pytest.fixture(scope="module")
def sl_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sl")
    train(toy_sl_states(n_states=6, n_points=300, seed=0), "rope", out,
          TrainConfig(epochs=3, batch_size=6, lr=3e-3, model=ModelConfig.tiny(), val_fraction=0.0, progress=False,
                      ema_decay=None, device="cpu"))
    return out


@pytest.fixture(scope="module")
def pref():
    return toy_preference_states(n_states=8, n_points=300, seed=1)


def cfg(**kw) -> DPOConfig:
    # Validation on, augmentation on (the task's), 2 batches per epoch: every draw of the run is exercised.
    base = dict(epochs=4, save_every=2, batch_size=3, lr=1e-3, val_fraction=0.25, progress=False, device="cpu")
    return DPOConfig(**(base | kw))


class Interrupted(Exception):
    pass


def test_interrupted_then_resumed_equals_uninterrupted(sl_dir, pref, tmp_path, monkeypatch):
    full = train_dpo(sl_dir, pref, tmp_path / "full", cfg())
    assert full["resumed_from_epoch"] is None and full["epochs"] == 4

    # Kill the second run in epoch 3, after its weights moved but before that epoch was saved.
    real, calls = dpo_mod._validate, []

    def dying_validate(*a, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise Interrupted
        return real(*a, **kw)

    monkeypatch.setattr(dpo_mod, "_validate", dying_validate)
    with pytest.raises(Interrupted):
        train_dpo(sl_dir, pref, tmp_path / "part", cfg())
    monkeypatch.setattr(dpo_mod, "_validate", real)
    saved = json.loads((tmp_path / "part" / "train_state.json").read_text())
    assert saved["epoch"] == 2 and len(saved["history"]) == 2
    assert load_policy(tmp_path / "part", device="cpu").checkpoint_meta["training"]["epochs"] == 2

    part = train_dpo(sl_dir, pref, tmp_path / "part", cfg())
    assert part["resumed_from_epoch"] == 2 and part["steps"] == full["steps"]
    assert part["net_digest"] == full["net_digest"] and part["model_id"] == full["model_id"]
    assert part["history"] == full["history"]  # losses, accuracies, validation and lr of every epoch
    assert part["first_step_loss"] == full["first_step_loss"]
    # The optimiser state went through the file unchanged: identical moments and step counts at the end.
    a, b = (load_file(tmp_path / d / "train_state.safetensors") for d in ("full", "part"))
    opt_keys = [k for k in a if k.startswith("opt.")]
    assert opt_keys and set(a) == set(b)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert (tmp_path / "part" / "dpo.png").stat().st_size > 1000


def test_resume_refuses_another_run_and_no_resume_starts_over(sl_dir, pref, tmp_path):
    out = tmp_path / "dpo"
    train_dpo(sl_dir, pref, out, cfg(epochs=1))
    with pytest.raises(CheckpointError, match=r"field 'config\.beta'.*the settings it was started with"):
        train_dpo(sl_dir, pref, out, cfg(epochs=2, beta=2.0))
    with pytest.raises(CheckpointError, match=r"field 'data\.(states|pairs)_train'"):
        train_dpo(sl_dir, pref[:5], out, cfg(epochs=2))
    # More epochs is a continuation; resume=False starts from the SL model again.
    assert train_dpo(sl_dir, pref, out, cfg(epochs=2))["resumed_from_epoch"] == 1
    fresh = train_dpo(sl_dir, pref, out, cfg(epochs=2, resume=False))
    assert fresh["resumed_from_epoch"] is None and fresh["steps"] == 2 * 2
    # A stage-1 folder is neither a place to resume from nor to write into.
    with pytest.raises(ValueError, match="is the SL checkpoint itself"):
        train_dpo(sl_dir, pref, sl_dir, cfg(epochs=1))
    other = tmp_path / "sl-copy"
    train(toy_sl_states(n_states=3, n_points=300, seed=0), "rope", other,
          TrainConfig(epochs=1, batch_size=3, model=ModelConfig.tiny(), val_fraction=0.0, progress=False,
                      device="cpu"))
    with pytest.raises(CheckpointError, match="not a DPO one"):
        train_dpo(sl_dir, pref, other, cfg(epochs=1))


def test_two_process_gloo_dpo(sl_dir, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node=2", "--standalone", str(WORKER),
           str(sl_dir), str(tmp_path)]
    proc = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=deadline(480))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r0, r1 = (json.loads((tmp_path / f"rank{r}.json").read_text())["summary"] for r in (0, 1))
    assert r0["world_size"] == r1["world_size"] == 2
    assert r0["net_digest"] == r1["net_digest"]  # gradients were all-reduced: equal replicas
    assert r0["steps"] == r1["steps"] == 2 * 2  # 6 states, global batch 4: 2 steps per epoch
    # Epoch sums were all-reduced: both ranks report the same loss, over every pair of the epoch.
    assert r0["history"] == r1["history"] and r0["pairs_train"] == r1["pairs_train"]
    dpo = load_policy(tmp_path, device="cpu")
    assert dpo.model_id == r0["model_id"] == r1["model_id"]
    assert dpo.checkpoint_meta["training"]["world_size"] == 2
    assert dpo.checkpoint_meta["training"]["reference_model_id"] == load_policy(sl_dir, device="cpu").model_id
