"""Checkpoint folders, read and written in one place: a JSON description + a safetensors weights file.

Every checkpoint kind uses it: the policy (``policy.json`` + ``model.safetensors``, through
``DiffusionPolicy.save/load`` and ``policy.checkpoint``) and the explicit reward head (``reward.json`` +
``reward.safetensors``, ``policy.explicit``). Loading never unpickles: JSON and safetensors only.
Before any tensor is used the JSON is checked against what the caller expects (format and version,
task, normalisation, model shape) and the weights file against its recorded size and sha256, so a
checkpoint for another task or shape, or a truncated file, is refused with a message that names the
field or file. Files are written with ``hardware.files.atomic_write`` (fsynced, renamed, folder fsynced).

This module knows no policy class (``policy.model`` builds on it), so there is no import cycle.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from hardware.errors import DeformpamError
from hardware.files import atomic_write
from hardware.tasks import TaskSpec
from hardware.version import CodeVersion
from hardware.version import code_version as _code_version
from policy.config import ModelConfig, read_config, to_dict
from policy.normalize import Normalizer

#: The policy checkpoint's format (``policy.json``).
FORMAT = "deformpam-policy"
FORMAT_VERSION = 2  # 2: every config field is written (1: fields added later may be absent, LEGACY_VALUES)
READABLE_VERSIONS = (1, 2)
META_FILE = "policy.json"
WEIGHTS_FILE = "model.safetensors"
POLICY_REQUIRED = ("task", "model", "diffusion", "normalization", "weights")

#: Modules of ``policy/`` that do not decide what a checkpoint's weights are or how they were trained:
#: the package's lazy re-exports, benchmarks, the method tables, the selection rule and the
#: shipped-checkpoint finder. They are left out of the checkpoint's code digest, so editing them does not
#: change what new checkpoints record. Every other module is hashed (the network, its configuration, the
#: diffusion process, the input frame, data and augmentation, the SL / DPO / reward-head training, the
#: rewards, this format), a module added later included.
NOT_MODEL_SOURCES = ("__init__.py", "bench*.py", "method_specs.py", "methods.py", "selection.py",
                     "shipped.py")


class CheckpointError(DeformpamError, ValueError):
    """A checkpoint that cannot be used here: missing, corrupt, or made for something else."""


def model_sources() -> list[Path]:
    """The ``policy/*.py`` files a checkpoint's code digest covers (all but ``NOT_MODEL_SOURCES``)."""
    return [f for f in sorted(Path(__file__).parent.glob("*.py"))
            if not any(fnmatch.fnmatch(f.name, pat) for pat in NOT_MODEL_SOURCES)]


def code_version() -> CodeVersion:
    """The identity a checkpoint records (``to_json()``: package version + ``policy_sources_sha256``)."""
    return _code_version(("policy", model_sources()))


def weights_bytes(net: torch.nn.Module) -> bytes:
    """The safetensors serialisation of the weights: what a checkpoint stores and ``model_id`` hashes."""
    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    return st_save(state)


def digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def weights_record(net: torch.nn.Module, blob: bytes, file: str) -> dict[str, Any]:
    """The ``weights`` table of a checkpoint's JSON (file, bytes, sha256, n_params)."""
    return {"file": file, "bytes": len(blob), "sha256": digest(blob), "n_params": sum(p.numel() for p in net.parameters())}


def write_checkpoint(directory, meta: dict[str, Any], blob: bytes, *, meta_file: str = META_FILE) -> None:
    """Write the weights (``meta['weights']['file']``), then the JSON that describes them, each atomically.
    A crash between the two leaves new weights beside the old JSON, which the sha256 check refuses."""
    d = Path(directory)
    atomic_write(d / meta["weights"]["file"], blob)
    atomic_write(d / meta_file, (json.dumps(meta, indent=2) + "\n").encode())


def read_meta(directory, *, meta_file: str = META_FILE, fmt: str = FORMAT,
              versions: tuple[int, ...] = READABLE_VERSIONS, required: tuple[str, ...] = POLICY_REQUIRED,
              kind: str = "policy") -> dict[str, Any]:
    """A checkpoint's JSON, with a clear error when it is missing, truncated, not ours, of a version this
    code does not read, or lacks a required field. ``kind`` names the checkpoint in messages."""
    path = Path(directory) / meta_file
    if not path.is_file():
        raise CheckpointError(f"{path} does not exist: {directory} is not a {kind} checkpoint folder")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path} is corrupt or truncated (not valid JSON: {exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        raise CheckpointError(f"{path} is not a {fmt} file (field 'format' is "
                              f"{meta.get('format') if isinstance(meta, dict) else None!r})")
    if meta.get("format_version") not in versions:
        raise CheckpointError(f"{path}: field 'format_version' is {meta.get('format_version')!r}, this code reads "
                              f"{', '.join(map(str, versions))}")
    for key in required:
        if key not in meta:
            raise CheckpointError(f"{path} lacks the field '{key}'")
    if not isinstance(meta.get("weights"), dict):
        raise CheckpointError(f"{path}: field 'weights' is not a table (file, bytes, sha256)")
    return meta


def folder_file(directory, name: object, field: str, default: str, meta_file: str = META_FILE) -> Path:
    """The file ``name`` (from field ``field``; ``default`` when absent) inside the checkpoint folder.
    Only a plain file name is accepted: a path, '..', or a link that leaves the folder is refused
    before anything is opened, so a checkpoint can never make the loader read another file."""
    name = default if name is None else name
    if (not isinstance(name, str) or name in ("", ".", "..") or "/" in name or "\\" in name or "\0" in name
            or Path(name).name != name):
        raise CheckpointError(f"{Path(directory) / meta_file}: field '{field}' is {name!r}, not a plain file name "
                              f"inside the checkpoint folder (e.g. {default!r}): refused")
    folder = Path(directory).resolve()
    path = Path(directory) / name
    if path.is_symlink() and not path.resolve().is_relative_to(folder):
        raise CheckpointError(f"{path} (field '{field}') links outside the checkpoint folder {folder}: refused")
    return path


def read_weights(directory, meta: dict[str, Any], *, default_file: str = WEIGHTS_FILE,
                 meta_file: str = META_FILE) -> dict[str, torch.Tensor]:
    """The weights as tensors, after size and sha256 checks (safetensors: no code runs on load)."""
    w = meta["weights"]
    path = folder_file(directory, w.get("file"), "weights.file", default_file, meta_file)
    if not path.is_file():
        raise CheckpointError(f"weights file {path} is missing")
    blob = path.read_bytes()
    if len(blob) != w.get("bytes"):
        raise CheckpointError(f"weights file {path} is truncated or corrupt: {len(blob)} bytes, "
                              f"{meta_file} records {w.get('bytes')}")
    if digest(blob) != w.get("sha256"):
        raise CheckpointError(f"weights file {path} is corrupt: its sha256 does not match {meta_file}")
    try:
        return st_load(blob)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"weights file {path} cannot be read as safetensors: {exc}") from None


def compare(expected: dict[str, Any], found: dict[str, Any], prefix: str, where: str) -> None:
    """Raise naming the first field where ``found`` (the checkpoint) differs from ``expected``."""
    for key in sorted(set(expected) | set(found)):
        e, f = expected.get(key, "<absent>"), found.get(key, "<absent>")
        if isinstance(e, dict) and isinstance(f, dict):
            compare(e, f, f"{prefix}.{key}", where)
            continue
        if isinstance(e, float) and isinstance(f, (int, float)) and abs(e - f) <= 1e-12 * max(1.0, abs(e)):
            continue
        if e != f:
            raise CheckpointError(f"{where} does not match: field '{prefix}.{key}' is {f!r} in the checkpoint, "
                                  f"expected {e!r}")


def check_compatible(meta: dict[str, Any], task: TaskSpec | None, model: ModelConfig | None, where: str) -> None:
    """Refuse a checkpoint for another task, another normalisation or another model shape."""
    if task is not None:
        if meta["task"] != task.name:
            raise CheckpointError(f"{where} is for task {meta['task']!r}, not {task.name!r} (field 'task')")
        found = {"canonical_yaw": False, **meta["normalization"]}  # a model choice; absent = the first models
        norm = to_dict(Normalizer.for_task(task, int(found.get("n_points", 0)), bool(found["canonical_yaw"])))
        compare(norm, found, "normalization", where)
    if model is not None:
        try:  # through the config class, so a field added since the checkpoint reads as its legacy value
            found = to_dict(read_config(ModelConfig, meta["model"], "model", meta.get("format_version") == 1)[0])
        except (ValueError, TypeError):
            found = meta["model"]
        compare(to_dict(model), found, "model", where)


def load_state_checked(net: torch.nn.Module, tensors: dict[str, torch.Tensor], where: str) -> None:
    """load_state_dict, but a missing, extra or mis-shaped tensor is named in a CheckpointError."""
    own = net.state_dict()
    for name in sorted(set(own) | set(tensors)):
        if name not in tensors:
            raise CheckpointError(f"{where} lacks tensor '{name}' that the model config needs")
        if name not in own:
            raise CheckpointError(f"{where} has tensor '{name}' that the model config does not have")
        if tuple(own[name].shape) != tuple(tensors[name].shape):
            raise CheckpointError(f"{where}: tensor '{name}' has shape {tuple(tensors[name].shape)}, "
                                  f"the model config gives {tuple(own[name].shape)}")
    net.load_state_dict(tensors, strict=True)
