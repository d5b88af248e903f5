"""The data ceiling of stage 1: how well a perfect imitation of the annotations would do.

An SL policy that imitated its training data perfectly would execute a random member of
{a0} ∪ auxiliary at every step (it learns their mixture). Running exactly that in the
simulated cell, beside the expert's a0 alone, from the same seeded states, says whether
the annotations can teach the task at all, before any network is trained.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hardware.errors import ConfigError
from hardware.metrics import primary_score
from hardware.sim.base import Expert
from hardware.sim.registry import make_cell, make_expert

RULES = ("a0", "mixture", "auxiliary")


@dataclass(frozen=True)
class CeilingTrial:
    """One trial of a labelling rule.

    final: the task's success metric at the end (the raw metric: IoU or coverage, EMD in metres).
    success: whether the success threshold was reached (the trial stops there, as evaluations do).
    steps: primitives executed; labels: mean number of labels offered per step (a0 included).
    """

    seed: int
    final: float
    success: bool
    steps: int
    labels: float


def run_rule(task_name: str, seed: int, rule: str, *, expert: Expert | None = None, k: int = 9,
             max_steps: int | None = None) -> CeilingTrial:
    """One trial from ``seed`` executing, at every step, the expert's a0 (``"a0"``), a uniformly random
    member of {a0} ∪ auxiliary (``"mixture"``) or a random auxiliary action (``"auxiliary"``, a0 when
    there is none)."""
    if rule not in RULES:
        raise ConfigError(f"unknown rule {rule!r}; known: {', '.join(RULES)}")
    cell = make_cell(task_name, seed)
    task = cell.task
    expert = expert if expert is not None else make_expert(task_name)
    rng = np.random.default_rng([seed, 424242])
    steps = task.max_steps if max_steps is None else max_steps
    with_emd = task.success_metric == "emd"
    m = cell.metrics(with_emd=with_emd)
    labels = []
    done = 0
    while done < steps and not cell.is_success(m):
        ann = expert.annotate(cell, k=0 if rule == "a0" else k, rng=rng)
        options = [ann.a0, *ann.auxiliary] if rule == "mixture" else list(ann.auxiliary) or [ann.a0]
        labels.append(1 + len(ann.auxiliary))
        action = ann.a0 if rule == "a0" else options[int(rng.integers(len(options)))]
        m = cell.step(action, with_emd=with_emd).metrics
        done += 1
    final = float(m.get(task.success_metric))
    return CeilingTrial(seed, final, cell.is_success(m), done, float(np.mean(labels)) if labels else 0.0)


def run_ceiling(task_name: str, seeds: list[int], rules: tuple[str, ...] = ("a0", "mixture"), *,
                expert: Expert | None = None, k: int = 9,
                on_trial: Callable[[str, CeilingTrial], None] | None = None) -> dict[str, list[CeilingTrial]]:
    """Every rule from every seed: {rule: [trial per seed]}."""
    out: dict[str, list[CeilingTrial]] = {}
    for rule in rules:
        out[rule] = []
        for s in seeds:
            tr = run_rule(task_name, s, rule, expert=expert, k=k)
            out[rule].append(tr)
            if on_trial:
                on_trial(rule, tr)
    return out


def label_gains(task_name: str, seed: int, expert: Expert, k: int = 9, steps: int = 5) -> list[tuple[float, ...]]:
    """One-step gains of a0 and of each auxiliary label along the expert's own trajectory (for reports)."""
    from hardware.sim.vetted import lookahead_gain

    cell = make_cell(task_name, seed)
    rng = np.random.default_rng([seed, 99])
    out = []
    for _ in range(steps):
        ann = expert.annotate(cell, k=k, rng=rng)
        base = primary_score(cell.metrics(with_emd=cell.task.success_metric == "emd"), cell.task)
        out.append(ann.gains or tuple(lookahead_gain(cell, a, base) for a in (ann.a0, *ann.auxiliary)))
        cell.step(ann.a0, with_emd=False)
        if cell.is_success():
            break
    return out
