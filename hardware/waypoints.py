"""Primitive → end-effector waypoints per arm, and which arm does what.

A primitive is two points; an arm needs poses. This module turns an ``Action`` into a
short list of tool-centre-point (TCP) poses per arm, each reached by one kind of move,
in the four phases of the issue: approach, contact, motion, retreat. The safety checker
adds home at both ends, solves IK for every pose and checks the joint trajectory between.

Orientation conventions (``hardware.transforms.tool_down``): the tool points straight down;
its x axis is the hand's x (the board's width, or the direction the fingers do *not* close).
The board is held perpendicular to the sweep; grasps keep the hand's natural yaw (x along the
line from the arm's base to the point), which keeps the wrist joint near its middle.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from hardware.cell import ArmConfig, CellConfig, ToolConfig
from hardware.errors import InvalidActionError
from hardware.primitives import Action, PrimitiveKind
from hardware.transforms import quat_from_matrix, rot_about, tool_down

LAY_HEIGHT = 0.02  # m above the table where the fling lays the cloth down (the cloth sim's value)
FLING_RISE = 0.10  # m the grippers rise during the throw (the cloth sim's value)
FLING_PITCH = 0.35  # rad the tool tips forward at the end of the throw


class Move(StrEnum):
    """How the TCP gets to a waypoint from the previous one.

    FREE: joint-space transit (holding the object or not); the planner may replace it with a
        path around obstacles when the straight joint move is not safe.
    JOINT: joint-space, but its path is part of the primitive (the throw): never replanned.
    LINEAR: a straight Cartesian line (orientation slerped), sampled for IK.
    """

    FREE = "free"
    JOINT = "joint"
    LINEAR = "linear"


class Phase(StrEnum):
    APPROACH = "approach"
    CONTACT = "contact"
    MOTION = "motion"
    RETREAT = "retreat"


@dataclass(frozen=True, eq=False)
class Pose:
    """A TCP pose: position float64 (3,) metres, world frame; quaternion float64 (4,) (x, y, z, w)."""

    position: np.ndarray
    quaternion: np.ndarray

    def __post_init__(self) -> None:
        for name, n in (("position", 3), ("quaternion", 4)):
            a = np.array(getattr(self, name), dtype=np.float64).reshape(n)
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @classmethod
    def from_matrix(cls, position, rotation) -> Pose:
        return cls(np.asarray(position, dtype=np.float64), quat_from_matrix(rotation))


@dataclass(frozen=True)
class Waypoint:
    """One step of a primitive. ``poses`` maps each moving arm to its TCP pose (both arms move
    together in a fling); ``gripper`` is each arm's state once the pose is reached."""

    label: str
    phase: Phase
    move: Move
    poses: dict[str, Pose]
    gripper: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class WaypointPlan:
    """What a primitive asks of the arms: the moving arms, each one's role (a point's name),
    the tool they hold, and the waypoints in order (home is added by the checker)."""

    action: Action
    arms: tuple[str, ...]
    roles: dict[str, str]
    tool: ToolConfig
    waypoints: tuple[Waypoint, ...]

    def describe(self) -> str:
        who = ", ".join(f"{a} ({self.roles[a]})" for a in self.arms)
        return f"{self.action.primitive.value} by {who} with the {self.tool.name}"


def _radial(arm: ArmConfig, p: np.ndarray) -> np.ndarray:
    d = np.asarray(p[:2], dtype=np.float64) - np.asarray(arm.base_xyz[:2])
    n = np.linalg.norm(d)
    return np.array([1.0, 0.0]) if n < 1e-9 else d / n


def horizontal_reach(arm: ArmConfig, p) -> float:
    """Horizontal distance (m) from an arm's base axis to a point."""
    return float(np.hypot(p[0] - arm.base_xyz[0], p[1] - arm.base_xyz[1]))


