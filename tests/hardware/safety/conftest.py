"""Shared, seeded fixtures: one checker per task (building one loads PyBullet, ~1 s)."""

from __future__ import annotations

import pytest

from hardware.cell import load_cell
from hardware.safety import SafetyChecker


@pytest.fixture(scope="session")
def cell():
    return load_cell()


@pytest.fixture(scope="session")
def checkers(cell):
    made: dict[str, SafetyChecker] = {}

    def get(task: str) -> SafetyChecker:
        if task not in made:
            made[task] = SafetyChecker(cell, task=task)
        return made[task]

    yield get
    for c in made.values():
        c.close()
