"""Policy checkpoints: ``policy.json`` (what the weights are) + ``model.safetensors`` (the weights).

The public names for saving and loading a ``DiffusionPolicy``. The folder format itself (reading,
checking, writing; shared with the reward head) is ``policy.checkpoint_io``; ``DiffusionPolicy.save``
and ``DiffusionPolicy.load`` build on it, and this module builds on both, so nothing imports back.

Loading never unpickles: JSON and safetensors only. Before any tensor is used the JSON is checked
against what the caller expects (task, normalisation, model shape) and the weights file against its
recorded size and sha256, so a checkpoint for another task or shape, or a truncated file, is refused
with a message that names the field or file.
"""

from __future__ import annotations

import torch

from hardware.tasks import TaskSpec
from policy.checkpoint_io import (
    FORMAT,
    FORMAT_VERSION,
    META_FILE,
    READABLE_VERSIONS,
    WEIGHTS_FILE,
    CheckpointError,
    check_compatible,
    code_version,
    compare,
    digest,
    folder_file,
    load_state_checked,
    read_meta,
    read_weights,
)
from policy.config import ModelConfig
from policy.model import DiffusionPolicy, describe

__all__ = [
    "FORMAT", "FORMAT_VERSION", "META_FILE", "READABLE_VERSIONS", "WEIGHTS_FILE", "CheckpointError",
    "check_compatible", "code_version", "compare", "describe", "digest", "folder_file", "load_policy",
    "load_state_checked", "read_meta", "read_weights", "save_policy",
]


def save_policy(policy: DiffusionPolicy, directory, training: dict | None = None) -> str:
    """Write the checkpoint; returns the model_id (sha256 prefix of the weights file)."""
    return policy.save(directory, training=training)


def load_policy(directory, task: TaskSpec | str | None = None, *, model: ModelConfig | None = None,
                device: str | torch.device | None = "auto") -> DiffusionPolicy:
    """Load a stage-1 checkpoint folder: the paper's diffusion policy, or a heatmap head
    (``policy.heatmap``; it proposes through the same calls). ``task``/``model``, when given, must match."""
    from policy.heatmap import HeatmapPolicy, is_heatmap_checkpoint

    if is_heatmap_checkpoint(directory):
        return HeatmapPolicy.load(directory, task=task, device=device)  # type: ignore[return-value]
    return DiffusionPolicy.load(directory, task=task, model=model, device=device)
