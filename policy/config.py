"""Configuration of the stage-1 policy: network shape and diffusion schedule.

Plain frozen dataclasses that round-trip through JSON, so a checkpoint carries
exactly the configuration its weights were trained with and a mismatch can be
named field by field.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from dataclasses import dataclass, fields
from typing import Any

from hardware.errors import ConfigError
from hardware.tasks import TaskSpec


def to_dict(cfg) -> dict[str, Any]:
    """JSON-ready dict of a config dataclass: nested config dataclasses become dicts, tuples lists.

    The one writer of every config in a checkpoint, training state or summary (ModelConfig, DiffusionConfig,
    TrainConfig, DPOConfig, RewardConfig, PairConfig, AugmentConfig, the Normalizer); ``from_dict`` reads it back.
    """
    return {f.name: _to_json(getattr(cfg, f.name)) for f in fields(cfg)}


def _to_json(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_dict(value)
    if isinstance(value, (tuple, list)):
        return [_to_json(v) for v in value]
    if isinstance(value, dict):
        return {k: _to_json(v) for k, v in value.items()}
    return value


#: Values of fields added after a config was first written: a file without the field was written by
#: code that behaved as this value does, so old checkpoints keep their meaning under new defaults.
#: (``local_dim`` and ``local_scale`` came with ``local_k`` and mean nothing while it is 0.) A policy checkpoint
#: of format version 2 or later writes every field, so only version-1 files may lack these.
LEGACY_VALUES: dict[str, dict[str, Any]] = {
    "ModelConfig": {"local_k": 0, "local_dim": 64, "local_scale": 8.0, "prediction": "epsilon",
                    "canonical_yaw": False, "self_condition": False},
    "DiffusionConfig": {},
    "TrainConfig": {"noise_draws": 1, "low_noise_weight": 1.0},
    "DPOConfig": {"t_fraction": 1.0},
    "HeatmapConfig": {"max_refine_m": 0.0, "second": "mixture", "world_xy": False},
}


#: Fields added after every field came to be written (format 2): a file without one was written before it
#: existed, so it was built with this value (and a tensor it would add is checked on loading anyway).
ADDED_SINCE: dict[str, dict[str, Any]] = {
    "ModelConfig": {"world_xy": False},
}


def from_dict(cls, data: dict[str, Any]):
    """Build ``cls`` from ``to_dict``'s form: nested config dataclasses and tuples are rebuilt from their
    field types. Unknown keys are an error (they mean another code version), and missing keys added later
    take their legacy value (``LEGACY_VALUES``), at every level."""
    if not isinstance(data, dict):
        raise ConfigError(f"{cls.__name__} is read from a table of fields, got {type(data).__name__}")
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{cls.__name__} does not have field(s) {unknown}")
    added = {**LEGACY_VALUES.get(cls.__name__, {}), **ADDED_SINCE.get(cls.__name__, {})}
    data = {**{k: v for k, v in added.items() if k not in data}, **data}
    hints = _field_types(cls)
    return cls(**{k: _from_json(hints.get(k), v) for k, v in data.items()})


@functools.cache
def _field_types(cls) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except NameError:  # an annotation only a type checker sees: fall back to the written types
        return {f.name: f.type for f in fields(cls)}


def _from_json(tp: Any, value: Any) -> Any:
    if value is None or tp is None:
        return value
    if isinstance(tp, str):  # unresolved annotation: only tuples can be told from the text
        return tuple(value) if tp.startswith("tuple") and isinstance(value, list) else value
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(options) != 1:
            return value
        tp = options[0]
    if dataclasses.is_dataclass(tp) and isinstance(value, dict):
        return from_dict(tp, value)
    if (tp is tuple or typing.get_origin(tp) is tuple) and isinstance(value, (list, tuple)):
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_json(args[0], v) for v in value)
        if len(args) == len(value):
            return tuple(_from_json(a, v) for a, v in zip(args, value, strict=True))
        return tuple(value)
    return value


def read_config(cls, data: dict[str, Any], section: str, legacy: bool) -> tuple[Any, dict[str, Any]]:
    """Build ``cls`` from a file's ``section``, refusing a missing field by name: a silent default would
    build another network than the one trained. With ``legacy`` (the file's format predates the fields),
    fields added later (``LEGACY_VALUES``) may be absent; they take their legacy value, returned with the
    config (field -> value used) so the caller records it."""
    if not isinstance(data, dict):
        raise ConfigError(f"section '{section}' is {type(data).__name__}, not a table of fields")
    later = {**(LEGACY_VALUES.get(cls.__name__, {}) if legacy else {}), **ADDED_SINCE.get(cls.__name__, {})}
    missing = [f.name for f in fields(cls) if f.name not in data]
    refused = [k for k in missing if k not in later]
    if refused:
        raise ConfigError(f"section '{section}' lacks field(s) {refused}: the file does not say how the model was "
                         "built, so no default is assumed (re-save it, or add the field(s) with the trained values)")
    used = {k: later[k] for k in missing}
    return from_dict(cls, data), used


@dataclass(frozen=True)
class ModelConfig:
    """Shape of the point-cloud encoder and the action denoiser.

    n_points: points per normalised input cloud (after voxel de-duplication, padded/subsampled).
    grid: dense voxel grid (x, y, z cells) of the 3-D residual U-Net; each must divide by
        2 ** (len(unet_channels) - 1).
    grid_lo / grid_hi: the grid's extent in normalised units (xy divided by the task's xy_scale).
    unet_channels: channels per U-Net level, finest first.
    point_dim: width of the per-point MLP that feeds the voxels.
    n_tokens: point tokens chosen by farthest-point sampling for the Transformer.
    d_model / n_heads: width and heads of the Transformer and the denoiser.
    enc_layers / dec_layers: Transformer layers over point tokens / denoiser blocks.
    ff_mult: MLP hidden width as a multiple of d_model.
    fourier_bands: sin/cos octaves used to embed coordinates.
    condition_on_centre: feed the cloud's world xy centre (scaled) to the denoiser; needed where the
        target is fixed on the table (re-centring alone would hide where the object is).
    local_k: each action token also pools the features of the ``local_k`` cloud points nearest its
        current noisy position, with their exact offsets, at every denoising step (0 = off, the
        first network); the pooled tokens of a coarse grid alone cannot place a point to 2 cm.
    local_dim: width of the per-point features those neighbours carry.
    local_scale: offsets to neighbours are multiplied by this before their Fourier embedding
        (normalised units: neighbours lie within ~0.1 of the token).
    prediction: what the output layer predicts: "epsilon" (the noise) or "sample" (the clean action x0,
        trained with x0-MSE, as the paper's public code's base configuration). The denoiser returns ε
        either way (x0 converted with the schedule), so DPO and the implicit reward are unchanged.
    self_condition: the denoiser also sees its own previous estimate of the clean action (self-conditioning:
        the previous DDIM step's x0 at inference; in training, half the batches first run a no-grad pass for
        it), and looks up local geometry there rather than at the noisy point, which is far from the object
        at mid noise.
    canonical_yaw: the input frame turns each cloud to its canonical yaw (``policy.normalize``); set by
        ``for_task`` where the target turns with the object (rope, T-shirt), never for the pile's fixed T.
    world_xy: each action token also embeds its position in the table's frame (its offset plus the cloud
        centre), not only its offset from the centre: where the target is fixed on the table, whether a
        point lies inside it is what the action depends on (the heatmap head's ``world_xy``, decision
        0092). Needs ``condition_on_centre`` and no ``canonical_yaw``. Off by default; files written
        before the field read it as off.
    """

    n_points: int = 3000
    grid: tuple[int, int, int] = (32, 32, 4)
    grid_lo: tuple[float, float, float] = (-1.1, -1.1, -0.1)
    grid_hi: tuple[float, float, float] = (1.1, 1.1, 0.7)
    unet_channels: tuple[int, ...] = (8, 16, 32)
    point_dim: int = 32
    n_tokens: int = 256
    d_model: int = 128
    n_heads: int = 4
    enc_layers: int = 2
    dec_layers: int = 4
    ff_mult: int = 2
    fourier_bands: int = 6
    condition_on_centre: bool = False
    local_k: int = 16
    local_dim: int = 64
    local_scale: float = 8.0
    prediction: str = "sample"
    canonical_yaw: bool = False
    self_condition: bool = False
    world_xy: bool = False

    def __post_init__(self) -> None:
        if self.world_xy and (not self.condition_on_centre or self.canonical_yaw):
            raise ConfigError("world_xy needs condition_on_centre true and canonical_yaw false (a table-frame "
                              "position is the centre plus the offset in an unturned frame)")
        if self.prediction not in ("epsilon", "sample"):
            raise ConfigError(f"prediction must be 'epsilon' or 'sample', got {self.prediction!r}")
        if not 0 <= self.local_k <= self.n_points:
            raise ConfigError(f"local_k={self.local_k} must be in 0..n_points={self.n_points}")
        div = 2 ** (len(self.unet_channels) - 1)
        for axis, g in zip("xyz", self.grid, strict=True):
            if g % div:
                raise ConfigError(f"grid {axis}={g} must divide by {div} (2 ** (levels - 1) of the U-Net)")
        if self.n_tokens > self.n_points:
            raise ConfigError(f"n_tokens={self.n_tokens} exceeds n_points={self.n_points}")
        if self.d_model % self.n_heads:
            raise ConfigError(f"d_model={self.d_model} must divide by n_heads={self.n_heads}")
        if any(lo >= hi for lo, hi in zip(self.grid_lo, self.grid_hi, strict=True)):
            raise ConfigError(f"grid_lo {self.grid_lo} must be below grid_hi {self.grid_hi}")

    @classmethod
    def for_task(cls, task: TaskSpec, **overrides) -> ModelConfig:
        """Defaults for ``task``: centre conditioning only where the target is fixed on the table."""
        return cls.preset("default", task, **overrides)

    @classmethod
    def small(cls, **overrides) -> ModelConfig:
        """The CPU preset of the end-to-end experiment: about 2x the training throughput of the default
        (1024 points, 128 tokens, width 96, a 24 x 24 x 4 grid; measured in docs/BENCHMARKS.md), so the
        paper's data sizes train in minutes on two cores."""
        base = dict(n_points=1024, grid=(24, 24, 4), n_tokens=128, d_model=96, dec_layers=3)
        base.update(overrides)
        return cls(**base)

    @classmethod
    def tiny(cls, **overrides) -> ModelConfig:
        """A very small network for tests and smoke runs (trains in seconds on a CPU)."""
        base = dict(n_points=256, grid=(8, 8, 2), unet_channels=(8, 16), point_dim=16, n_tokens=32,
                    d_model=32, n_heads=2, enc_layers=1, dec_layers=2, fourier_bands=4, local_k=8, local_dim=16)
        base.update(overrides)
        return cls(**base)


    @classmethod
    def preset(cls, name: str, task: TaskSpec, **overrides) -> ModelConfig:
        """A named network preset with the task's conditioning and frame choices: what ``train sl --model``,
        ``bench fit`` and the pipeline choose from ("default", "small", "tiny")."""
        makers = {"default": cls, "small": cls.small, "tiny": cls.tiny}
        if name not in makers:
            raise ConfigError(f"unknown model preset {name!r}; known: {', '.join(PRESETS)}")
        task_choices = {"condition_on_centre": task.align == "none", "canonical_yaw": task.align != "none"}
        return makers[name](**{**task_choices, **overrides})


