"""Training datasets built from recorded sessions: plain frozen dataclasses of numpy arrays.

``policy`` cannot import ``sessions`` (layering), so these types carry only numpy arrays and
``hardware`` vocabulary; training reads them through a protocol of its own that matches the
field names (``points``, ``a0``, ``auxiliary``; ``candidates``, ``annotation``).

The train/validation split is by trial (every state of a trial falls on the same side, so a
validation score never sees a near-duplicate of a training state) and deterministic: trials are
ordered by a hash of (seed, session id, trial index) and the first ones are held out.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import datetime

import numpy as np

from hardware.annotation import RankingAnnotation
from hardware.primitives import PrimitiveKind
from sessions.codec import actions_array
from sessions.errors import BlobError, InvalidRecordError
from sessions.protocols import StoreReader
from sessions.records import UNUSABLE_OUTCOMES, StepKey, StepProblem, StoredStep

TRAIN = "train"
VALIDATION = "validation"


@dataclass(frozen=True)
class Selection:
    """Which recorded states a dataset draws from. ``since`` inclusive, ``until`` exclusive, on the
    session's creation time (Unix seconds or datetimes; naive datetimes are local time).
    ``include_discarded``: also draw from trials the operator ended as re-recorded or discarded (left out
    by default: the operator said they are not data; they stay in the store, marked)."""

    task: str
    sessions: tuple[str, ...] | None = None
    since: float | datetime | None = None
    until: float | datetime | None = None
    operator: str | None = None
    include_discarded: bool = False

    def __post_init__(self) -> None:
        if not self.task:
            raise InvalidRecordError("a dataset selection needs a task (datasets are per task)")
        if self.sessions is not None:
            object.__setattr__(self, "sessions", tuple(self.sessions))


@dataclass(frozen=True, eq=False)
class SLState:
    """One state's stage-1 label.

    points: float32 (P, 3), metres, world frame (the policy normalises).
    a0: float32 (2, 3), the optimal action's two points.
    auxiliary: float32 (K, 2, 3), K >= 0 further good actions.
    a0_source: "stage1" (the stage-1 a0) or "ranking" (a stage-2 a0, for the SL+SL baseline).
    split: "train" or "validation".
    """

    key: StepKey
    points: np.ndarray
    a0: np.ndarray
    auxiliary: np.ndarray
    a0_source: str
    split: str


@dataclass(frozen=True, eq=False)
class PreferenceState:
    """One state's stage-2 judgement (the preference pairs are built from it by the policy).

    points: float32 (P, 3), metres, world frame.
    candidates: float32 (N, 2, 3), the proposed actions the annotation indexes.
    annotation: ranking best first, unrankable set, a0 and whether a0 beats every candidate.
    rewards: float32 (N,) recorded by the scorer of the time, or None.
    """

    key: StepKey
    points: np.ndarray
    candidates: np.ndarray
    annotation: RankingAnnotation
    rewards: np.ndarray | None
    split: str


@dataclass(frozen=True, eq=False)
class _Dataset:
    task: str
    primitive: PrimitiveKind | None
    selection: Selection
    validation_fraction: float
    split_seed: int
    skipped: tuple[StepProblem, ...]
    states: tuple = ()

    def __len__(self) -> int:
        return len(self.states)

    @property
    def train(self) -> tuple:
        return tuple(s for s in self.states if s.split == TRAIN)

    @property
    def validation(self) -> tuple:
        return tuple(s for s in self.states if s.split == VALIDATION)

    @property
    def trials(self) -> tuple[tuple[str, int], ...]:
        return tuple(dict.fromkeys((s.key.session_id, s.key.trial) for s in self.states))


@dataclass(frozen=True, eq=False)
class SLDataset(_Dataset):
    """Stage-1 data of one task: (cloud, a0, auxiliary actions) per state.

    skipped: labelled states left out because their data could not be read (missing blob, ...).
    """

    states: tuple[SLState, ...] = ()


@dataclass(frozen=True, eq=False)
class PreferenceDataset(_Dataset):
    """Stage-2 data of one task: (cloud, candidates, RankingAnnotation) per state."""

    states: tuple[PreferenceState, ...] = ()


def split_trials(trials: Iterable[tuple[str, int]], validation_fraction: float, seed: int = 0) -> frozenset[tuple[str, int]]:
    """The held-out trials: ``round(fraction * n)`` of them (at least one when 0 < fraction and n >= 2,
    never all when fraction < 1), chosen by hash order, so the same trials give the same split."""
    if not 0.0 <= validation_fraction <= 1.0:
        raise InvalidRecordError(f"validation_fraction must be in [0, 1], got {validation_fraction}")
    uniq = sorted(set(trials))
    n = len(uniq)
    k = round(validation_fraction * n)
    if validation_fraction > 0 and n >= 2:
        k = max(k, 1)
    if validation_fraction < 1:
        k = min(k, max(n - 1, 0))

    def h(t: tuple[str, int]) -> str:
        return hashlib.sha256(f"{seed}:{t[0]}:{t[1]}".encode()).hexdigest()

    return frozenset(sorted(uniq, key=h)[:k])


def _selected_steps(store: StoreReader, sel: Selection, problems: list[StepProblem]):
    infos = store.list_sessions(task=sel.task, operator=sel.operator, since=sel.since, until=sel.until,
                                session_ids=sel.sessions)
    if sel.sessions is not None:
        found = {i.id for i in infos}
        for sid in sel.sessions:
            if sid not in found:
                store.get_session(sid)  # raises "no session" for a typo; else it is another task's
                raise InvalidRecordError(f"session {sid} is not a '{sel.task}' session (or outside the dates/operator)")
    for info in infos:
        unusable = set() if sel.include_discarded else {
            t.index for t in store.trials(info.id) if t.outcome in UNUSABLE_OUTCOMES}
        for st in store.steps(info.id, load_observation=False, problems=problems):
            if st.key.trial not in unusable:
                yield st


def _load_points(store: StoreReader, step: StoredStep, problems: list[StepProblem]) -> np.ndarray | None:
    try:
        return store.load_observation(step).cloud.points
    except BlobError as exc:
        problems.append(StepProblem(step.key, str(exc), str(store.root / step.blob)))
        return None


def _primitive(store: StoreReader, sel: Selection) -> PrimitiveKind | None:
    infos = store.list_sessions(task=sel.task, session_ids=sel.sessions)
    return infos[0].primitive if infos else None


def build_sl_dataset(store: StoreReader, selection: Selection, *, validation_fraction: float = 0.1,
                     split_seed: int = 0, use_ranking_a0: bool = False) -> SLDataset:
    """Every selected state with a stage-1 a0 (latest revision). With ``use_ranking_a0`` a state that
    has only a stage-2 a0 contributes it too (no auxiliary actions): the SL+SL baseline's data."""
    problems: list[StepProblem] = []
    picked: list[tuple[StoredStep, np.ndarray, np.ndarray, str]] = []
    for st in _selected_steps(store, selection, problems):
        r = st.record
        if r.stage1 is not None and r.stage1.a0 is not None:
            picked.append((st, r.stage1.a0.points, actions_array(r.stage1.auxiliary), "stage1"))
        elif use_ranking_a0 and r.ranking is not None and r.ranking.a0 is not None:
            picked.append((st, r.ranking.a0.points, np.zeros((0, 2, 3), np.float32), "ranking"))
    val = split_trials(((s.key.session_id, s.key.trial) for s, *_ in picked), validation_fraction, split_seed)
    states = []
    for st, a0, aux, src in picked:
        pts = _load_points(store, st, problems)
        if pts is None:
            continue
        split = VALIDATION if (st.key.session_id, st.key.trial) in val else TRAIN
        states.append(SLState(st.key, pts, np.array(a0, np.float32), aux, src, split))
    return SLDataset(selection.task, _primitive(store, selection), selection, validation_fraction, split_seed,
                     tuple(problems), tuple(states))


def build_preference_dataset(store: StoreReader, selection: Selection, *, validation_fraction: float = 0.1,
                             split_seed: int = 0) -> PreferenceDataset:
    """Every selected state whose latest ranking annotation is not retracted."""
    problems: list[StepProblem] = []
    picked = [st for st in _selected_steps(store, selection, problems) if st.record.ranking is not None]
    val = split_trials(((s.key.session_id, s.key.trial) for s in picked), validation_fraction, split_seed)
    states = []
    for st in picked:
        pts = _load_points(store, st, problems)
        if pts is None:
            continue
        r = st.record
        rewards = None if r.rewards is None else np.asarray(r.rewards, np.float32)
        split = VALIDATION if (st.key.session_id, st.key.trial) in val else TRAIN
        states.append(PreferenceState(st.key, pts, actions_array(r.candidates), r.ranking, rewards, split))
    return PreferenceDataset(selection.task, _primitive(store, selection), selection, validation_fraction, split_seed,
                             tuple(problems), tuple(states))

