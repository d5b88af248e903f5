"""Counts over recorded sessions: decisions, annotation coverage, metrics per trial.

What ``deformpam sessions show`` and ``stats`` print; computed from the records alone (no blob is
read unless ``check_blobs``), so a summary of a large store stays quick.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from sessions.codec import metrics_to_json
from sessions.protocols import StoreReader
from sessions.records import DecisionKind, SessionInfo, StepProblem


@dataclass(frozen=True)
class Coverage:
    """How many states carry each label (latest revisions): a0 (stage-1 or stage-2), auxiliary actions, a ranking."""

    states: int = 0
    with_a0: int = 0
    with_auxiliary: int = 0
    auxiliary_actions: int = 0
    with_ranking: int = 0

    def __add__(self, other: Coverage) -> Coverage:
        return Coverage(*(a + b for a, b in zip(self.as_tuple(), other.as_tuple(), strict=True)))

    def as_tuple(self) -> tuple[int, ...]:
        return (self.states, self.with_a0, self.with_auxiliary, self.auxiliary_actions, self.with_ranking)

    def to_json(self) -> dict:
        return dict(zip(("states", "with_a0", "with_auxiliary", "auxiliary_actions", "with_ranking"), self.as_tuple(),
                        strict=True))


@dataclass(frozen=True)
class TrialSummary:
    """One trial: steps, outcome, metrics before the first and after the last step (dicts or None), and the
    point count of its final observation (None: none recorded)."""

    index: int
    seed: int | None
    steps: int
    outcome: str | None
    initial: dict | None
    final: dict | None
    final_points: int | None = None

    def to_json(self) -> dict:
        return {"trial": self.index, "seed": self.seed, "steps": self.steps, "outcome": self.outcome,
                "initial_metrics": self.initial, "final_metrics": self.final,
                "final_observation_points": self.final_points}


@dataclass(frozen=True)
class SessionSummary:
    info: SessionInfo
    steps: int
    decisions: dict[str, int]
    coverage: Coverage
    trials: tuple[TrialSummary, ...]
    problems: tuple[StepProblem, ...] = field(default=())

    def to_json(self) -> dict:
        i = self.info
        return {
            "id": i.id, "task": i.task, "mode": i.mode.value, "operator": i.operator, "created": i.created,
            "cell_hash": i.cell_hash, "policy": i.policy, "code_version": i.code_version, "notes": i.notes,
            "steps": self.steps, "decisions": self.decisions, "coverage": self.coverage.to_json(),
            "trials": [t.to_json() for t in self.trials], "problems": [str(p) for p in self.problems],
        }


def summarize(store: StoreReader, session_id: str, check_blobs: bool = False) -> SessionSummary:
    """One session's counts; ``check_blobs`` also reads every blob and reports the unreadable ones."""
    info = store.get_session(session_id)
    problems: list[StepProblem] = []
    decisions: Counter[str] = Counter({k.value: 0 for k in DecisionKind})
    cov = Coverage()
    per_trial: dict[int, list] = {}
    for st in store.steps(session_id, load_observation=check_blobs, problems=problems):
        r = st.record
        decisions[r.decision.kind.value] += 1
        has_a0 = (r.stage1 is not None and r.stage1.a0 is not None) or (r.ranking is not None and r.ranking.a0 is not None)
        n_aux = len(r.stage1.auxiliary) if r.stage1 is not None else 0
        cov = cov + Coverage(1, int(has_a0), int(n_aux > 0), n_aux, int(r.ranking is not None))
        per_trial.setdefault(st.key.trial, []).append(r)
    trials = []
    for tr in store.trials(session_id):
        recs = per_trial.get(tr.index, [])
        final = next((r.metrics_after for r in reversed(recs) if r.metrics_after is not None), None)
        trials.append(TrialSummary(tr.index, tr.seed, len(recs), None if tr.outcome is None else tr.outcome.value,
                                   metrics_to_json(tr.initial_metrics), metrics_to_json(final),
                                   None if tr.final is None else tr.final.n_points))
    return SessionSummary(info, sum(decisions.values()), dict(decisions), cov, tuple(trials), tuple(problems))


@dataclass(frozen=True)
class TaskStats:
    """Totals of one task over the selected sessions."""

    task: str
    sessions: int
    trials: int
    steps: int
    decisions: dict[str, int]
    coverage: Coverage
    successes: int

    def to_json(self) -> dict:
        return {"task": self.task, "sessions": self.sessions, "trials": self.trials, "steps": self.steps,
                "decisions": self.decisions, "coverage": self.coverage.to_json(), "successes": self.successes}


def stats(store: StoreReader, *, task: str | None = None, operator: str | None = None) -> list[TaskStats]:
    """Per-task totals, tasks in name order."""
    by_task: dict[str, list[SessionSummary]] = {}
    for info in store.list_sessions(task=task, operator=operator):
        by_task.setdefault(info.task, []).append(summarize(store, info.id))
    out = []
    for name in sorted(by_task):
        sums = by_task[name]
        dec: Counter[str] = Counter()
        cov = Coverage()
        for s in sums:
            dec.update(s.decisions)
            cov = cov + s.coverage
        out.append(TaskStats(name, len(sums), sum(len(s.trials) for s in sums), sum(s.steps for s in sums),
                             {k.value: dec.get(k.value, 0) for k in DecisionKind}, cov,
                             sum(t.outcome == "success" for s in sums for t in s.trials)))
    return out
