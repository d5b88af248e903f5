"""What the safety checker answers: a ``Verdict``, and when it is ok an approved ``Plan``.

A ``Plan`` is the only thing a robot executes, and only the checker can make one: its
constructor needs a module-private seal, and every plan carries an HMAC of its contents
under a key that lives only in this process. ``verify_plan`` (called by every robot before
any motion, in ``hardware.robot.RobotBase``) rejects anything else: a look-alike object, a
plan built around the constructor, or an approved plan whose arrays were changed.
"""

from __future__ import annotations

import hashlib
import hmac
import os
from dataclasses import dataclass, field

import numpy as np

from hardware.errors import UnsafePlanError
from hardware.primitives import Action

_KEY = os.urandom(32)
_SEAL = object()


@dataclass(frozen=True)
class CheckFailure:
    """One failed check, for a person: ``message`` says what, where and by how much.

    check: "bounds", "workspace", "grasp_separation", "joint_state", "reach", "ik", "joint_limits", "arm_table", "tool_table",
    "arm_arm", "self_collision" or "planning". arm / waypoint / link: where (when known).
    distance / limit: metres (or radians for joint limits) found and required.
    """

    check: str
    message: str
    arm: str | None = None
    waypoint: str | None = None
    link: str | None = None
    distance: float | None = None
    limit: float | None = None

    def __str__(self) -> str:
        return self.message


@dataclass(frozen=True)
class Timings:
    """Where a check's time went (milliseconds) and how much work it did."""

    total_ms: float = 0.0
    ik_ms: float = 0.0
    collision_ms: float = 0.0
    planning_ms: float = 0.0
    n_ik: int = 0
    n_configs: int = 0
    n_exact: int = 0


@dataclass(frozen=True)
class PlanSegment:
    """A stretch of the plan between two waypoints: rows ``start``..``stop`` (inclusive) of
    ``Plan.positions``. kind: "free", "joint", "linear" or "planned" (OMPL replaced a free
    move). gripper: each moving arm's state at the end of the segment ("open"/"closed")."""

    label: str
    kind: str
    start: int
    stop: int
    arms: tuple[str, ...]
    gripper: dict[str, str] = field(default_factory=dict)


class Plan:
    """A certified, time-parameterised joint trajectory of both arms.

    positions: float64 (T, 14), rad, the left arm's seven joints then the right arm's
    (``joint_names``); times: float64 (T,), seconds from the start, increasing; segments:
    what each stretch does (every arm whose joints change in a segment is named in it, and was
    certified in it); tool: the tool mounted on ``tool_arms`` (the other arms: an open gripper).
    Arrays are read-only, and ``verify_plan`` checks they are unchanged.
    """

    __slots__ = ("action", "arms", "joint_names", "positions", "times", "segments", "tool", "tool_arms", "_digest")

    def __init__(self, *, action: Action | None, arms: tuple[str, ...], joint_names: tuple[str, ...],
                 positions: np.ndarray, times: np.ndarray, segments: tuple[PlanSegment, ...], tool: str,
                 tool_arms: tuple[str, ...] | None = None, _seal: object = None):
        if _seal is not _SEAL:
            raise UnsafePlanError("a Plan can only be made by the safety checker (SafetyChecker.check)")
        pos = np.array(positions, dtype=np.float64)
        t = np.array(times, dtype=np.float64)
        pos.setflags(write=False)
        t.setflags(write=False)
        for name, value in (("action", action), ("arms", tuple(arms)), ("joint_names", tuple(joint_names)),
                            ("positions", pos), ("times", t), ("segments", tuple(segments)), ("tool", tool)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "tool_arms", self.moving_arms() if tool_arms is None else tuple(tool_arms))
        object.__setattr__(self, "_digest", _digest(self))

    def __setattr__(self, name, value):
        raise AttributeError("Plan is immutable")

    def __delattr__(self, name):
        raise AttributeError("Plan is immutable")

    def __reduce_ex__(self, protocol):
        raise TypeError("an approved Plan cannot be pickled or copied: plans are checked and executed in one process")

    @property
    def duration(self) -> float:
        return float(self.times[-1]) if len(self.times) else 0.0

    @property
    def start(self) -> np.ndarray:
        return self.positions[0]

    @property
    def end(self) -> np.ndarray:
        return self.positions[-1]

    def moving_arms(self) -> tuple[str, ...]:
        return tuple(a for a in self.arms if any(a in s.arms for s in self.segments))

    def arm_columns(self, arm: str) -> slice:
        i = self.arms.index(arm)
        return slice(7 * i, 7 * i + 7)

    def at(self, t: float) -> np.ndarray:
        """Joint positions (14,) at time ``t`` (linear between samples, clamped)."""
        if t <= 0 or len(self.times) == 1:
            return self.positions[0].copy()
        if t >= self.duration:
            return self.positions[-1].copy()
        k = int(np.searchsorted(self.times, t, side="right"))
        t0, t1 = self.times[k - 1], self.times[k]
        f = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
        return self.positions[k - 1] + f * (self.positions[k] - self.positions[k - 1])

    def __repr__(self) -> str:
        what = self.action.describe() if self.action is not None else "home"
        return f"Plan({what}, {len(self.times)} samples, {self.duration:.2f} s, {len(self.segments)} segments)"


