"""Action primitives: what the policy predicts (two 3-D points) and the fixed
parameters a task adds so a robot can execute it.

Every primitive is parameterised by exactly two points, one token each in the
policy; their roles are named so that records and the console can label them.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from hardware.errors import InvalidActionError


class PrimitiveKind(StrEnum):
    """The three primitives of the method; values are stable identifiers on disk."""

    SWEEP = "sweep"
    PICK_PLACE = "pick_place"
    FLING = "fling"

    @property
    def roles(self) -> tuple[str, str]:
        """Names of the two points, in the order the policy predicts them."""
        return _ROLES[self]

    @property
    def ordered(self) -> bool:
        """Whether swapping the two points gives a different action (fling is left/right symmetric)."""
        return self is not PrimitiveKind.FLING


_ROLES = {
    PrimitiveKind.SWEEP: ("start", "end"),
    PrimitiveKind.PICK_PLACE: ("pick", "place"),
    PrimitiveKind.FLING: ("left", "right"),
}

SWEEP = PrimitiveKind.SWEEP
PICK_PLACE = PrimitiveKind.PICK_PLACE
FLING = PrimitiveKind.FLING


@dataclass(frozen=True)
class PrimitiveParams:
    """Fixed, task-level parameters of a primitive (metres, seconds).

    Only the fields a primitive uses matter to it:
    sweep: ``board_width``, ``contact_height``, ``approach_height``.
    pick_place: ``contact_height`` (grasp), ``lift_height``, ``approach_height``.
    fling: ``lift_height``, ``max_grasp_distance`` (stretch limit), ``fling_distance``
    (forward throw), ``lay_distance`` (backward pull while laying down).
    """

    board_width: float = 0.10
    contact_height: float = 0.005
    approach_height: float = 0.10
    lift_height: float = 0.10
    max_grasp_distance: float = 0.70
    fling_distance: float = 0.30
    lay_distance: float = 0.25
    speed: float = 0.25


@dataclass(frozen=True, eq=False)
class Action:
    """One primitive action: two points (float32 (2, 3), metres, world frame).

    ``points[0]`` and ``points[1]`` take the roles of ``primitive.roles``. Construction
    checks shape and finiteness; the task checks that the points lie in its workspace
    (``TaskSpec.validate_action``), so an Action that a task accepted is safe to simulate
    or hand to the safety checker.
    """

    primitive: PrimitiveKind
    points: np.ndarray
    params: PrimitiveParams = PrimitiveParams()

    def __post_init__(self) -> None:
        try:
            kind = PrimitiveKind(self.primitive)
        except ValueError as exc:
            raise InvalidActionError(f"primitive must be one of {[k.value for k in PrimitiveKind]}, got {self.primitive!r}") from exc
        object.__setattr__(self, "primitive", kind)
        pts = np.asarray(self.points)
        if pts.shape != (2, 3):
            raise InvalidActionError(f"action points must have shape (2, 3), got {pts.shape}")
        if not np.issubdtype(pts.dtype, np.number):
            raise InvalidActionError(f"action points must be numeric, got dtype {pts.dtype}")
        pts = np.array(pts, dtype=np.float32)
        bad = ~np.isfinite(pts)
        if bad.any():
            i, j = (int(v) for v in np.argwhere(bad)[0])
            role = kind.roles[i]
            raise InvalidActionError(f"action point '{role}' has a non-finite {'xyz'[j]} coordinate: {pts[i, j]!r}")
        pts.setflags(write=False)
        object.__setattr__(self, "points", pts)

    @property
    def first(self) -> np.ndarray:
        return self.points[0]

    @property
    def second(self) -> np.ndarray:
        return self.points[1]

    def swapped(self) -> Action:
        return Action(self.primitive, self.points[::-1].copy(), self.params)

    def describe(self) -> str:
        a, b = self.primitive.roles
        f = lambda p: "(" + ", ".join(f"{v:+.3f}" for v in p) + ")"  # noqa: E731
        return f"{self.primitive.value}: {a}={f(self.first)} {b}={f(self.second)}"

    def to_dict(self) -> dict:
        return {"primitive": self.primitive.value, "points": self.points.astype(float).tolist()}

    def __repr__(self) -> str:
        return f"Action({self.describe()})"
