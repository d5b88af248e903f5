"""What each user of the session store needs of it, as protocols: a consumer is typed with the narrowest
one that covers its calls, so what it may do to the store is read from its signature, and a test can
drive it with a stand-in that implements only that.

- ``TrialRecorder``: the step loop (``console.runtime.loop.CellLoop``): open and end trials, record
  steps, log events.
- ``SessionRecorder``: the loop's wiring and headless runs: a ``TrialRecorder`` that also creates the
  session it records into.
- ``TargetSource``: a real cell's metrics, scored against the latest captured target.
- ``StoreReader``: the dataset builders, summaries and exports: sessions, trials, steps and their
  observations, read only.
- ``SessionStore``: all of it (the CLI, the console app, imports); ``sessions.store.SQLiteSessionStore``
  implements it.

Every protocol is ``runtime_checkable`` (``isinstance`` checks that the methods exist, not their
signatures).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from hardware.annotation import RankingAnnotation
from hardware.cloud import PointCloud
from hardware.primitives import Action, PrimitiveKind, PrimitiveParams
from sessions.records import (
    AnnotationKind,
    AnnotationRevision,
    Event,
    Observation,
    ResumePoint,
    SessionInfo,
    SessionMode,
    Stage1Annotation,
    StepKey,
    StepProblem,
    StepRecord,
    StoredStep,
    TargetInfo,
    TrialInfo,
    TrialOutcome,
)

if TYPE_CHECKING:
    from hardware.metrics import Metrics  # slow to import (scipy, POT); records never need it


@runtime_checkable
class SessionLookup(Protocol):
    """Finding sessions: by id, by an id's prefix, or by what and when they recorded."""

    def get_session(self, session_id: str) -> SessionInfo: ...
    def resolve_session_id(self, prefix: str) -> str: ...
    def list_sessions(self, *, task: str | None = None, operator: str | None = None,
                      since: float | datetime | None = None, until: float | datetime | None = None,
                      session_ids: Sequence[str] | None = None) -> list[SessionInfo]: ...


@runtime_checkable
class StoreReader(SessionLookup, Protocol):
    """Reading what was recorded, never writing: training datasets, summaries, exports, the review."""

    root: Path

    def trials(self, session_id: str) -> list[TrialInfo]: ...
    def load_final(self, trial: TrialInfo) -> Observation | None: ...
    def steps(self, session_id: str, trial: int | None = None, load_observation: bool = False,
              problems: list[StepProblem] | None = None) -> Iterator[StoredStep]: ...
    def read_step(self, key: StepKey, load_observation: bool = True) -> StoredStep: ...
    def load_observation(self, step: StoredStep) -> Observation: ...
    def annotation_history(self, key: StepKey, kind: AnnotationKind | str) -> tuple[AnnotationRevision, ...]: ...
    def events(self, session_id: str) -> list[Event]: ...
    def verify(self, session_id: str) -> list[StepProblem]: ...


@runtime_checkable
class TrialRecorder(Protocol):
    """What the step loop writes: trials opened and ended, steps in order, events (stops, faults)."""

    def start_trial(self, session_id: str, *, seed: int | None = None, initial_metrics: Metrics | None = None,
                    started: float | None = None) -> TrialInfo: ...
    def end_trial(self, session_id: str, trial: int, outcome: TrialOutcome | str,
                  ended: float | None = None, final: Observation | None = None) -> TrialInfo: ...
    def record_step(self, session_id: str, step: StepRecord) -> StepKey: ...
    def log_event(self, session_id: str, kind: str, payload: dict | None = None, *, trial: int | None = None,
                  step: int | None = None, time: float | None = None) -> Event: ...


@runtime_checkable
class SessionRecorder(TrialRecorder, Protocol):
    """A ``TrialRecorder`` that also starts the session it records into (the loop's wiring)."""

    def create_session(self, task, mode: SessionMode | str, operator: str, *, cell_hash: str | None = None,
                       policy: dict[str, str] | None = None, code_version: str | None = None, notes: str = "",
                       session_id: str | None = None, created: float | None = None,
                       primitive: PrimitiveKind | None = None, params: PrimitiveParams | None = None) -> SessionInfo: ...


@runtime_checkable
class TargetSource(Protocol):
    """The latest captured target of an object: what a real cell's metrics score against."""

    def latest_target(self, task, object_name: str, load: bool = True) -> TargetInfo | None: ...


@runtime_checkable
class SessionStore(StoreReader, SessionRecorder, TargetSource, Protocol):
    """Where the console records and training reads. One writer per session, many readers."""

    def record_final(self, session_id: str, trial: int, final: Observation,
                     created: float | None = None) -> TrialInfo: ...
    def resume(self, session_id: str) -> ResumePoint: ...
    def annotate(self, key: StepKey, kind: AnnotationKind | str, value, author: str = "",
                 created: float | None = None) -> AnnotationRevision: ...
    def annotate_stage1(self, key: StepKey, value: Stage1Annotation | None, author: str = "") -> AnnotationRevision: ...
    def annotate_ranking(self, key: StepKey, value: RankingAnnotation | None, author: str = "") -> AnnotationRevision: ...
    def add_auxiliary(self, key: StepKey, actions: Sequence[Action], author: str = "") -> AnnotationRevision: ...
    def save_target(self, task, object_name: str, cloud: PointCloud, note: str = "", *,
                    session_id: str | None = None, created: float | None = None) -> TargetInfo: ...
    def targets(self, task, object_name: str | None = None, load: bool = False) -> list[TargetInfo]: ...
    def load_target(self, target: TargetInfo) -> PointCloud: ...
    def close(self) -> None: ...
