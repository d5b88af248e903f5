"""The operator's judgement of one proposal's candidates, as one frozen value with pure transitions.

A ``Judgement`` holds what the operator has said about the ``n`` candidates of the current proposal:
the ranking (best first), the candidates set aside as unrankable, whether the ranking is open, the
optimal action a0 and whether it beats every candidate, the auxiliary good actions (guided mode) and
the safety checks made so far. Every transition returns a new value or raises ``Refusal`` with the
reason the operator reads; the value it was called on never changes. The Textual console
(``console.tui``) keeps one for the current proposal and the viewer's ``ViewerState`` derives its
ranking rules from one (``console.viewer``), so the rules exist once. This module imports nothing of
the console, so both can use it (docs/decisions/0070-one-judgement-value.md).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from hardware.errors import DeformpamError

if TYPE_CHECKING:
    from sessions import SafetyRecord


class Refusal(DeformpamError, ValueError):
    """An operator action that is refused: a repeated rank, an unknown candidate, a third pick point ...

    reason: the operator-facing text (also ``str(refusal)``). candidate: the candidate the refusal is
    about (None: the state refuses the action whatever the candidate), so a key that applies to another
    candidate can be shown greyed rather than hidden. Whoever catches it leaves its state unchanged."""

    def __init__(self, reason: str, candidate: int | None = None):
        super().__init__(reason)
        self.reason = reason
        self.candidate = candidate


def _frozen_checks(checks: Mapping[int, Any]) -> Mapping[int, Any]:
    return MappingProxyType({int(i): rec for i, rec in dict(checks).items()})


@dataclass(frozen=True, eq=False)
class Judgement:
    """What the operator has judged of ``n`` candidates (indices 0..n-1).

    ranking: candidate indices ranked so far, best first. unrankable: indices set aside.
    open: the ranking takes more ranks (it closes when every candidate is judged or the rest is set
        aside, and opens again on undo).
    a0: the annotated optimal action, or None. The judgement does not look inside it: the console keeps
        a ``hardware.primitives.Action`` (validated against the task before ``set_a0``), the viewer
        its float32 (2, 3) points.
    a0_better: a0 is judged better than every candidate (needs a0).
    aux: candidates marked as auxiliary good actions (guided mode), in the order marked.
    checks: the latest safety check per candidate (``sessions.SafetyRecord``, read for ``.ok`` and
        ``.reasons``), a read-only mapping.

    Not compared by value (eq=False): a0 may be an array; compare the fields.
    """

    n: int = 0
    ranking: tuple[int, ...] = ()
    unrankable: tuple[int, ...] = ()
    open: bool = False
    a0: Any = None
    a0_better: bool = False
    aux: tuple[int, ...] = ()
    checks: Mapping[int, SafetyRecord] = field(default_factory=dict)

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        n = int(self.n)
        if n < 0:
            raise ValueError(f"n must be >= 0, got {self.n}")
        set_("n", n)
        for name in ("ranking", "unrankable", "aux"):
            set_(name, tuple(int(i) for i in getattr(self, name)))
        seen: dict[int, str] = {}
        for where, idx in (("ranking", self.ranking), ("unrankable", self.unrankable)):
            for i in idx:
                if not 0 <= i < n:
                    raise ValueError(f"{where} has candidate index {i}, outside 0..{n - 1}")
                if i in seen:
                    raise ValueError(f"candidate {i} appears twice (in {seen[i]} and {where})")
                seen[i] = where
        if len(set(self.aux)) != len(self.aux) or any(not 0 <= i < n for i in self.aux):
            raise ValueError(f"aux must hold distinct candidate indices in 0..{n - 1}, got {self.aux}")
        set_("open", bool(self.open))
        set_("a0_better", bool(self.a0_better))
        if self.a0_better and self.a0 is None:
            raise ValueError("a0_better is set but there is no a0")
        checks = _frozen_checks(self.checks)
        if any(not 0 <= i < n for i in checks):
            raise ValueError(f"checks has a candidate index outside 0..{n - 1}: {sorted(checks)}")
        set_("checks", checks)

    @classmethod
    def cleared(cls, n: int = 0, ranking: bool = False) -> Judgement:
        """Nothing judged yet of a new proposal's ``n`` candidates; ``ranking`` opens the ranking at once
        (the console's ranking mode) when there is something to rank."""
        return cls(n=n, open=ranking and n > 0)

    # ----- queries ----------------------------------------------------------------------------
    @property
    def ranking_done(self) -> bool:
        """Every candidate is either ranked or set aside."""
        return self.n > 0 and len(self.ranking) + len(self.unrankable) == self.n

    @property
    def unjudged(self) -> tuple[int, ...]:
        """Candidates neither ranked nor set aside, in index order."""
        judged = {*self.ranking, *self.unrankable}
        return tuple(i for i in range(self.n) if i not in judged)

    def rank_of(self, i: int) -> int | None:
        """Candidate ``i``'s place in the ranking, 1 = best; None when it is not ranked."""
        return self.ranking.index(i) + 1 if i in self.ranking else None

    def is_aux(self, i: int) -> bool:
        return i in self.aux

    def check_of(self, i: int) -> SafetyRecord | None:
        """The latest safety check of candidate ``i``, or None when it was not checked."""
        return self.checks.get(i)

    @property
    def can_undo(self) -> bool:
        """Whether ``undo_rank`` has something to undo."""
        return bool(self.ranking) or (bool(self.unrankable) and not self.open)

    def finished(self) -> Judgement:
        """The judgement as it is recorded now: every candidate not ranked set aside, the ranking closed
        (a query, never refused: a complete ranking, or none at all, finishes as it is)."""
        return self._replace(unrankable=(*self.unrankable, *self.unjudged), open=False)

    # ----- transitions (pure: each returns a new Judgement or raises Refusal) --------------------
    def _replace(self, **changes: Any) -> Judgement:
        return dataclasses.replace(self, **changes)

    def _candidate(self, i: int) -> int:
        """``i`` as a candidate index of this proposal, else refused."""
        i = int(i)
        if not 0 <= i < self.n:
            if self.n == 0:
                raise Refusal(f"there is no candidate {i}: there are no candidates", candidate=i)
            raise Refusal(f"there is no candidate {i}: candidates are 0..{self.n - 1}", candidate=i)
        return i

    def start_ranking(self) -> Judgement:
        """Begin a fresh ranking (a0 and the rest stay): ranks are then appended, best first."""
        if self.n == 0:
            raise Refusal("there are no candidates to rank")
        return self._replace(ranking=(), unrankable=(), open=True)

    def rank(self, i: int) -> Judgement:
        """Append candidate ``i`` to the ranking; ranking the last one closes it. A repeat, a candidate set
        aside, an unknown index, or a closed ranking is refused."""
        if not self.open:
            raise Refusal("not ranking now: every candidate is ranked or set aside" if self.ranking_done
                          else "not ranking now: start a ranking first")
        i = self._candidate(i)
        if i in self.ranking:
            raise Refusal(f"candidate {i} is already ranked #{self.rank_of(i)}", candidate=i)
        if i in self.unrankable:
            raise Refusal(f"candidate {i} is set aside as unrankable; undo first", candidate=i)
        ranking = (*self.ranking, i)
        return self._replace(ranking=ranking, open=len(ranking) + len(self.unrankable) < self.n)

    def rest_unrankable(self) -> Judgement:
        """Set every candidate not ranked yet aside as unrankable; this closes the ranking."""
        if not self.open:
            raise Refusal("not ranking now: start a ranking first")
        return self.finished()

    def undo_rank(self) -> Judgement:
        """Undo the last ranking step: the 'rest unrankable' one first, else the last rank (the ranking
        opens again either way)."""
        if self.unrankable and not self.open:
            return self._replace(unrankable=(), open=True)
        if not self.ranking:
            raise Refusal("nothing to undo: no candidate is ranked yet")
        return self._replace(ranking=self.ranking[:-1], open=True)

    def with_ranking(self, ranking: tuple[int, ...] | list[int]) -> Judgement:
        """The ranking given whole (the viewer's clicks, adopted by the console): open while candidates
        are left, nothing set aside. Refused when it repeats a candidate or names an unknown one."""
        order = tuple(self._candidate(i) for i in ranking)
        for k, i in enumerate(order):
            if i in order[:k]:
                raise Refusal(f"candidate {i} is already ranked #{order.index(i) + 1}", candidate=i)
        return self._replace(ranking=order, unrankable=(), open=len(order) < self.n)

    def toggle_aux(self, i: int) -> Judgement:
        """Mark candidate ``i`` as an auxiliary good action, or unmark it."""
        i = self._candidate(i)
        aux = tuple(j for j in self.aux if j != i) if i in self.aux else (*self.aux, i)
        return self._replace(aux=aux)

    def set_a0(self, action: Any) -> Judgement:
        """Annotate the optimal action a0 (validated by the caller, who knows the task); None clears it,
        and with it the judgement that it is better."""
        if action is None:
            return self._replace(a0=None, a0_better=False)
        return self._replace(a0=action)

    def toggle_a0_better(self) -> Judgement:
        """Judge a0 better than every candidate, or no longer; refused without a0."""
        if self.a0 is None:
            raise Refusal("there is no a0 to judge: annotate a0 first")
        return self._replace(a0_better=not self.a0_better)

    def with_check(self, i: int, record: SafetyRecord) -> Judgement:
        """Keep ``record`` as candidate ``i``'s latest safety check."""
        i = self._candidate(i)
        return self._replace(checks={**self.checks, i: record})
