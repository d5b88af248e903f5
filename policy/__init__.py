"""The learned parts: stage-1 diffusion policy over primitive parameters (see docs/ARCHITECTURE.md and docs/decisions/0031-0047).

Public API (imported lazily, so ``import policy`` does not pull in torch and diffusers):

- ``DiffusionPolicy``: ``propose(cloud, n, seed) -> Candidates``, ``encode``/``sample``, ``save``/``load``.
- ``Candidates``: n candidate actions (n, 2, 3) in the world frame, with model identity and seed.
- ``ModelConfig``, ``DiffusionConfig``, ``TrainConfig``, ``AugmentConfig``: JSON-serialisable settings.
- ``SLState`` (Protocol) / ``SLSample``: one stage-1 training state (points, actions with a0 first, trial).
- ``policy.train_sl.train(states, task, out_dir, config) -> summary``: stage-1 training (resumable,
  DDP under torchrun); ``TrainConfig`` is re-exported here.
- ``load_policy``, ``CheckpointError``: checkpoints (safetensors + JSON, never unpickled).
- ``bench_propose``, ``bench_train``, ``bench_policy``: benchmark figures as dicts.

Stage 2 (docs/decisions/0048-0056):

- ``PreferenceState`` (Protocol) / ``PreferenceSample``, ``preference_pairs``, ``Pair``, ``PairConfig``,
  ``PreferenceError``, ``A0``: ranking annotation -> ordered (winner, loser) pairs, most distant first.
- ``train_dpo(sl_checkpoint_or_policy, pref_states, out_dir, DPOConfig) -> summary``, ``evaluate_dpo``.
- ``Scorer`` (Protocol): ``ImplicitScorer`` (DPO vs SL), ``ExplicitScorer``, ``NullScorer``, ``RandomScorer``;
  ``train_reward(sl, pref_states, out_dir, RewardConfig) -> summary``, ``ExplicitRewardModel``.
- ``select(candidates, rewards, rule, check=...) -> SelectionResult`` (argmax / softmax / random / first,
  trying the next candidate when the safety check refuses one).
- ``METHODS``, ``MethodSpec``, ``build_method(name, checkpoints) -> Method`` with
  ``propose_and_select(cloud, n, seed, check) -> Decision``; ``bench_score``.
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
    "A0": "policy.pairs",
    "Pair": "policy.pairs",
    "PairConfig": "policy.pairs",
    "PreferenceError": "policy.pairs",
    "PreferenceSample": "policy.pairs",
    "PreferenceState": "policy.pairs",
    "preference_pairs": "policy.pairs",
    "DPOConfig": "policy.dpo",
    "train_dpo": "policy.dpo",
    "evaluate_dpo": "policy.dpo",
    "Scorer": "policy.rewards",
    "ImplicitScorer": "policy.rewards",
    "NullScorer": "policy.rewards",
    "RandomScorer": "policy.rewards",
    "ranking_auc": "policy.rewards",
    "ExplicitRewardModel": "policy.explicit",
    "ExplicitScorer": "policy.explicit",
    "RewardConfig": "policy.explicit",
    "train_reward": "policy.explicit",
    "Attempt": "policy.selection",
    "SelectionResult": "policy.selection",
    "select": "policy.selection",
    "METHODS": "policy.methods",
    "Decision": "policy.methods",
    "Method": "policy.methods",
    "MethodSpec": "policy.methods",
    "build_method": "policy.methods",
    "bench_score": "policy.bench_score",
}

__all__ = [
    "AugmentConfig", "Candidates", "CheckpointError", "DiffusionConfig", "DiffusionPolicy", "EncodedState",
    "ModelConfig", "Normalizer", "SLSample", "SLState", "TrainConfig", "bench_policy", "bench_propose",
    "bench_train", "load_policy",
    # stage 2
    "A0", "METHODS", "Attempt", "DPOConfig", "Decision", "ExplicitRewardModel", "ExplicitScorer", "ImplicitScorer",
    "Method", "MethodSpec", "NullScorer", "Pair", "PairConfig", "PreferenceError", "PreferenceSample",
    "PreferenceState", "RandomScorer", "RewardConfig", "Scorer", "SelectionResult", "bench_score", "build_method",
    "evaluate_dpo", "preference_pairs", "ranking_auc", "select", "train_dpo", "train_reward",
]


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'policy' has no attribute {name!r}")


if TYPE_CHECKING:
    from policy.bench import bench_policy, bench_propose, bench_train
    from policy.bench_score import bench_score
    from policy.checkpoint import CheckpointError, load_policy
    from policy.config import DiffusionConfig, ModelConfig
    from policy.data import AugmentConfig, SLSample, SLState
    from policy.dpo import DPOConfig, evaluate_dpo, train_dpo
    from policy.explicit import ExplicitRewardModel, ExplicitScorer, RewardConfig, train_reward
    from policy.methods import METHODS, Decision, Method, MethodSpec, build_method
    from policy.model import Candidates, DiffusionPolicy, EncodedState
    from policy.normalize import Normalizer
    from policy.pairs import (
        A0,
        Pair,
        PairConfig,
        PreferenceError,
        PreferenceSample,
        PreferenceState,
        preference_pairs,
    )
    from policy.rewards import ImplicitScorer, NullScorer, RandomScorer, Scorer, ranking_auc
    from policy.selection import Attempt, SelectionResult, select
    from policy.train_sl import TrainConfig
