"""A checked plan as the viewer draws it: the tool's path and the arms at the start, as arrays.

A ``Plan`` is joint rows; the operator needs to see where the tool goes and where the arms
stand. ``PlanSketcher`` turns a plan into a ``PlanSketch`` (forward kinematics of every row)
with its own PyBullet DIRECT world, made once and reused, so drawing never touches the
checker's world (whose cached configuration the checker relies on) and never opens a client
per frame. A sketch is computed once per verdict and then is plain data in ``ViewerState``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True, eq=False)
class PlanSketch:
    """What the viewer draws for one candidate's checked plan (metres, world frame).

    arms: the arms that move in the plan, in the cell's order.
    tool_paths: per arm in ``arms``, float32 (K, 3): the tool centre point along the plan, at
        every row and between rows (drivers move joints linearly between rows, so a free move's
        tool path curves between them).
    start_links: per arm in ``arms``, float32 (L, 3): base, each joint's link origin, the hand
        and the TCP at the plan's first row, a chain to draw as connected segments.
    duration: the plan's length in seconds. segments: its segment labels, in order.
    """

    arms: tuple[str, ...]
    tool_paths: tuple[np.ndarray, ...]
    start_links: tuple[np.ndarray, ...]
    duration: float = 0.0
    segments: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("arms", tuple(str(a) for a in self.arms))
        for name in ("tool_paths", "start_links"):
            arrays = []
            for p in getattr(self, name):
                a = np.array(p, dtype=np.float32)
                if a.ndim != 2 or a.shape[1] != 3 or len(a) < 1 or not np.isfinite(a).all():
                    raise ValueError(f"{name} entries must be finite (K, 3) arrays, got shape {a.shape}")
                a.setflags(write=False)
                arrays.append(a)
            if len(arrays) != len(self.arms):
                raise ValueError(f"{name} needs one entry per arm ({len(self.arms)}), got {len(arrays)}")
            set_(name, tuple(arrays))
        set_("duration", float(self.duration))
        set_("segments", tuple(str(s) for s in self.segments))

    def path_segments(self, arm: int) -> np.ndarray:
        """The tool path of ``arms[arm]`` as line segments (K-1, 2, 3) float32."""
        p = self.tool_paths[arm]
        return np.stack([p[:-1], p[1:]], axis=1) if len(p) > 1 else np.zeros((0, 2, 3), np.float32)

    def link_segments(self, arm: int) -> np.ndarray:
        """The arm's chain at the start as line segments (L-1, 2, 3) float32."""
        p = self.start_links[arm]
        return np.stack([p[:-1], p[1:]], axis=1) if len(p) > 1 else np.zeros((0, 2, 3), np.float32)


JOINT_STEP = 0.05  # rad: the largest joint change between two drawn samples
MAX_SAMPLES = 600  # a drawing, not a certificate: long plans get coarser steps


def densify(rows: np.ndarray, step: float = JOINT_STEP, max_samples: int = MAX_SAMPLES) -> np.ndarray:
    """Plan rows (T, J) with samples added on the straight joint-space moves between them, so no
    joint changes by more than ``step`` between samples (coarser when that would exceed
    ``max_samples``); every original row is kept."""
    q = np.asarray(rows, dtype=np.float64)
    if len(q) < 2:
        return q.copy()
    jump = np.abs(np.diff(q, axis=0)).max(axis=1)
    parts = np.maximum(1, np.ceil(jump / step)).astype(int)
    budget = max(max_samples - 1, len(parts))
    if parts.sum() > budget:
        parts = np.maximum(1, np.floor(parts * budget / parts.sum())).astype(int)
    out = [q[0:1]]
    for k, m in enumerate(parts):
        f = (np.arange(1, m + 1) / m)[:, None]
        out.append(q[k] + f * (q[k + 1] - q[k]))
    return np.concatenate(out)


class PlanSketcher:
    """Forward kinematics of plans in one private PyBullet world, built on first use.

    cell: the cell the plans were checked in (default: the shipped cell file). Close it
    (or use it as a context manager) to free the PyBullet client.
    """

    def __init__(self, cell: Any = None) -> None:
        self._cell = cell
        self._world: Any = None

    @property
    def world(self) -> Any:
        if self._world is None:
            from hardware.cell import load_cell  # PyBullet loads only when a plan is drawn
            from hardware.safety.world import CellWorld

            self._world = CellWorld(self._cell if self._cell is not None else load_cell())
        return self._world

    def sketch(self, plan: Any) -> PlanSketch:
        """The sketch of ``plan`` (a ``hardware.safety.Plan``, or an ok ``Verdict`` holding one)."""
        plan = getattr(plan, "plan", plan)
        if plan is None:
            raise ValueError("no plan to sketch: the verdict was not ok")
        from hardware.safety._pybullet import pb

        w = self.world
        index = {a.name: a.index for a in w.arms}
        moving = [a for a in plan.arms if a in plan.moving_arms()] or list(plan.arms)
        tool = w.cell.tools.get(plan.tool)
        if tool is not None:
            w.set_tool(tool, arms=tuple(index[a] for a in plan.tool_arms if a in index))
        order = [w.arms[index[plan.arms[k]]].index for k in range(len(plan.arms))]
        rows = densify(np.asarray(plan.positions, dtype=np.float64))

        def world_q(row: np.ndarray) -> np.ndarray:
            """The plan's arm order mapped onto the world's (the same cell: normally identical)."""
            q = w.home.copy()
            for k, wi in enumerate(order):
                q[7 * wi:7 * wi + 7] = row[7 * k:7 * k + 7]
            return q

        paths = {a: np.zeros((len(rows), 3)) for a in moving}
        for r, row in enumerate(rows):
            w.set(world_q(row))
            for a in moving:
                paths[a][r] = w.tcp_pose(index[a])[0]
        w.set(world_q(rows[0]))
        links = []
        for a in moving:
            arm = w.arms[index[a]]
            chain = [np.asarray(arm.cfg.base_xyz, dtype=np.float64)]  # PyBullet's base position is its COM
            for j in (*arm.joints, arm.ee):
                chain.append(np.asarray(pb.getLinkState(arm.body, j, computeForwardKinematics=True,
                                                        physicsClientId=w.cid)[4]))
            chain.append(w.tcp_pose(index[a])[0])
            links.append(np.stack(chain))
        return PlanSketch(
            arms=tuple(moving), tool_paths=tuple(paths[a] for a in moving), start_links=tuple(links),
            duration=float(plan.duration), segments=tuple(s.label for s in plan.segments),
        )

    def close(self) -> None:
        if self._world is not None:
            self._world.close()
            self._world = None

    def __enter__(self) -> PlanSketcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
