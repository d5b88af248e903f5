"""Is a joint reading a configuration the arms can be in?

One test, shared by the robot drivers (every reading) and the safety checker (every start),
so that both refuse the same states with the same words: a wrong number of values, a value
that is not a finite number, or a joint beyond its limit by more than a small tolerance (a
broken encoder, a calibration fault, or a reading from another robot). Every comparison is
written so that NaN fails it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

LIMIT_TOLERANCE = 0.01  # rad a reading may lie beyond a URDF limit (encoder noise at a hard stop)


@dataclass(frozen=True)
class JointProblem:
    """One reason a reading is not a configuration. joint: "arm/joint" (None when the reading
    as a whole is wrong, e.g. its length); value: the joint's reading (rad) when known."""

    joint: str | None
    value: float | None
    message: str

    @property
    def arm(self) -> str | None:
        return self.joint.split("/")[0] if self.joint else None


def joint_state_problems(q, names: Sequence[str], lower: np.ndarray | None = None, upper: np.ndarray | None = None,
                         what: str = "joint reading", tolerance: float = LIMIT_TOLERANCE) -> tuple[JointProblem, ...]:
    """Every problem of reading ``q`` for joints ``names`` (limits ``lower``/``upper`` in rad,
    skipped when None); () when it is a valid configuration."""
    n = len(names)
    try:
        arr = np.asarray(q, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return (JointProblem(None, None, f"the {what} is not a list of numbers ({type(q).__name__}): "
                             "no plan can start there"),)
    if arr.size != n:
        return (JointProblem(None, None, f"the {what} has {arr.size} values, the cell has {n} joints "
                             f"({names[0]} … {names[-1]}): no plan can start there"),)
    out = [JointProblem(names[i], float(arr[i]), f"the {what}'s joint {names[i]} reads {arr[i]}: not a finite "
                        "angle, so no plan can start there") for i in np.flatnonzero(~np.isfinite(arr))]
    if lower is not None and upper is not None:
        lo, hi = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
        inside = (arr >= lo - tolerance) & (arr <= hi + tolerance)  # False for NaN
        for i in np.flatnonzero(~inside & np.isfinite(arr)):
            off = float(lo[i] - arr[i] if arr[i] < lo[i] else arr[i] - hi[i])
            out.append(JointProblem(names[i], float(arr[i]), f"the {what}'s joint {names[i]} reads {arr[i]:+.4f} rad, "
                                    f"{off:.4f} rad beyond its limits [{lo[i]:+.4f}, {hi[i]:+.4f}] (tolerance "
                                    f"{tolerance} rad): the arm cannot be there (an encoder or calibration fault?), "
                                    "so no plan can start there"))
    return tuple(out)
