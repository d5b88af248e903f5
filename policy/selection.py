"""Reward-guided action selection (RAS) with a safety fallback: which candidate runs, and why.

A rule orders the candidates (``argmax``: by reward, best first; ``softmax``: sampled without
replacement with probabilities ∝ exp(r / temperature), by the Gumbel-top-k trick; ``random``:
uniformly; ``first``: proposal order); they are then tried in that order against the safety
check until one passes. The paper's code gave up when the top candidate failed; here the next one
is tried, and the result records every attempt with its reason.

The check is any callable ``check(action) -> (ok, reason)``; an object with ``ok`` and ``reasons``
(such as the safety checker's Verdict) is accepted as its return value too, and kept on the attempt,
so its plan can be executed and its record stored.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hardware.errors import ConfigError
from hardware.primitives import Action
from hardware.tasks import TaskSpec, get_task
from policy.model import Candidates

RULES = ("argmax", "softmax", "random", "first")
SafetyCheck = Callable[[Action], Any]


@dataclass(frozen=True)
class Attempt:
    """One candidate tried: its index, its place in the order (0 = first choice), the check's answer.

    result: what the check returned (e.g. a Verdict with its plan), not part of equality or the record.
    """

    index: int
    rank: int
    ok: bool
    reason: str
    result: Any = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class SelectionResult:
    """The chosen candidate (``index`` None when none passed), the order tried and every attempt.

    reason: one sentence for the operator and the record (which candidate, its rank, and why the
    ones before it were passed over).
    """

    index: int | None
    rule: str
    order: tuple[int, ...]
    attempts: tuple[Attempt, ...]
    reason: str
    temperature: float | None = None
    seed: int | None = None

    @property
    def ok(self) -> bool:
        return self.index is not None

    @property
    def fallback(self) -> bool:
        """True when the first choice failed its check and a later one was taken."""
        return self.index is not None and self.attempts[-1].rank > 0

    @property
    def check_result(self) -> Any:
        """The check's answer for the chosen candidate (its Verdict), or None."""
        return self.attempts[-1].result if self.ok and self.attempts else None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record (the raw check results are left out; the session stores them itself)."""
        return {"index": self.index, "rule": self.rule, "order": list(self.order), "reason": self.reason,
                "temperature": self.temperature, "seed": self.seed,
                "attempts": [{"index": a.index, "rank": a.rank, "ok": a.ok, "reason": a.reason} for a in self.attempts]}


def selection_order(rewards: np.ndarray | None, n: int, rule: str, *, temperature: float = 1.0,
                    rng: np.random.Generator | None = None) -> tuple[int, ...]:
    """The order in which candidates are tried under ``rule`` (ties in argmax: lower index first)."""
    if rule not in RULES:
        raise ConfigError(f"rule must be one of {RULES}, got {rule!r}")
    if rule == "first":
        return tuple(range(n))
    rng = rng or np.random.default_rng(0)
    if rule == "random":
        return tuple(int(i) for i in rng.permutation(n))
    if rewards is None:
        raise ConfigError(f"rule {rule!r} needs rewards")
    r = np.asarray(rewards, dtype=np.float64)
    if r.shape != (n,) or not np.isfinite(r).all():
        raise ValueError(f"rewards must be {n} finite numbers, got shape {r.shape}")
    if rule == "argmax":
        return tuple(int(i) for i in np.argsort(-r, kind="stable"))
    if not temperature > 0:
        raise ConfigError(f"softmax temperature must be positive, got {temperature}")
    # Gumbel-top-k: sorting r/τ + Gumbel noise samples a whole order without replacement from softmax(r/τ).
    keys = r / temperature + rng.gumbel(size=n)
    return tuple(int(i) for i in np.argsort(-keys, kind="stable"))


def selection_rng(seed: int | None) -> np.random.Generator:
    """The generator behind the random and softmax orders of a decision seeded with ``seed``."""
    return np.random.default_rng([0 if seed is None else int(seed), 31])


def softmax_probabilities(rewards: np.ndarray, temperature: float) -> np.ndarray:
    """P(first choice = i) under the softmax rule."""
    z = np.asarray(rewards, dtype=np.float64) / temperature
    e = np.exp(z - z.max())
    return e / e.sum()


def run_check(check: SafetyCheck, action: Action) -> tuple[bool, str, Any]:
    """Normalise a check's answer: (ok, reason) tuple, a bool, or an object with ``ok``/``reasons``."""
    res = check(action)
    if isinstance(res, tuple) and len(res) == 2:
        return bool(res[0]), str(res[1]), res
    if isinstance(res, (bool, np.bool_)):
        return bool(res), "" if res else "refused by the safety check", res
    if hasattr(res, "ok"):
        ok = bool(res.ok)
        if hasattr(res, "summary") and callable(res.summary):
            reason = str(res.summary())
        else:
            reason = "; ".join(str(getattr(r, "message", r)) for r in getattr(res, "reasons", ()))
        return ok, reason or ("safe" if ok else "refused by the safety check"), res
    raise TypeError(f"the safety check returned {type(res).__name__}; expected (ok, reason), a bool, or an object "
                    "with 'ok' and 'reasons'")