def _digest(plan: Plan) -> bytes:
    h = hmac.new(_KEY, digestmod=hashlib.sha256)
    h.update(plan.positions.tobytes())
    h.update(plan.times.tobytes())
    h.update(repr((plan.arms, plan.joint_names, plan.tool, plan.tool_arms)).encode())
    h.update(repr([(s.label, s.kind, s.start, s.stop, s.arms, sorted(s.gripper.items())) for s in plan.segments]).encode())
    if plan.action is not None:
        h.update(plan.action.primitive.value.encode())
        h.update(plan.action.points.tobytes())
        h.update(repr(plan.action.params).encode())
    return h.digest()


def _issue(**kwargs) -> Plan:
    """The checker's private constructor."""
    return Plan(**kwargs, _seal=_SEAL)


def verify_plan(plan: object) -> Plan:
    """Return ``plan`` if the safety checker approved it in this process and it is unchanged;
    raise ``UnsafePlanError`` otherwise. The single gate in front of every motion."""
    if type(plan) is not Plan:
        raise UnsafePlanError(
            f"robots execute only a Plan from SafetyChecker.check (an ok Verdict's .plan), got {type(plan).__name__}")
    try:
        digest = object.__getattribute__(plan, "_digest")
        fresh = _digest(plan)
    except AttributeError:
        raise UnsafePlanError("this Plan was not made by the safety checker") from None
    if not hmac.compare_digest(digest, fresh):
        raise UnsafePlanError("this Plan was changed after the safety checker approved it (or never approved)")
    return plan


@dataclass(frozen=True)
class Verdict:
    """The checker's answer for one action (or a move home).

    ok: every check passed and ``plan`` is set; otherwise ``reasons`` says why, one entry
    per failed check. arms: the arms assigned (first candidate when none worked).
    planned: labels of segments that OMPL planned around an obstacle. clearance: the smallest
    certified distance per category along the plan (m; lower bounds). timings: cost.
    """

    ok: bool
    action: Action | None
    reasons: tuple[CheckFailure, ...] = ()
    plan: Plan | None = None
    arms: tuple[str, ...] = ()
    planned: tuple[str, ...] = ()
    clearance: dict[str, float] = field(default_factory=dict)
    timings: Timings = Timings()

    def __post_init__(self) -> None:
        if self.ok != (self.plan is not None):
            raise ValueError("a Verdict has a plan exactly when it is ok")
        if not self.ok and not self.reasons:
            raise ValueError("a failed Verdict needs at least one reason")

    def summary(self) -> str:
        what = self.action.describe() if self.action is not None else "move home"
        if self.ok:
            extra = f", planned around obstacles: {', '.join(self.planned)}" if self.planned else ""
            return f"SAFE {what} by {'+'.join(self.arms)} ({self.plan.duration:.1f} s{extra})"
        return f"REFUSED {what}: " + "; ".join(r.message for r in self.reasons)