def assign_arms(action: Action, cell: CellConfig) -> list[dict[int, str]]:
    """Candidate arm assignments, most reachable first: {point index: arm name}.

    Sweep and pick-place use one arm for both points; arms whose workspace box holds both
    points come first, then by the larger of the two horizontal reaches (shorter is easier).
    A fling uses both arms: the point with the smaller x goes to the left (-x) arm, so the
    arms never cross; the policy's left/right order does not matter (the fling is symmetric).
    """
    pts = np.asarray(action.points, dtype=np.float64)
    if action.primitive is PrimitiveKind.FLING:
        left, right = cell.arms[0].name, cell.arms[1].name
        return [{0: left, 1: right}] if pts[0, 0] <= pts[1, 0] else [{0: right, 1: left}]

    def key(arm: ArmConfig) -> tuple[int, float]:
        inside = bool(arm.workspace.contains(pts, tol=1e-6).all())
        return (0 if inside else 1, max(horizontal_reach(arm, p) for p in pts))

    return [{0: a.name, 1: a.name} for a in sorted(cell.arms, key=key)]


def _z(cell: CellConfig, h: float) -> float:
    return float(cell.table.top_z + h)


def _sweep(action: Action, cell: CellConfig, arm: ArmConfig, tool: ToolConfig) -> list[Waypoint]:
    prm = action.params
    p0, p1 = (np.asarray(p, dtype=np.float64) for p in action.points)
    d = p1[:2] - p0[:2]
    n = np.linalg.norm(d)
    d = _radial(arm, p0) if n < 1e-9 else d / n
    # The board's width (the hand's x) is perpendicular to the sweep; of the two such
    # directions take the one nearer the hand's natural yaw.
    w = np.array([-d[1], d[0]])
    if w @ _radial(arm, p0) < 0:
        w = -w
    rot = tool_down(w)
    zc, za = _z(cell, prm.contact_height), _z(cell, prm.contact_height + prm.approach_height)
    a = arm.name

    def at(xy, z) -> dict[str, Pose]:
        return {a: Pose.from_matrix([xy[0], xy[1], z], rot)}

    return [
        Waypoint("approach", Phase.APPROACH, Move.FREE, at(p0, za), {a: "closed"}),
        Waypoint("contact", Phase.CONTACT, Move.LINEAR, at(p0, zc), {a: "closed"}),
        Waypoint("sweep", Phase.MOTION, Move.LINEAR, at(p1, zc), {a: "closed"}),
        Waypoint("retreat", Phase.RETREAT, Move.LINEAR, at(p1, za), {a: "closed"}),
    ]


def grasp_height(action: Action, tool: ToolConfig, p: np.ndarray) -> float:
    """TCP height (m above the table) where the fingers close on a point: ``grasp_depth``
    below it, never below the primitive's contact height."""
    return float(max(action.params.contact_height, float(p[2]) - tool.grasp_depth))


def _pick_place(action: Action, cell: CellConfig, arm: ArmConfig, tool: ToolConfig) -> list[Waypoint]:
    prm = action.params
    pick, place = (np.asarray(p, dtype=np.float64) for p in action.points)
    zp, zq = grasp_height(action, tool, pick), grasp_height(action, tool, place)
    r_pick, r_place = tool_down(_radial(arm, pick)), tool_down(_radial(arm, place))
    a = arm.name

    def at(xy, z, rot) -> dict[str, Pose]:
        return {a: Pose.from_matrix([xy[0], xy[1], _z(cell, z)], rot)}

    return [
        Waypoint("approach", Phase.APPROACH, Move.FREE, at(pick, zp + prm.approach_height, r_pick), {a: "open"}),
        Waypoint("grasp", Phase.CONTACT, Move.LINEAR, at(pick, zp, r_pick), {a: "closed"}),
        Waypoint("lift", Phase.MOTION, Move.LINEAR, at(pick, zp + prm.lift_height, r_pick), {a: "closed"}),
        Waypoint("transfer", Phase.MOTION, Move.FREE, at(place, zq + prm.lift_height, r_place), {a: "closed"}),
        Waypoint("place", Phase.MOTION, Move.LINEAR, at(place, zq, r_place), {a: "open"}),
        Waypoint("retreat", Phase.RETREAT, Move.LINEAR, at(place, zq + prm.approach_height, r_place), {a: "open"}),
    ]