#: The named network presets of ``ModelConfig.preset``.
PRESETS = ("default", "small", "tiny")

@dataclass(frozen=True)
class DiffusionConfig:
    """The diffusion process over normalised action points.

    train_steps: T of the forward process (method: 100).
    beta_schedule: diffusers name; squared cosine as in the method.
    clip_sample_range: predicted x0 is clamped to +/- this (normalised units) at every step;
        2.0 covers the whole workspace from any cloud centre inside it for every task.
    inference_steps: default DDIM steps (a measured speed/quality trade-off, docs/decisions/0034-ddim-ten-steps-and-seeded-proposals.md).
    eta: default DDIM eta (0 = deterministic given the initial noise).
    timestep_spacing: where the DDIM model calls fall: "to-zero" (evenly from T - 1 down to 0, the default:
        the last call sees an almost clean sample), or diffusers' "trailing" (the first checkpoints':
        ends at t = T / steps - 1) or "leading".
    """

    train_steps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample_range: float = 2.0
    inference_steps: int = 10
    eta: float = 0.0
    timestep_spacing: str = "to-zero"

    def __post_init__(self) -> None:
        if self.timestep_spacing not in ("to-zero", "trailing", "leading"):
            raise ConfigError(f"timestep_spacing must be to-zero, trailing or leading, got {self.timestep_spacing!r}")
        if not 1 <= self.inference_steps <= self.train_steps:
            raise ConfigError(f"inference_steps={self.inference_steps} must be in 1..{self.train_steps}")
        if self.eta < 0:
            raise ConfigError(f"eta must be >= 0, got {self.eta}")
