"""Run a scripted expert in the simulated cell: the stage-1 data source and the demo."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hardware.sim.registry import make_cell, make_expert
from hardware.topdown import save_topdown


@dataclass
class Rollout:
    """One trial: metrics per step (index 0 = the initial state), actions taken, pictures written."""

    task: str
    seed: int
    metrics: list[dict[str, float]] = field(default_factory=list)
    actions: list[dict] = field(default_factory=list)
    images: list[Path] = field(default_factory=list)
    sim_seconds: list[float] = field(default_factory=list)
    success_step: int | None = None

    def to_json(self) -> dict:
        return {
            "task": self.task,
            "seed": self.seed,
            "success_step": self.success_step,
            "steps": [{"step": i, **m} for i, m in enumerate(self.metrics)],
            "actions": self.actions,
            "sim_seconds": self.sim_seconds,
        }


def run_expert(
    task_name: str,
    seed: int,
    steps: int | None = None,
    out_dir: str | Path | None = None,
    stop_on_success: bool = False,
    on_step: Callable[[int, dict[str, float]], None] | None = None,
) -> Rollout:
    """Run the task's expert for ``steps`` primitives (default: the task's max steps).

    With ``out_dir``: a top-down PNG per step (state over target, the action drawn)
    and ``metrics.json``.
    """
    cell = make_cell(task_name, seed)
    expert = make_expert(task_name)
    rng = np.random.default_rng(seed + 1_000_003)
    steps = cell.task.max_steps if steps is None else steps
    out = Path(out_dir) if out_dir is not None else None
    ro = Rollout(task_name, seed)
    m = cell.metrics()
    ro.metrics.append(m.to_dict())
    if out is not None:
        ro.images.append(save_topdown(out / "step_000.png", cell.obj.object_points(), cell.task,
                                      title=f"{task_name} seed {seed}: initial", metrics=m))
    if on_step:
        on_step(0, m.to_dict())
    for i in range(1, steps + 1):
        ann = expert.annotate(cell, k=0, rng=rng)
        st = cell.step(ann.a0)
        ro.metrics.append(st.metrics.to_dict())
        ro.actions.append(ann.a0.to_dict())
        ro.sim_seconds.append(st.elapsed_s)
        if out is not None:
            ro.images.append(save_topdown(out / f"step_{i:03d}.png", cell.obj.object_points(), cell.task,
                                          title=f"{task_name} seed {seed}: after step {i}", metrics=st.metrics,
                                          action=ann.a0))
        if on_step:
            on_step(i, st.metrics.to_dict())
        if ro.success_step is None and cell.is_success(st.metrics):
            ro.success_step = i
            if stop_on_success:
                break
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps(ro.to_json(), indent=2))
    return ro


def time_primitives(task_name: str, n_steps: int = 10, seed: int = 0) -> list[float]:
    """Wall seconds of the physics of ``n_steps`` expert primitives from one seeded state."""
    cell = make_cell(task_name, seed)
    expert = make_expert(task_name)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_steps):
        a = expert.annotate(cell, k=0, rng=rng).a0
        t0 = time.perf_counter()
        cell.obj.apply(cell.task.validate_action(a))
        out.append(time.perf_counter() - t0)
        cell.steps_taken += 1
    return out
