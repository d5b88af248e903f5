"""Cheap geometric refusals before any PyBullet work, each with a reason a person can act on.

The full check (IK, certification, planning) is the authority on safety; this layer only
refuses early what geometry alone shows cannot pass, so a candidate that could never run
costs microseconds instead of an IK search, and the operator reads why at once.
"""

from __future__ import annotations

import numpy as np

from hardware.primitives import Action, PrimitiveKind
from hardware.safety.types import CheckFailure
from hardware.tasks import TaskSpec


def precheck(action: Action, task: TaskSpec) -> tuple[CheckFailure, ...]:
    """Geometric reasons why ``action`` cannot pass the full check in the task's cell; () if none."""
    out: list[CheckFailure] = []
    if action.primitive is PrimitiveKind.FLING and task.min_grasp_separation > 0:
        d = float(np.linalg.norm(np.asarray(action.points[0, :2]) - np.asarray(action.points[1, :2])))
        need = task.min_grasp_separation
        if not d >= need:  # NaN fails
            out.append(CheckFailure(
                "grasp_separation",
                f"fling grasps are {100 * d:.1f} cm apart on the table; the two hands need at least "
                f"{100 * need:.0f} cm between them", distance=d, limit=need))
    return tuple(out)