def select(candidates: Candidates | np.ndarray, rewards: np.ndarray | None = None, rule: str = "argmax", *,
           check: SafetyCheck | None = None, task: TaskSpec | str | None = None, temperature: float = 1.0,
           seed: int | None = None, max_tries: int | None = None) -> SelectionResult:
    """Order the candidates by ``rule`` and return the first that passes ``check`` (all pass without one).

    A candidate the task refuses as an action (outside its workspace) fails without reaching the check.
    ``task`` is needed only for a bare (n, 2, 3) array. ``max_tries`` caps the checks (None = all n).
    """
    pts = np.asarray(getattr(candidates, "points", candidates), dtype=np.float32)
    if pts.ndim != 3 or pts.shape[1:] != (2, 3) or len(pts) == 0:
        raise ValueError(f"candidates must have shape (n, 2, 3) with n >= 1, got {pts.shape}")
    spec = get_task(candidates.task) if isinstance(candidates, Candidates) else (
        get_task(task) if isinstance(task, str) else task)
    if spec is None:
        raise ValueError("select() needs the task for bare candidate arrays (task=...)")
    n = len(pts)
    order = selection_order(rewards, n, rule, temperature=temperature, rng=selection_rng(seed))
    limit = n if max_tries is None else max(1, min(n, int(max_tries)))
    attempts: list[Attempt] = []
    for rank, i in enumerate(order[:limit]):
        try:
            action = spec.make_action(pts[i])
        except ValueError as exc:
            attempts.append(Attempt(i, rank, False, f"not a valid action for task {spec.name}: {exc}"))
            continue
        if check is None:
            attempts.append(Attempt(i, rank, True, "no safety check given"))
            break
        ok, reason, res = run_check(check, action)
        attempts.append(Attempt(i, rank, ok, reason, res))
        if ok:
            break
    chosen = attempts[-1].index if attempts and attempts[-1].ok else None
    return SelectionResult(chosen, rule, order, tuple(attempts), _reason(rule, chosen, attempts, rewards, limit, n),
                           temperature if rule == "softmax" else None, seed)


def _reason(rule: str, chosen: int | None, attempts: list[Attempt], rewards, limit: int, n: int) -> str:
    what = {"argmax": "highest reward", "softmax": "softmax sample", "random": "random choice",
            "first": "proposal order"}[rule]
    failed = [a for a in attempts if not a.ok]
    before = "; ".join(f"candidate {a.index} (choice {a.rank + 1}) failed: {a.reason}" for a in failed)
    if chosen is None:
        tried = f"all {n}" if limit == n else f"the first {limit} of {n}"
        return f"no candidate passed ({tried} tried by {what}): {before}"
    rank = attempts[-1].rank
    r = "" if rewards is None else f", reward {float(np.asarray(rewards)[chosen]):.4g}"
    head = f"candidate {chosen} ({what}, choice {rank + 1}{r})"
    return head + (f" after {before}" if failed else "")
