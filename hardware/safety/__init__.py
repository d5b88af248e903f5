"""Safety checking and planning (PyBullet DIRECT + OMPL): the gate in front of every motion.

Public API: ``SafetyChecker`` (``check(action) -> Verdict``, ``plan_home``, ``recheck``),
``Verdict``, ``CheckFailure``, ``Timings``, ``Plan``, ``PlanSegment`` and ``verify_plan``.
Only ``SafetyChecker`` makes a ``Plan``; robots execute nothing else.
"""

from hardware.safety.checker import RecheckReport, SafetyChecker
from hardware.safety.types import CheckFailure, Plan, PlanSegment, Timings, Verdict, verify_plan

__all__ = ["CheckFailure", "Plan", "PlanSegment", "RecheckReport", "SafetyChecker", "Timings", "Verdict",
           "verify_plan"]
