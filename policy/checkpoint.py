"""Policy checkpoints: ``policy.json`` (what the weights are) + ``model.safetensors`` (the weights).

Loading never unpickles: JSON and safetensors only. Before any tensor is used the
JSON is checked against what the caller expects (task, normalisation, model shape)
and the weights file against its recorded size and sha256, so a checkpoint for
another task or shape, or a truncated file, is refused with a message that names
the field or file.
"""

from __future__ import annotations

import json
import logging
from datetime import UTC, datetime
from hashlib import sha256
from importlib import metadata
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load

from hardware.files import atomic_write
from hardware.tasks import TaskSpec, get_task
from policy.config import DiffusionConfig, ModelConfig, read_config, to_dict
from policy.model import DiffusionPolicy, build_net, digest, weights_bytes
from policy.normalize import Normalizer

FORMAT = "deformpam-policy"
FORMAT_VERSION = 2  # 2: every config field is written (1: fields added later may be absent, LEGACY_VALUES)
READABLE_VERSIONS = (1, 2)
META_FILE = "policy.json"
WEIGHTS_FILE = "model.safetensors"


log = logging.getLogger(__name__)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used here: missing, corrupt, or made for something else."""


def code_version() -> dict[str, str]:
    """Package version plus a digest of the policy sources (no git needed)."""
    try:
        version = metadata.version("deformpam")
    except metadata.PackageNotFoundError:
        version = "unknown"
    h = sha256()
    for f in sorted(Path(__file__).parent.glob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return {"package": version, "policy_sources_sha256": h.hexdigest()[:16]}


def describe(policy: DiffusionPolicy) -> dict[str, Any]:
    """The identity fields of a policy (everything a checkpoint is compared on)."""
    return {
        "task": policy.task.name,
        "primitive": policy.task.primitive.value,
        "model": to_dict(policy.model_config),
        "diffusion": to_dict(policy.diffusion_config),
        "normalization": to_dict(policy.normalizer),
    }


def save_policy(policy: DiffusionPolicy, directory, training: dict | None = None) -> str:
    """Write the checkpoint; returns the model_id (sha256 prefix of the weights file)."""
    d = Path(directory)
    blob = weights_bytes(policy.net)
    h = digest(blob)
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        **describe(policy),
        "model_id": h[:16],
        "weights": {"file": WEIGHTS_FILE, "bytes": len(blob), "sha256": h,
                    "n_params": sum(p.numel() for p in policy.net.parameters())},
        "training": training or {},
        "code_version": code_version(),
        "saved_at": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    atomic_write(d / WEIGHTS_FILE, blob)
    atomic_write(d / META_FILE, (json.dumps(meta, indent=2) + "\n").encode())
    policy._model_id = h[:16]
    return h[:16]


def read_meta(directory) -> dict[str, Any]:
    """The checkpoint's JSON, with a clear error when it is missing, truncated or not ours."""
    path = Path(directory) / META_FILE
    if not path.is_file():
        raise CheckpointError(f"{path} does not exist: {directory} is not a policy checkpoint folder")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path} is corrupt or truncated (not valid JSON: {exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a {FORMAT} file (field 'format' is {meta.get('format') if isinstance(meta, dict) else None!r})")
    if meta.get("format_version") not in READABLE_VERSIONS:
        raise CheckpointError(f"{path}: field 'format_version' is {meta.get('format_version')!r}, this code reads "
                              f"{', '.join(map(str, READABLE_VERSIONS))}")
    for key in ("task", "model", "diffusion", "normalization", "weights"):
        if key not in meta:
            raise CheckpointError(f"{path} lacks the field '{key}'")
    if not isinstance(meta["weights"], dict):
        raise CheckpointError(f"{path}: field 'weights' is not a table (file, bytes, sha256)")
    return meta


def folder_file(directory, name: object, field: str, default: str) -> Path:
    """The file ``name`` (from field ``field``; ``default`` when absent) inside the checkpoint folder.
    Only a plain file name is accepted: a path, '..', or a link that leaves the folder is refused
    before anything is opened, so a checkpoint can never make the loader read another file."""
    name = default if name is None else name
    if (not isinstance(name, str) or name in ("", ".", "..") or "/" in name or "\\" in name or "\0" in name
            or Path(name).name != name):
        raise CheckpointError(f"{Path(directory) / META_FILE}: field '{field}' is {name!r}, not a plain file name "
                              f"inside the checkpoint folder (e.g. {default!r}): refused")
    folder = Path(directory).resolve()
    path = Path(directory) / name
    if path.is_symlink() and not path.resolve().is_relative_to(folder):
        raise CheckpointError(f"{path} (field '{field}') links outside the checkpoint folder {folder}: refused")
    return path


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


def read_weights(directory, meta: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The weights as tensors, after size and sha256 checks (safetensors: no code runs on load)."""
    w = meta["weights"]
    path = folder_file(directory, w.get("file"), "weights.file", WEIGHTS_FILE)
    if not path.is_file():
        raise CheckpointError(f"weights file {path} is missing")
    blob = path.read_bytes()
    if len(blob) != w.get("bytes"):
        raise CheckpointError(f"weights file {path} is truncated or corrupt: {len(blob)} bytes, "
                              f"policy.json records {w.get('bytes')}")
    if digest(blob) != w.get("sha256"):
        raise CheckpointError(f"weights file {path} is corrupt: its sha256 does not match policy.json")
    try:
        return st_load(blob)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"weights file {path} cannot be read as safetensors: {exc}") from None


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


def load_policy(directory, task: TaskSpec | str | None = None, *, model: ModelConfig | None = None,
                device: str | torch.device | None = "auto") -> DiffusionPolicy:
    """Load a policy checkpoint folder. ``task``/``model``, when given, must match the checkpoint."""
    where = f"checkpoint {directory}"
    meta = read_meta(directory)
    want = get_task(task) if isinstance(task, str) else task
    check_compatible(meta, want, model, where)
    legacy = meta["format_version"] == 1
    try:
        task_spec = get_task(meta["task"])
        mcfg, used_m = read_config(ModelConfig, meta["model"], "model", legacy)
        dcfg, used_d = read_config(DiffusionConfig, meta["diffusion"], "diffusion", legacy)
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{where}: {exc}") from None
    used = {k: v for k, v in (("model", used_m), ("diffusion", used_d)) if v}
    if used:  # recorded, not silent: which fields this (format 1) file lacked and what was assumed
        meta = {**meta, "defaults_used": used}
        log.info("%s predates fields %s: their legacy values were used", where, used)
    if want is None:
        check_compatible(meta, task_spec, None, where)
    tensors = read_weights(directory, meta)
    net = build_net(mcfg)
    load_state_checked(net, tensors, where)
    policy = DiffusionPolicy(task_spec, mcfg, dcfg, net=net, device=device)
    policy._model_id = meta["weights"]["sha256"][:16]
    policy.checkpoint_meta = meta
    return policy
