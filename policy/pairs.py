"""Stage-2 preference pairs: from one state's ranking annotation to ordered (winner, loser) pairs.

The method (DESIGN §3): every ordered pair within the ranking, ranked × unrankable, and a0 ×
all candidates when a0 is judged better. Pairs come ordered "most distant first" along the sorted
sequence a0 ≻ ranking[0] ≻ … ≻ ranking[-1] ≻ {unrankable}, so a per-state cap keeps the pairs
whose order is least in doubt (the paper: "we prioritize using the more distant sample pairs").

``sessions.datasets.PreferenceState`` satisfies the ``PreferenceState`` protocol here, so the
policy never imports ``sessions``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from hardware.errors import ConfigError, DeformpamError
from policy.data import Trial, TrialKey

#: The loser/winner index that stands for the annotated optimal action a0 (not a candidate).
A0 = -1


class PreferenceError(DeformpamError, ValueError):
    """A preference state whose annotation cannot give pairs (the message names state and field)."""


@runtime_checkable
class RankingLike(Protocol):
    """The fields of ``hardware.annotation.RankingAnnotation`` the pair builder reads."""

    @property
    def n_candidates(self) -> int: ...

    @property
    def ranking(self) -> tuple[int, ...]: ...

    @property
    def unrankable(self) -> tuple[int, ...]: ...

    @property
    def a0(self): ...  # an Action (``.points`` (2, 3)) or an array (2, 3), or None

    @property
    def a0_better(self) -> bool: ...


@runtime_checkable
class PreferenceState(Protocol):
    """One stage-2 state, with the field names of ``sessions.datasets.PreferenceState``.

    points: float32 (P, 3), the object cloud, metres, world frame.
    candidates: float32 (N, 2, 3), the proposed actions the annotation indexes (world frame).
    annotation: ranking best first, unrankable, a0 and whether a0 beats every candidate.
    key: the state's trial (``session_id``, ``trial``); an optional ``split`` ("train" /
    "validation") on every state is used as given.
    """

    @property
    def points(self) -> np.ndarray: ...

    @property
    def candidates(self) -> np.ndarray: ...

    @property
    def annotation(self) -> RankingLike: ...

    @property
    def key(self) -> TrialKey: ...


@dataclass(frozen=True, eq=False)
class PreferenceSample:
    """A plain ``PreferenceState`` (toy data, tests, adapters)."""

    points: np.ndarray
    candidates: np.ndarray
    annotation: RankingLike
    key: Trial = Trial()
    rewards: np.ndarray | None = None
    split: str | None = None


@dataclass(frozen=True)
class Pair:
    """winner ≻ loser. Indices are candidate indices, or ``A0`` (-1) for the annotated a0.

    kind: "ranked" (both in the ranking), "ranked>unrankable", or "a0".
    distance: positions apart in the sorted sequence a0 ≻ ranking ≻ unrankable (None for a0 over
        an unjudged candidate, whose place is unknown).
    """

    winner: int
    loser: int
    kind: str
    distance: int | None


@dataclass(frozen=True)
class PairConfig:
    """How pairs are drawn from one state.

    max_per_state: keep at most this many pairs per state, most distant first (None = all).
    ranked / ranked_vs_unrankable / a0: which of the method's three groups to use.
    """

    max_per_state: int | None = None
    ranked: bool = True
    ranked_vs_unrankable: bool = True
    a0: bool = True

    def __post_init__(self) -> None:
        if self.max_per_state is not None and self.max_per_state < 1:
            raise ConfigError(f"max_per_state must be at least 1 or None, got {self.max_per_state}")


def a0_points(a0) -> np.ndarray | None:
    """a0 as float32 (2, 3): from an ``Action`` (``.points``) or an array; None stays None."""
    if a0 is None:
        return None
    return np.asarray(getattr(a0, "points", a0), dtype=np.float32)


def _check_annotation(ann: RankingLike, n: int | None, where: str) -> tuple[list[int], list[int]]:
    """Re-validate whatever claims to be an annotation (duck types do not run RankingAnnotation's checks)."""
    try:
        count = int(ann.n_candidates)
        ranking = [int(i) for i in ann.ranking]
        unrankable = [int(i) for i in ann.unrankable]
    except (AttributeError, TypeError, ValueError) as exc:
        raise PreferenceError(f"{where}: not a ranking annotation ({exc})") from None
    if n is not None and count != n:
        raise PreferenceError(f"{where}: the annotation is for {count} candidates but the state has {n} "
                              f"(field 'annotation.n_candidates')")
    seen: dict[int, str] = {}
    for field, idx in (("ranking", ranking), ("unrankable", unrankable)):
        for i in idx:
            if not 0 <= i < count:
                raise PreferenceError(f"{where}: field 'annotation.{field}' has candidate index {i}, "
                                      f"outside 0..{count - 1}")
            if i in seen:
                raise PreferenceError(f"{where}: candidate {i} appears twice (in {seen[i]} and {field})")
            seen[i] = field
    if bool(ann.a0_better):
        pts = a0_points(ann.a0)
        if pts is None:
            raise PreferenceError(f"{where}: a0_better is set but a0 is missing (field 'annotation.a0')")
        if pts.shape != (2, 3) or not np.isfinite(pts).all():
            raise PreferenceError(f"{where}: a0 must be finite with shape (2, 3), got {pts.shape} "
                                  f"(field 'annotation.a0')")
    return ranking, unrankable


def preference_pairs(annotation: RankingLike, n_candidates: int | None = None,
                     config: PairConfig | None = None, *, where: str = "annotation") -> tuple[Pair, ...]:
    """All pairs of one annotation, most distant first (ties: better winner first, then better loser).

    ``n_candidates``, when given (the length of the state's candidate array), must match the
    annotation's. Pairs of a0 over unjudged candidates (neither ranked nor unrankable) come last.
    """
    cfg = config or PairConfig()
    ranking, unrankable = _check_annotation(annotation, n_candidates, where)
    count = int(annotation.n_candidates)
    use_a0 = bool(annotation.a0_better) and cfg.a0
    # Positions in the sorted sequence; a0 sits before ranking[0], the unrankable share one place.
    pos = {c: i + 1 for i, c in enumerate(ranking)}
    pos.update({c: len(ranking) + 1 for c in unrankable})
    pos[A0] = 0
    order_u = {c: j for j, c in enumerate(unrankable)}
    keyed: list[tuple[tuple, Pair]] = []

    def add(w: int, lo: int, kind: str) -> None:
        d = pos[lo] - pos[w]
        keyed.append(((-d, pos[w], pos[lo], order_u.get(lo, -1)), Pair(w, lo, kind, d)))

    if cfg.ranked:
        for i, w in enumerate(ranking):
            for lo in ranking[i + 1:]:
                add(w, lo, "ranked")
    if cfg.ranked_vs_unrankable:
        for w in ranking:
            for lo in unrankable:
                add(w, lo, "ranked>unrankable")
    if use_a0:
        for c in (*ranking, *unrankable):
            add(A0, c, "a0")
    keyed.sort(key=lambda kp: kp[0])
    pairs = [p for _, p in keyed]
    if use_a0:
        judged = set(ranking) | set(unrankable)
        pairs += [Pair(A0, c, "a0", None) for c in range(count) if c not in judged]
    if cfg.max_per_state is not None:
        pairs = pairs[: cfg.max_per_state]
    return tuple(pairs)


@dataclass(frozen=True, eq=False)
class StatePairs:
    """One state's validated arrays: candidates (N, 2, 3), a0 (2, 3) or None, pairs (P, 2) indices
    into ``actions`` (the candidates, then a0 at index N)."""

    points: np.ndarray
    actions: np.ndarray
    pairs: np.ndarray
    trial: tuple[str, int]
    split: str | None


def state_pairs(state: PreferenceState, i: int, config: PairConfig | None = None) -> StatePairs:
    """Validate one state and index its pairs into one action array (a0 appended after the candidates)."""
    where = f"preference state {i}"
    pts = np.asarray(state.points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.isfinite(pts).all():
        raise PreferenceError(f"{where}: points must be finite with shape (P, 3), P > 0, got {pts.shape}")
    cands = np.asarray(state.candidates, dtype=np.float32)
    if cands.ndim != 3 or cands.shape[1:] != (2, 3) or not np.isfinite(cands).all():
        raise PreferenceError(f"{where}: candidates must be finite with shape (N, 2, 3), got {cands.shape}")
    pairs = preference_pairs(state.annotation, len(cands), config, where=where)
    n = len(cands)
    acts = cands
    if any(p.winner == A0 for p in pairs):
        acts = np.concatenate([cands, a0_points(state.annotation.a0)[None]], axis=0)
    idx = np.array([[n if p.winner == A0 else p.winner, p.loser] for p in pairs], dtype=np.int64).reshape(-1, 2)
    key = state.key
    return StatePairs(pts, acts, idx, (str(key.session_id), int(key.trial)), getattr(state, "split", None))


def count_pairs(states: Sequence[PreferenceState], config: PairConfig | None = None) -> dict[str, int]:
    """Pairs per group over a dataset (for summaries and the console)."""
    out = {"ranked": 0, "ranked>unrankable": 0, "a0": 0, "states": 0, "states_without_pairs": 0}
    for i, s in enumerate(states):
        pairs = preference_pairs(s.annotation, len(np.asarray(s.candidates)), config, where=f"preference state {i}")
        out["states"] += 1
        out["states_without_pairs"] += not pairs
        for p in pairs:
            out[p.kind] += 1
    return out
