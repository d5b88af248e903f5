"""The simulated cell's contract: a deformable object that a primitive acts on.

Each object (pile, rope, T-shirt) is a small numpy physics model with the same
surface, so the cell, the fake camera, the experts and the annotator never need
to know which one they hold.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from hardware.metrics import Metrics, evaluate
from hardware.primitives import Action
from hardware.tasks import TaskSpec


@runtime_checkable
class SimObject(Protocol):
    """A deformable object in the simulated cell.

    Implementations are deterministic: the same constructor seed and the same actions
    give bitwise-identical ``state_arrays()``.
    """

    task: TaskSpec

    def apply(self, action: Action) -> dict:
        """Simulate one primitive (already validated by the task); mutate the state.
        Returns diagnostics (for example which particle/node was grasped)."""
        ...

    def clone(self) -> SimObject:
        """An independent deep copy, so candidates can be simulated from one state."""
        ...

    def object_points(self) -> np.ndarray:
        """Ground-truth object points (N, 3) float32, metres: what metrics score."""
        ...

    def surface_samples(self) -> tuple[np.ndarray, np.ndarray]:
        """Dense surface samples for rendering: points (M, 3) float32 and colours (M, 3) uint8."""
        ...

    def state_arrays(self) -> dict[str, np.ndarray]:
        """The full physical state as named arrays (for determinism checks and snapshots)."""
        ...


@dataclass(frozen=True)
class SimStep:
    """What one simulated primitive did. elapsed_s: wall time of the physics alone."""

    action: Action
    metrics: Metrics
    elapsed_s: float
    info: dict = field(default_factory=dict)


class SimCell:
    """A task's object plus the bookkeeping of a trial: step count and metrics."""

    def __init__(self, task: TaskSpec, obj: SimObject, seed: int):
        self.task = task
        self.obj = obj
        self.seed = seed
        self.steps_taken = 0

    def metrics(self, with_emd: bool = True) -> Metrics:
        return evaluate(self.obj.object_points(), self.task, with_emd=with_emd,
                        rotation_tolerant=len(self.task.rotations) > 1)

    def step(self, action: Action, with_emd: bool = True) -> SimStep:
        """Validate against the task, simulate, score. Invalid actions raise before any state changes."""
        self.task.validate_action(action)
        t0 = time.perf_counter()
        info = self.obj.apply(action)
        elapsed = time.perf_counter() - t0
        self.steps_taken += 1
        return SimStep(action, self.metrics(with_emd=with_emd), elapsed, info or {})

    def reset(self, seed: int) -> None:
        """A new seeded initial state of the same object, in place (the camera and the fake
        robot hold this cell, as a person resets the object on a real table)."""
        self.obj = type(self.obj).random(self.task, seed)
        self.seed = seed
        self.steps_taken = 0

    def clone(self) -> SimCell:
        c = SimCell(self.task, self.obj.clone(), self.seed)
        c.steps_taken = self.steps_taken
        return c

    def is_success(self, m: Metrics | None = None) -> bool:
        m = m or self.metrics(with_emd=self.task.success_metric == "emd")
        v = m.get(self.task.success_metric)
        return v <= self.task.success_threshold if self.task.success_metric == "emd" else v >= self.task.success_threshold

    @property
    def done(self) -> bool:
        return self.steps_taken >= self.task.max_steps


@dataclass(frozen=True)
class ExpertAnnotation:
    """A stage-1 annotation: the optimal action a0 and K auxiliary good actions.

    gains: when the annotator simulated them, the one-step change of the task's success metric
        (higher is better) of a0 and of each auxiliary action, in that order; else None.
    """

    a0: Action
    auxiliary: tuple[Action, ...]
    gains: tuple[float, ...] | None = None


class Expert(Protocol):
    """A scripted stand-in for the operator's stage-1 annotation (uses privileged sim state)."""

    def annotate(self, cell: SimCell, k: int = 9, rng: np.random.Generator | None = None) -> ExpertAnnotation: ...
