"""OMPL joint-space planning around obstacles (RRTConnect), for free moves that collide.

The planner only proposes: its validity checker is the checker's own PyBullet clearance
test with a margin added, and the simplified path it returns is certified again by the
checker (every straight piece, with the motion bound), so OMPL's discrete motion checks
never decide safety on their own. ompl 2.x (nanobind) API: states come from
``space.allocState()`` and are indexed; a plain Python function is the validity checker.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable

import numpy as np

from hardware.cell import PlannerConfig

_SEEDED = False


def _ompl():
    """Import OMPL on first use (it costs ~0.3 s) and silence its INFO chatter."""
    global _SEEDED
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    if not _SEEDED:
        ou.setLogLevel(ou.LOG_ERROR)
        _SEEDED = True
    return ob, og, ou


def seed_ompl(seed: int) -> None:
    """Seed OMPL's global RNG; OMPL allows this only before its first planner exists."""
    _, _, ou = _ompl()
    with contextlib.suppress(Exception):  # OMPL refuses after its first RNG: keep going unseeded
        ou.RNG.setSeed(int(seed))


class JointPlanner:
    """RRTConnect between two configurations of the moving joints, the rest held fixed.

    lower / upper: (14,) joint bounds already shrunk by the cell's margin. ``plan`` returns
    the simplified path as (K, 14) rows including both ends, or None.
    """

    def __init__(self, cfg: PlannerConfig, lower: np.ndarray, upper: np.ndarray):
        self.cfg = cfg
        self.lower = np.asarray(lower, dtype=np.float64)
        self.upper = np.asarray(upper, dtype=np.float64)
        self.last_ms = 0.0
        self.last_calls = 0
        self.stop_reason = ""
        seed_ompl(cfg.seed)

    def plan(self, qa: np.ndarray, qb: np.ndarray, columns: np.ndarray,
             valid: Callable[[np.ndarray], bool], time_limit: float | None = None) -> np.ndarray | None:
        ob, og, _ = _ompl()
        t0 = time.perf_counter()
        cols = np.asarray(columns, dtype=np.int64)
        n = len(cols)
        space = ob.RealVectorStateSpace(n)
        bounds = ob.RealVectorBounds(n)
        for i, c in enumerate(cols):
            bounds.setLow(i, float(self.lower[c]))
            bounds.setHigh(i, float(self.upper[c]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        base = np.asarray(qa, dtype=np.float64).copy()
        calls = [0]

        def full(state) -> np.ndarray:
            q = base.copy()
            q[cols] = [state[i] for i in range(n)]
            return q

        def check(state) -> bool:
            calls[0] += 1
            return bool(valid(full(state)))

        ss.setStateValidityChecker(check)
        si = ss.getSpaceInformation()
        # ~0.05 rad between motion checks: the checker certifies the result exactly anyway.
        si.setStateValidityCheckingResolution(min(0.05, 0.05 / max(space.getMaximumExtent(), 1e-9)))
        start, goal = space.allocState(), space.allocState()
        for i, c in enumerate(cols):
            start[i] = float(qa[c])
            goal[i] = float(qb[c])
        ss.setStartAndGoalStates(start, goal)
        ss.setPlanner(og.RRTConnect(si))
        # The budget is validity checks (PlannerConfig.max_checks), so the answer does not depend on how
        # busy the machine is; the wall-clock limit only guards against a hang.
        budget = int(self.cfg.max_checks)
        hang = t0 + float(time_limit or self.cfg.time_limit)
        solved = ss.solve(ob.PlannerTerminationCondition(
            lambda: calls[0] >= budget or time.perf_counter() > hang))
        path = None
        if solved and ss.haveExactSolutionPath():
            ss.simplifySolution(0.05)
            sol = ss.getSolutionPath()
            rows = [full(sol.getState(k)) for k in range(sol.getStateCount())]
            rows[0], rows[-1] = np.asarray(qa, dtype=np.float64), np.asarray(qb, dtype=np.float64)
            path = np.array(rows)
        self.last_ms = (time.perf_counter() - t0) * 1e3
        self.last_calls = calls[0]
        if path is not None:
            self.stop_reason = f"found after {calls[0]} validity checks"
        elif calls[0] >= budget:
            self.stop_reason = f"its budget of {budget} validity checks is spent"
        elif time.perf_counter() > hang:
            self.stop_reason = (f"the {float(time_limit or self.cfg.time_limit):g} s hang guard stopped it "
                                f"after {calls[0]} validity checks")
        else:
            self.stop_reason = f"it gave up after {calls[0]} validity checks"
        return path
