"""The lookahead oracle: the simulated stand-in for the operator's stage-2 ranking.

It simulates every candidate from a clone of the current state and ranks them by the
change of the task's success metric; the expert's own proposals, judged the same way,
give a0. A person ranks by eye; the oracle ranks by what would actually happen.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hardware.annotation import RankingAnnotation
from hardware.metrics import primary_score
from hardware.primitives import Action
from hardware.sim.base import Expert, SimCell


@dataclass(frozen=True)
class LookaheadResult:
    """The annotation plus the evidence behind it (gains in the task's primary metric)."""

    annotation: RankingAnnotation
    gains: tuple[float, ...]  # per candidate; NaN for a candidate that failed
    failures: dict[int, str]  # candidate index → why it could not be simulated
    a0_gain: float


class LookaheadAnnotator:
    """Ranks candidates by simulated progress; those that make less than ``min_progress`` are unrankable."""

    def __init__(self, expert: Expert, min_progress: float = 0.005, k_expert: int = 9):
        self.expert = expert
        self.min_progress = min_progress
        self.k_expert = k_expert

    def _gain(self, cell: SimCell, base: float, action: Action) -> float:
        trial = cell.clone()
        step = trial.step(action, with_emd=cell.task.success_metric == "emd")
        return primary_score(step.metrics, cell.task) - base

    def annotate(self, cell: SimCell, candidates: list[Action], rng: np.random.Generator | None = None) -> LookaheadResult:
        task = cell.task
        base = primary_score(cell.metrics(with_emd=task.success_metric == "emd"), task)
        gains: list[float] = []
        failures: dict[int, str] = {}
        for i, cand in enumerate(candidates):
            try:
                gains.append(self._gain(cell, base, cand))
            except ValueError as exc:  # invalid for this task (off the table, wrong primitive)
                gains.append(float("nan"))
                failures[i] = str(exc)
        good = [i for i, g in enumerate(gains) if np.isfinite(g) and g >= self.min_progress]
        ranking = tuple(sorted(good, key=lambda i: (-gains[i], i)))
        unrankable = tuple(i for i in range(len(candidates)) if i not in ranking)
        expert = self.expert.annotate(cell, k=self.k_expert, rng=rng)
        options = [expert.a0, *expert.auxiliary]
        # A vetted expert has simulated its options from this very state already.
        option_gains = (list(expert.gains) if expert.gains is not None and len(expert.gains) == len(options)
                        else [self._gain(cell, base, a) for a in options])
        best = int(np.argmax(option_gains))
        a0, a0_gain = options[best], option_gains[best]
        best_cand = max((gains[i] for i in ranking), default=-np.inf)
        ann = RankingAnnotation(
            n_candidates=len(candidates), ranking=ranking, unrankable=unrankable, a0=a0, a0_better=a0_gain > best_cand
        )
        return LookaheadResult(ann, tuple(gains), failures, float(a0_gain))
