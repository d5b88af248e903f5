"""Stage-1 training data: the state Protocol, trial split, augmentation and batching.

``sessions`` produces the states (recorded or simulated); this module only needs the
attributes of ``SLState`` (the field names of ``sessions.datasets.SLState``), so it
never imports ``sessions``. Each state is
normalised once (voxel de-duplication and its frame); every batch then draws its own
fixed-size subsample and augmentation, applied to cloud and actions together.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from hardware.errors import ConfigError
from hardware.tasks import TaskSpec
from policy.normalize import Normalizer, fixed_count


@runtime_checkable
class TrialKey(Protocol):
    """Which trial a state comes from (``sessions.records.StepKey`` satisfies it)."""

    @property
    def session_id(self) -> str: ...

    @property
    def trial(self) -> int: ...


@runtime_checkable
class SLState(Protocol):
    """One stage-1 training state, with the field names ``sessions.datasets.SLState`` uses.

    points: float32 (P, 3), the segmented object cloud, metres, world frame.
    a0: float32 (2, 3), the executed/optimal action (roles of the task's primitive).
    auxiliary: float32 (K, 2, 3), K >= 0 further good actions of the same state.
    key: the state's trial (``session_id``, ``trial``); validation holds out whole trials.
    An optional ``split`` attribute ("train" / "validation"), when every state has one, is used
    as given (so the SL and preference datasets of the same trials agree).
    """

    @property
    def points(self) -> np.ndarray: ...

    @property
    def a0(self) -> np.ndarray: ...

    @property
    def auxiliary(self) -> np.ndarray: ...

    @property
    def key(self) -> TrialKey: ...


@dataclass(frozen=True)
class Trial:
    """A plain ``TrialKey``."""

    session_id: str = "local"
    trial: int = 0


@dataclass(frozen=True, eq=False)
class SLSample:
    """A plain ``SLState`` (toy data, tests, adapters)."""

    points: np.ndarray
    a0: np.ndarray
    auxiliary: np.ndarray
    key: Trial = Trial()
    split: str | None = None

    @classmethod
    def from_actions(cls, points, actions, trial: int = 0, session: str = "local", **kw) -> SLSample:
        """From a (K + 1, 2, 3) stack with a0 first."""
        acts = np.asarray(actions, dtype=np.float32)
        return cls(np.asarray(points, dtype=np.float32), acts[0], acts[1:], Trial(session, int(trial)), **kw)

    @property
    def actions(self) -> np.ndarray:
        return state_actions(self)


def trial_of(state: SLState) -> tuple[str, int]:
    return (str(state.key.session_id), int(state.key.trial))


def state_actions(state: SLState) -> np.ndarray:
    """All labelled actions of a state, a0 first: float32 (K + 1, 2, 3)."""
    a0 = np.asarray(state.a0, dtype=np.float32)
    aux = np.asarray(state.auxiliary, dtype=np.float32)
    if a0.shape != (2, 3):
        raise ValueError(f"a0 must have shape (2, 3), got {a0.shape}")
    if aux.ndim != 3 or aux.shape[1:] != (2, 3):
        if aux.size == 0:
            aux = aux.reshape(0, 2, 3)
        else:
            raise ValueError(f"auxiliary must have shape (K, 2, 3), got {aux.shape}")
    return np.concatenate([a0[None], aux], axis=0)


def check_state(state: SLState, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Validated (points, actions) of one state; errors name the state index."""
    pts = np.asarray(state.points, dtype=np.float32)
    try:
        acts = state_actions(state)
    except ValueError as exc:
        raise ValueError(f"state {i}: {exc}") from None
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"state {i}: points must have shape (P, 3) with P > 0, got {pts.shape}")
    if not (np.isfinite(pts).all() and np.isfinite(acts).all()):
        raise ValueError(f"state {i}: points or actions contain NaN/inf")
    return pts, acts


