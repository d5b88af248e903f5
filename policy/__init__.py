"""The learned parts: stage-1 diffusion policy over primitive parameters (see docs/ARCHITECTURE.md, "Policy").

Public API (imported lazily, so ``import policy`` does not pull in torch and diffusers):

- ``DiffusionPolicy``: ``propose(cloud, n, seed) -> Candidates``, ``encode``/``sample``, ``save``/``load``.
- ``Candidates``: n candidate actions (n, 2, 3) in the world frame, with model identity and seed.
- ``ModelConfig``, ``DiffusionConfig``, ``TrainConfig``, ``AugmentConfig``: JSON-serialisable settings.
- ``SLState`` (Protocol) / ``SLSample``: one stage-1 training state (points, actions with a0 first, trial).
- ``policy.train_sl.train(states, task, out_dir, config) -> summary``: stage-1 training (resumable,
  DDP under torchrun); ``TrainConfig`` is re-exported here.
- ``load_policy``, ``CheckpointError``: checkpoints (safetensors + JSON, never unpickled).
- ``bench_propose``, ``bench_train``, ``bench_policy``: benchmark figures as dicts.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

_EXPORTS = {
    "DiffusionPolicy": "policy.model",
    "Candidates": "policy.model",
    "EncodedState": "policy.model",
    "ModelConfig": "policy.config",
    "DiffusionConfig": "policy.config",
    "TrainConfig": "policy.train_sl",
    "AugmentConfig": "policy.data",
    "SLState": "policy.data",
    "SLSample": "policy.data",
    "Normalizer": "policy.normalize",
    "load_policy": "policy.checkpoint",
    "CheckpointError": "policy.checkpoint",
    "bench_propose": "policy.bench",
    "bench_train": "policy.bench",
    "bench_policy": "policy.bench",
}

__all__ = [
    "AugmentConfig", "Candidates", "CheckpointError", "DiffusionConfig", "DiffusionPolicy", "EncodedState",
    "ModelConfig", "Normalizer", "SLSample", "SLState", "TrainConfig", "bench_policy", "bench_propose",
    "bench_train", "load_policy",
]


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'policy' has no attribute {name!r}")


if TYPE_CHECKING:
    from policy.bench import bench_policy, bench_propose, bench_train
    from policy.checkpoint import CheckpointError, load_policy
    from policy.config import DiffusionConfig, ModelConfig
    from policy.data import AugmentConfig, SLSample, SLState
    from policy.model import Candidates, DiffusionPolicy, EncodedState
    from policy.normalize import Normalizer
    from policy.train_sl import TrainConfig
