"""Speed figures of the hardware layer, for ``deformpam bench safety`` and docs/BENCHMARKS.md.

``bench_safety()`` returns medians, in milliseconds, measured side by side in one process:

* ``check_ms``: checking one action whose straight joint moves are safe (the common case:
  seeded reachable actions of every task that the checker accepts without planning);
* ``check_planned_ms``: checking one action when a straight move collides and OMPL plans
  around it (the arms start where a stop left them: a straight move home would fold the
  wrist into the forearm or drag the fingers along the table);
* ``segment_ms``: segmenting one FakeCamera frame (every task, distractors and noise on).
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from hardware.cell import CellConfig, load_cell
from hardware.primitives import Action
from hardware.tasks import TASKS


def random_action(task, rng: np.random.Generator) -> Action:
    """One of ``task``'s primitives with both points uniform in its workspace, just above the table (some
    the cell can execute, some not: what the safety benchmarks check)."""
    lo, hi = np.array(task.workspace.lo), np.array(task.workspace.hi)
    pts = rng.uniform(lo, hi, (2, 3))
    pts[:, 2] = rng.uniform(0.0, 0.02, 2)
    return Action(task.primitive, pts, task.params)


def _accepted_actions(checker, task, n: int, seed: int) -> list[Action]:
    rng = np.random.default_rng(seed)
    out: list[Action] = []
    for _ in range(50 * n):
        if len(out) >= n:
            break
        a = random_action(task, rng)
        v = checker.check(a)
        if v.ok and not v.planned:
            out.append(a)
    return out


def planning_starts(checker, arm: int, n: int, seed: int = 0, tries: int = 4000,
                    target: np.ndarray | None = None) -> list[np.ndarray]:
    """Seeded start configurations (14,) of one arm, safe themselves, from which the straight
    joint move to ``target`` (default: home) is not: where the planner has to work."""
    from hardware.safety.checker import _Fail

    w = checker.world
    rng = np.random.default_rng(seed)
    found: list[np.ndarray] = []
    for _ in range(tries):
        if len(found) >= n:
            break
        q = w.home.copy()
        q[7 * arm:7 * arm + 7] = rng.uniform(checker.lower[7 * arm:7 * arm + 7], checker.upper[7 * arm:7 * arm + 7])
        if checker._config_problems(q, (arm,), "", contact=False):
            continue
        try:
            goal = w.home.copy() if target is None else np.asarray(target, dtype=np.float64)
            checker._certify_rows([q, goal], (arm,), "home", contact=False)
        except _Fail:
            found.append(q)
    return found


def bench_safety(repeats: int = 10, seed: int = 0, cell: CellConfig | None = None,
                 tasks: tuple[str, ...] = tuple(TASKS)) -> dict[str, float | int]:
    """Median check / planned-check / segmentation times (ms), see the module docstring."""
    from hardware.safety.checker import SafetyChecker
    from hardware.segmentation import Open3DSegmenter
    from hardware.sim.camera import FakeCamera
    from hardware.sim.registry import make_cell

    cell = cell or load_cell()
    per_task = max(1, repeats // len(tasks))
    check_ms: list[float] = []
    planned_ms: list[float] = []
    segment_ms: list[float] = []
    for name in tasks:
        task = TASKS[name]
        checker = SafetyChecker(cell, task=task)
        actions = _accepted_actions(checker, task, per_task, seed)
        for a in actions:
            t = time.perf_counter()
            checker.check(a)
            check_ms.append((time.perf_counter() - t) * 1e3)
        # Planning needed: the same actions, started where a stop left the assigned arm.
        for i, a in enumerate(actions):
            v = checker.check(a)
            arm = checker.cell.arm_names.index(v.arms[0])
            seg = next(s for s in v.plan.segments if s.label == "approach")
            approach = v.plan.positions[seg.stop]
            for q in planning_starts(checker, arm, 1, seed=seed + 101 * i, target=approach):
                t = time.perf_counter()
                v2 = checker.check(a, start=q)
                dt = (time.perf_counter() - t) * 1e3
                if v2.ok and v2.planned:
                    planned_ms.append(dt)
        seg = Open3DSegmenter(task, cell)
        for k in range(per_task):
            sim = make_cell(name, seed + k)
            with FakeCamera(sim, cell.camera.spec, seed=seed + k) as cam:
                frame = cam.capture()
            seg.segment(frame)  # warm (open3d import, ray cache)
            t = time.perf_counter()
            seg.segment(frame)
            segment_ms.append((time.perf_counter() - t) * 1e3)
        checker.close()

    def med(v: list[float]) -> float:
        return round(statistics.median(v), 2) if v else float("nan")

    return {"check_ms": med(check_ms), "check_planned_ms": med(planned_ms), "segment_ms": med(segment_ms),
            "n_check": len(check_ms), "n_planned": len(planned_ms), "n_segment": len(segment_ms)}