def split_by_trial(states: Sequence[SLState], val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Indices (train, val): whole trials are held out, so validation sees unseen episodes.

    When every state carries a ``split`` ("train" / "validation"), that split is used as given."""
    given = [getattr(s, "split", None) for s in states]
    if all(g in ("train", "validation") for g in given):
        return [i for i, g in enumerate(given) if g == "train"], [i for i, g in enumerate(given) if g == "validation"]
    trials = sorted({trial_of(s) for s in states})
    n_val = 0
    if val_fraction > 0 and len(trials) >= 2:
        n_val = min(len(trials) - 1, max(1, round(val_fraction * len(trials))))
    order = np.random.default_rng(seed).permutation(len(trials))
    held = {trials[j] for j in order[:n_val]}
    train = [i for i, s in enumerate(states) if trial_of(s) not in held]
    val = [i for i, s in enumerate(states) if trial_of(s) in held]
    return train, val


#: Rotation jitter (degrees) for models whose frame already turns each cloud to its canonical yaw.
CANONICAL_JITTER_DEG = 10.0


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation, applied identically to a state's cloud and all its actions.

    rotate_deg: rotation about z through the cloud centre, uniform in +/- this (degrees).
    translate_m: shift of cloud and actions together, uniform in +/- this per xy axis (m);
        it models error in the centre estimate, since re-centring removes any global shift.
    swap_unordered: for primitives whose points are interchangeable (fling), swap each
        action's two points with probability 1/2 (the task's left/right symmetry).
    mirror_x: mirror the state (cloud, actions and centre feature) about the table's x = 0 with
        probability 1/2, for tasks that are unchanged by it (``TaskSpec.mirror_x``: the pile's T, the rope's
        circle). Opt-in
        (``for_task(..., mirror=True)``, ``train heatmap --mirror``): docs/decisions/0094.
    """

    rotate_deg: float = 180.0
    translate_m: float = 0.01
    swap_unordered: bool = True
    mirror_x: bool = False

    @classmethod
    def for_task(cls, task: TaskSpec, canonical_yaw: bool = False, mirror: bool = False) -> AugmentConfig:
        """No rotation where the target is fixed on the table (its orientation is part of the task); where it
        turns with the object, every orientation (±180°), or a small jitter (±``CANONICAL_JITTER_DEG``) when
        the frame already turns each cloud to its canonical yaw (so the network need not learn them all).
        ``mirror``: also mirror about x = 0, which only a task unchanged by it allows (``TaskSpec.mirror_x``)."""
        if mirror and not task.mirror_x:
            raise ConfigError(f"task '{task.name}' is not symmetric under a mirror x -> -x (its target is not), so a "
                              "mirrored state is not one of its states")
        if task.align == "none":
            return cls(rotate_deg=0.0, mirror_x=mirror)
        return cls(rotate_deg=CANONICAL_JITTER_DEG if canonical_yaw else 180.0, mirror_x=mirror)

    @classmethod
    def none(cls) -> AugmentConfig:
        return cls(rotate_deg=0.0, translate_m=0.0, swap_unordered=False)


@dataclass
class PreparedState:
    """A state in its normalised frame: de-duplicated cloud, actions, centre feature."""

    points: np.ndarray
    actions: np.ndarray
    centre: np.ndarray
    trial: tuple[str, int]


def prepare_states(states: Sequence[SLState], normalizer: Normalizer) -> list[PreparedState]:
    out = []
    for i, s in enumerate(states):
        pts, acts = check_state(s, i)
        frame = normalizer.frame(pts)
        out.append(PreparedState(
            points=frame.to_norm(normalizer.dedup(pts)).astype(np.float32),
            actions=frame.to_norm(acts).astype(np.float32),
            centre=frame.centre_feature(),
            trial=trial_of(s),
        ))
    return out


def augment(points: np.ndarray, actions: np.ndarray, cfg: AugmentConfig, scale: float, ordered: bool,
            rng: np.random.Generator, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotate about z, shift, (for unordered primitives) swap points, and mirror, consistently: (points,
    actions, centre feature). The centre is the cloud's place on the table, so only the mirror moves it
    (a shift models an error in it)."""
    if cfg.rotate_deg > 0:
        a = math.radians(rng.uniform(-cfg.rotate_deg, cfg.rotate_deg))
        c, s = math.cos(a), math.sin(a)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)
        points = points @ rot.T
        actions = actions @ rot.T
    if cfg.translate_m > 0:
        shift = np.zeros(3, dtype=np.float32)
        shift[:2] = rng.uniform(-cfg.translate_m, cfg.translate_m, size=2) / scale
        points = points + shift
        actions = actions + shift
    if cfg.swap_unordered and not ordered:
        swap = rng.random(len(actions)) < 0.5
        actions = np.where(swap[:, None, None], actions[:, ::-1], actions)
    centre = np.asarray(centre, dtype=np.float32)
    if cfg.mirror_x and rng.random() < 0.5:  # normalised xy is the table's, shifted and scaled: x -> -x
        flip = np.array([-1.0, 1.0, 1.0], dtype=np.float32)
        points, actions, centre = points * flip, actions * flip, centre * flip[:2]
    return points.astype(np.float32), actions.astype(np.float32), centre


@dataclass
class Batch:
    """Tensors of one batch. xyz (B, P, 3); actions (B, A, 2, 3); mask (B, A) float; centre (B, 2)."""

    xyz: torch.Tensor
    actions: torch.Tensor
    mask: torch.Tensor
    centre: torch.Tensor

    def to(self, device: torch.device) -> Batch:
        return Batch(*(t.to(device, non_blocking=True) for t in (self.xyz, self.actions, self.mask, self.centre)))

    @property
    def n_actions(self) -> int:
        return int(self.mask.sum().item())

    def repeat_actions(self, k: int) -> Batch:
        """Every labelled action ``k`` times along the action axis, so each gets ``k`` independent noise
        draws in one pass over one encoding (the encoder is most of a step's cost)."""
        if k <= 1:
            return self
        return Batch(self.xyz, self.actions.repeat(1, k, 1, 1), self.mask.repeat(1, k), self.centre)


def collate(states: Sequence[PreparedState], n_points: int, rng: np.random.Generator,
            aug: AugmentConfig | None, scale: float, ordered: bool) -> Batch:
    """Subsample each cloud to ``n_points``, augment, and pad action sets to the largest K + 1 (masked)."""
    a_max = max(len(s.actions) for s in states)
    xyz = np.empty((len(states), n_points, 3), dtype=np.float32)
    acts = np.zeros((len(states), a_max, 2, 3), dtype=np.float32)
    mask = np.zeros((len(states), a_max), dtype=np.float32)
    centre = np.stack([s.centre for s in states]).astype(np.float32)
    for i, s in enumerate(states):
        pts = fixed_count(s.points, n_points, rng)
        a = s.actions
        if aug is not None:
            pts, a, centre[i] = augment(pts, a, aug, scale, ordered, rng, s.centre)
        xyz[i] = pts
        acts[i, : len(a)] = a
        acts[i, len(a):] = a[0]
        mask[i, : len(a)] = 1.0
    return Batch(torch.from_numpy(xyz), torch.from_numpy(acts), torch.from_numpy(mask), torch.from_numpy(centre))
