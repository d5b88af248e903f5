"""Cheap geometric refusals before any PyBullet work, each with a reason a person can act on.

The full check (IK, certification, planning) is the authority on safety; this layer only
refuses early what geometry alone shows cannot pass, so a candidate that could never run
costs microseconds instead of an IK search, and the operator reads why at once.
"""

from __future__ import annotations

from hardware.primitives import Action, PrimitiveKind
from hardware.safety.types import CheckFailure
from hardware.tasks import TaskSpec


def precheck(action: Action, task: TaskSpec) -> tuple[CheckFailure, ...]:
    """Geometric reasons why ``action`` cannot pass the full check in the task's cell; () if none."""
    out: list[CheckFailure] = []
    if action.primitive is PrimitiveKind.FLING and task.min_grasp_separation > 0:
        dx = abs(float(action.points[0, 0]) - float(action.points[1, 0]))
        need = task.min_grasp_separation
        if dx < need:
            out.append(CheckFailure(
                "grasp_separation",
                f"fling grasps are {100 * dx:.1f} cm apart along the arms' axis (x); the two hands need at least "
                f"{100 * need:.0f} cm", distance=dx, limit=need))
    return tuple(out)


def feasible(task: TaskSpec):
    """A predicate for labels and candidates: True when ``precheck`` finds nothing."""
    return lambda action: not precheck(action, task)
