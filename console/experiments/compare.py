"""Two evaluation sessions side by side, trial by trial: is B better than A beyond the noise?

Trials are paired by their initial state's seed (an evaluation from the same first seed starts every
trial from the same state), so the spread between initial states cancels. What a result needs before it
counts (the brief): seeds the training never saw, and an interval.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hardware.errors import UsageError
from hardware.tasks import get_task


@dataclass(frozen=True)
class Comparison:
    """B − A on the pairs; ``half`` is the 95 % Student-t half-width (nan with fewer than two pairs)."""

    task: str
    metric: str
    lower_is_better: bool
    session_a: str
    session_b: str
    seeds: tuple[int, ...]
    final_a: tuple[float, ...]
    final_b: tuple[float, ...]
    diff: float
    half: float
    b_better: int
    a_better: int
    success_a: int
    success_b: int
    unpaired_a: int
    unpaired_b: int

    @property
    def verdict(self) -> str:
        if not math.isfinite(self.half):
            return "too few pairs for an interval"
        if abs(self.diff) <= self.half:
            return "no difference beyond the noise (the interval includes zero)"
        b_wins = (self.diff < 0) if self.lower_is_better else (self.diff > 0)
        return f"{'B' if b_wins else 'A'} is better (the interval excludes zero)"

    def to_json(self) -> dict:
        return {"task": self.task, "metric": self.metric, "lower_is_better": self.lower_is_better,
                "a": self.session_a, "b": self.session_b, "pairs": len(self.seeds), "seeds": list(self.seeds),
                "final_a": list(self.final_a), "final_b": list(self.final_b), "b_minus_a": self.diff,
                "ci95": self.half, "b_better": self.b_better, "a_better": self.a_better,
                "success_a": self.success_a, "success_b": self.success_b,
                "unpaired": {"a": self.unpaired_a, "b": self.unpaired_b}, "verdict": self.verdict}


def _finals(summary, metric: str) -> dict[int, tuple[float, bool]]:
    """seed -> (final metric, success) for the trials that have a seed and a metric."""
    out: dict[int, tuple[float, bool]] = {}
    for t in summary.trials:
        m = t.final or t.initial  # a trial whose steps executed nothing ends where it began
        if t.seed is None or m is None or m.get(metric) is None:
            continue
        out.setdefault(int(t.seed), (float(m[metric]), t.outcome == "success"))
    return out


def compare_sessions(store, a: str, b: str, metric: str | None = None) -> Comparison:
    """Pair the trials of sessions ``a`` and ``b`` (ids or unique prefixes) by seed and compare their final
    ``metric`` (default: the task's success metric)."""
    from console.experiments.stats import paired_ci
    from sessions.summary import summarize

    ia, ib = store.resolve_session_id(a), store.resolve_session_id(b)
    sa, sb = summarize(store, ia), summarize(store, ib)
    if sa.info.task != sb.info.task:
        raise UsageError(f"session {ia} is task {sa.info.task!r} and {ib} is {sb.info.task!r}: compare one task")
    task = get_task(sa.info.task)
    metric = metric or task.success_metric
    fa, fb = _finals(sa, metric), _finals(sb, metric)
    seeds = tuple(sorted(set(fa) & set(fb)))
    if not seeds:
        raise UsageError(f"sessions {ia} and {ib} share no trial seed: evaluate both from the same first seed "
                         "(`deformpam run --headless --mode autonomous --trials N --seed S ...`)")
    xa, xb = [fa[s][0] for s in seeds], [fb[s][0] for s in seeds]
    diff, half, _ = paired_ci(xb, xa)
    lower = metric == "emd"
    b_better = sum((y < x) if lower else (y > x) for x, y in zip(xa, xb, strict=True))
    a_better = sum((x < y) if lower else (x > y) for x, y in zip(xa, xb, strict=True))
    return Comparison(task.name, metric, lower, ia, ib, seeds, tuple(xa), tuple(xb), diff, half, b_better, a_better,
                      sum(fa[s][1] for s in seeds), sum(fb[s][1] for s in seeds),
                      len(set(fa) - set(seeds)), len(set(fb) - set(seeds)))
