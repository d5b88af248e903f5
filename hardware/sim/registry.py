"""Build a simulated cell or its expert by task name."""

from __future__ import annotations

from typing import TYPE_CHECKING

from hardware.sim.base import Expert, SimCell
from hardware.tasks import get_task

if TYPE_CHECKING:
    from hardware.sim.vetted import LookaheadPool


def make_cell(task_name: str, seed: int, **object_kwargs) -> SimCell:
    """A fresh cell of ``task_name`` with a seeded random initial state."""
    task = get_task(task_name)
    if task.name == "granular":
        from hardware.sim.granular import GranularPile as cls
    elif task.name == "rope":
        from hardware.sim.rope import Rope as cls
    else:
        from hardware.sim.cloth import TShirt as cls
    return SimCell(task, cls.random(task, seed, **object_kwargs), seed)


def make_expert(task_name: str, vetted: bool = True, pool: LookaheadPool | None = None) -> Expert:
    """The task's scripted expert. ``vetted`` (default): its auxiliary actions are the good alternatives
    that one-step lookahead confirms (``hardware.sim.vetted``); False: the expert's raw ranked list.
    ``pool``: a ``hardware.sim.vetted.LookaheadPool`` that runs the vetting's lookaheads side by side."""
    inner = _raw_expert(task_name)
    if not vetted:
        return inner
    from hardware.safety.checker import feasible  # deferred: the checker loads pybullet and OMPL
    from hardware.sim.vetted import VettedExpert

    task = get_task(task_name)
    # Fling labels must be executable by the two arms (the raw T-shirt expert's a0 failed the full
    # safety check in at least 9 of 40 crumpled states, on arm-arm distance): check them, as a person would.
    return VettedExpert(inner, feasible=feasible(task) if task.min_grasp_separation > 0 else None, pool=pool)


def _raw_expert(task_name: str) -> Expert:
    task = get_task(task_name)
    if task.name == "granular":
        from hardware.sim.granular_expert import GranularExpert as cls
    elif task.name == "rope":
        from hardware.sim.rope_expert import RopeExpert as cls
    else:
        from hardware.sim.cloth_expert import TShirtExpert as cls
    return cls(task)
