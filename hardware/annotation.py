"""The operator's stage-2 judgement of one state's candidates, as data.

Produced by the console (a person) or by the simulated cell's lookahead oracle;
consumed by the preference-pair builder and the session store. Malformed
annotations are refused here, once, so nothing downstream has to re-check.
"""

from __future__ import annotations

from dataclasses import dataclass

from hardware.primitives import Action


@dataclass(frozen=True)
class RankingAnnotation:
    """Judgement of ``n_candidates`` candidates of one state.

    a0: the optimal action the operator annotated (None only when not given).
    ranking: candidate indices, best first (rankable ones).
    unrankable: candidate indices set aside (no progress, worse, failed).
    a0_better: whether a0 is judged better than every candidate.
    """

    n_candidates: int
    ranking: tuple[int, ...]
    unrankable: tuple[int, ...]
    a0: Action | None = None
    a0_better: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "ranking", tuple(int(i) for i in self.ranking))
        object.__setattr__(self, "unrankable", tuple(int(i) for i in self.unrankable))
        seen: dict[int, str] = {}
        for where, idx in (("ranking", self.ranking), ("unrankable", self.unrankable)):
            for i in idx:
                if not 0 <= i < self.n_candidates:
                    raise ValueError(f"{where} has candidate index {i}, outside 0..{self.n_candidates - 1}")
                if i in seen:
                    raise ValueError(f"candidate {i} appears twice (in {seen[i]} and {where})")
                seen[i] = where
        if self.a0_better and self.a0 is None:
            raise ValueError("a0_better is set but no a0 action was annotated")

    @property
    def unjudged(self) -> tuple[int, ...]:
        """Candidates neither ranked nor set aside."""
        judged = set(self.ranking) | set(self.unrankable)
        return tuple(i for i in range(self.n_candidates) if i not in judged)