def _fling(action: Action, cell: CellConfig, assignment: dict[int, str], tool: ToolConfig) -> list[Waypoint]:
    prm = action.params
    pts = np.asarray(action.points, dtype=np.float64)
    li = 0 if assignment[0] == cell.arms[0].name else 1
    left, right = cell.arms[0], cell.arms[1]
    pl, pr = pts[li], pts[1 - li]
    zl, zr = grasp_height(action, tool, pl), grasp_height(action, tool, pr)
    rl, rr = tool_down(_radial(left, pl)), tool_down(_radial(right, pr))
    # The cloth sim stretches the grasped pair across x = 0 at y0, which depends on how far
    # the shirt hangs; the longest hang (the lift height) puts it nearest the robots. The arms
    # lift the grasp clear of the table, then swing up into that stretched pose in one joint
    # move (straight up to the lift height would leave the reach of a far grasp).
    w = float(prm.max_grasp_distance)
    y0 = float(np.clip(-0.5 * prm.lift_height - (prm.fling_distance - prm.lay_distance), -0.45, 0.0))
    top = _z(cell, prm.lift_height)
    sl, sr = tool_down([1.0, 0.0]), tool_down([-1.0, 0.0])
    tilt = rot_about([1.0, 0.0, 0.0], FLING_PITCH)
    L, R = left.name, right.name

    def both(pos_l, rot_l, pos_r, rot_r) -> dict[str, Pose]:
        return {L: Pose.from_matrix(pos_l, rot_l), R: Pose.from_matrix(pos_r, rot_r)}

    def grip(state: str) -> dict[str, str]:
        return {L: state, R: state}

    ya, yt, yl = y0, y0 + prm.fling_distance, y0 + prm.fling_distance - prm.lay_distance
    za = prm.approach_height
    return [
        Waypoint("approach", Phase.APPROACH, Move.FREE,
                 both([pl[0], pl[1], _z(cell, zl + za)], rl, [pr[0], pr[1], _z(cell, zr + za)], rr), grip("open")),
        Waypoint("grasp", Phase.CONTACT, Move.LINEAR,
                 both([pl[0], pl[1], _z(cell, zl)], rl, [pr[0], pr[1], _z(cell, zr)], rr), grip("closed")),
        Waypoint("lift", Phase.MOTION, Move.LINEAR,
                 both([pl[0], pl[1], _z(cell, zl + za)], rl, [pr[0], pr[1], _z(cell, zr + za)], rr), grip("closed")),
        Waypoint("stretch", Phase.MOTION, Move.FREE,
                 both([-w / 2, ya, top], sl, [w / 2, ya, top], sr), grip("closed")),
        Waypoint("throw", Phase.MOTION, Move.JOINT,
                 both([-w / 2, yt, top + FLING_RISE], tilt @ sl, [w / 2, yt, top + FLING_RISE], tilt @ sr),
                 grip("closed")),
        Waypoint("lay", Phase.MOTION, Move.LINEAR,
                 both([-w / 2, yl, _z(cell, LAY_HEIGHT)], sl, [w / 2, yl, _z(cell, LAY_HEIGHT)], sr), grip("open")),
        Waypoint("retreat", Phase.RETREAT, Move.LINEAR,
                 both([-w / 2, yl, _z(cell, LAY_HEIGHT + za)], sl, [w / 2, yl, _z(cell, LAY_HEIGHT + za)], sr),
                 grip("open")),
    ]


def primitive_waypoints(action: Action, cell: CellConfig, assignment: dict[int, str]) -> WaypointPlan:
    """The waypoints of ``action`` for one arm assignment (from ``assign_arms``)."""
    kind = action.primitive
    tool = cell.tool_for(kind)
    if kind is PrimitiveKind.FLING:
        if set(assignment.values()) != set(cell.arm_names):
            raise InvalidActionError(f"a fling needs both arms, got the assignment {assignment}")
        wps = _fling(action, cell, assignment, tool)
        roles = {assignment[i]: kind.roles[i] for i in (0, 1)}
        arms = cell.arm_names
    else:
        if assignment[0] != assignment[1]:
            raise InvalidActionError(f"a {kind.value} uses one arm for both points, got {assignment}")
        arm = cell.arm(assignment[0])
        wps = _sweep(action, cell, arm, tool) if kind is PrimitiveKind.SWEEP else _pick_place(action, cell, arm, tool)
        roles = {arm.name: "+".join(kind.roles)}
        arms = (arm.name,)
    return WaypointPlan(action, arms, roles, tool, tuple(wps))
