"""The OMPL planner's budget is counted in validity checks, not seconds (issue 13): a slow machine
gets the same answer as a fast one, and an impossible query stops at its budget and says so."""

from __future__ import annotations

import time

import numpy as np

from hardware.cell import PlannerConfig
from hardware.safety.planner import JointPlanner

LOWER, UPPER = np.zeros(14), np.ones(14)
COLS = np.array([0, 1])


def wall(q: np.ndarray) -> bool:
    """A wall across x = 0.5 with a gap at the top (y > 0.9)."""
    return not (0.4 < q[0] < 0.6 and q[1] < 0.9)


def query(valid, **cfg):
    planner = JointPlanner(PlannerConfig(**cfg), LOWER, UPPER)
    qa, qb = np.full(14, 0.1), np.full(14, 0.1)
    qb[0] = 0.9
    return planner, planner.plan(qa, qb, COLS, valid)


def test_a_slow_checker_finds_the_same_kind_of_path_within_the_check_budget():
    def slow(q):
        time.sleep(0.002)  # ~10x the real checker's cost: with the former 2 s limit, ~1000 checks in all
        return wall(q)

    planner, path = query(slow, max_checks=5000)
    assert path is not None and planner.last_calls <= 5000
    assert all(wall(row[:2]) for row in path)  # every row of the path is valid
    assert path[0][0] == 0.1 and path[-1][0] == 0.9
    assert planner.stop_reason.startswith("found after")


def test_an_impossible_query_stops_at_its_budget_and_says_so():
    planner, path = query(lambda q: not (0.4 < q[0] < 0.6), max_checks=3000)  # no gap: no path
    assert path is None
    assert planner.last_calls >= 3000
    assert planner.stop_reason == "its budget of 3000 validity checks is spent"


def test_the_hang_guard_stops_a_query_and_says_so():
    planner, path = query(lambda q: not (0.4 < q[0] < 0.6), max_checks=10**9, time_limit=0.3)
    assert path is None and "hang guard" in planner.stop_reason
