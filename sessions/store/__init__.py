"""The session store: ``SQLiteSessionStore``, a facade over focused parts, and ``open_store``.

Layout under the root (default ``./data/sessions``, or ``$DEFORMPAM_SESSIONS``)::

    sessions.db                         SQLite, WAL, foreign keys on: every record but the observations
    blobs/<session>/tTTTT-sSSSS.npz     one observation per step (cloud, optionally the RGB-D frame)
    blobs/<session>/tTTTT-final.npz     a trial's final observation (after its last step; schema 3)
    targets/<task>/<object>/<stamp>.npz one captured target cloud per row of the ``targets`` table
    locks/<session>.lock                held (flock) by the session's writer while it records

Crash safety: a step's blob is written to a temporary name, fsynced and renamed before the
step's transaction commits (``synchronous=FULL``), so a killed process loses at most the step
in flight and ``resume`` says where to continue. One writer per session at a time (its lock);
any number of readers (WAL). A writable open marks the open trials of writers that died
``interrupted`` (see ``sessions.integrity``); ``check`` / ``repair`` do the full scan.

The parts, each over the one shared ``StoreCore`` (connection, transactions, locks, paths):
``store.catalog`` (sessions), ``store.recording`` (trials, steps, their observations),
``store.annotations``, ``store.journal`` (events), ``store.target_shelf`` (captured targets) and
``store.recovery`` (crash recovery, check, repair). Every public method of the store is one of
theirs; what each consumer needs is a narrow protocol of ``sessions.protocols``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from datetime import datetime
from pathlib import Path

from hardware.annotation import RankingAnnotation
from hardware.cloud import PointCloud
from hardware.primitives import Action, PrimitiveKind, PrimitiveParams
from sessions import codec
from sessions.integrity import IntegrityReport, Interruption, RepairReport
from sessions.protocols import SessionStore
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
from sessions.store.annotations import Annotations
from sessions.store.catalog import SessionCatalog, check_session_id
from sessions.store.core import DB_NAME, DEFAULT_ROOT, ENV_VAR, StoreCore, default_root
from sessions.store.journal import Journal
from sessions.store.recording import Recording
from sessions.store.recovery import Recovery
from sessions.store.schema import SCHEMA_VERSION
from sessions.store.targets import TargetShelf

__all__ = [
    "DB_NAME", "DEFAULT_ROOT", "ENV_VAR", "SCHEMA_VERSION", "SQLiteSessionStore", "SessionStore",
    "check_session_id", "default_root", "file_sha256", "open_store",
]


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 of a file (the cell file a session ran with is recorded by this hash)."""
    return codec.sha256(Path(path).read_bytes())


class SQLiteSessionStore:
    """The embedded default: SQLite for records, compressed .npz files for observations.

    ``create=False`` refuses a root without a store (for commands that only read).
    ``read_only=True`` opens the database read-only and never writes (no schema, no migration):
    what list / show / export use, so a store on read-only media can still be read.

    A facade: the work is done by its parts (attributes ``catalog``, ``recording``, ``annotations``,
    ``journal``, ``target_shelf``, ``recovery``, all over ``core``); its methods only hand on.
    """

    def __init__(self, root: str | os.PathLike | None = None, *, create: bool = True, read_only: bool = False):
        self.core = StoreCore(root, create=create, read_only=read_only)
        self.catalog = SessionCatalog(self.core)
        self.recording = Recording(self.core, self.catalog)
        self.annotations = Annotations(self.core, self.catalog)
        self.journal = Journal(self.core, self.catalog)
        self.target_shelf = TargetShelf(self.core, self.catalog)
        self.recovery = Recovery(self.core)
        if not read_only:
            try:
                self.recovery.recover_at_open()
            except BaseException:
                self.core.conn.close()
                raise

    # --- the store itself --------------------------------------------------------------------------

    @property
    def root(self) -> Path:
        return self.core.root

    @property
    def db_path(self) -> Path:
        return self.core.db_path

    @property
    def read_only(self) -> bool:
        return self.core.read_only

    @property
    def schema_version(self) -> int:
        return self.core.schema_version

    @property
    def interrupted(self) -> tuple[Interruption, ...]:
        """Dead writers' trials that this open marked ``interrupted``."""
        return self.recovery.interrupted

    def close(self) -> None:
        """Close the database and let go of the sessions this store writes: a clean release, so a
        trial left open here stays open for ``resume`` (a writer that dies instead is interrupted)."""
        self.core.close()

    def __enter__(self) -> SQLiteSessionStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- sessions: store.catalog -------------------------------------------------------------------

    def create_session(self, task, mode: SessionMode | str, operator: str, *, cell_hash: str | None = None,
                       policy: dict[str, str] | None = None, code_version: str | None = None, notes: str = "",
                       session_id: str | None = None, created: float | None = None,
                       primitive: PrimitiveKind | None = None, params: PrimitiveParams | None = None) -> SessionInfo:
        return self.catalog.create_session(task, mode, operator, cell_hash=cell_hash, policy=policy,
                                           code_version=code_version, notes=notes, session_id=session_id,
                                           created=created, primitive=primitive, params=params)

    def get_session(self, session_id: str) -> SessionInfo:
        return self.catalog.get_session(session_id)

    def resolve_session_id(self, prefix: str) -> str:
        return self.catalog.resolve_session_id(prefix)

    def list_sessions(self, *, task: str | None = None, operator: str | None = None,
                      since: float | datetime | None = None, until: float | datetime | None = None,
                      session_ids: Sequence[str] | None = None) -> list[SessionInfo]:
        return self.catalog.list_sessions(task=task, operator=operator, since=since, until=until,
                                          session_ids=session_ids)

    # --- trials and steps: store.recording ---------------------------------------------------------

    def start_trial(self, session_id: str, *, seed: int | None = None, initial_metrics=None,
                    started: float | None = None) -> TrialInfo:
        return self.recording.start_trial(session_id, seed=seed, initial_metrics=initial_metrics, started=started)

    def end_trial(self, session_id: str, trial: int, outcome: TrialOutcome | str, ended: float | None = None,
                  final: Observation | None = None) -> TrialInfo:
        return self.recording.end_trial(session_id, trial, outcome, ended, final)

    def record_final(self, session_id: str, trial: int, final: Observation,
                     created: float | None = None) -> TrialInfo:
        return self.recording.record_final(session_id, trial, final, created)

    def load_final(self, trial: TrialInfo) -> Observation | None:
        return self.recording.load_final(trial)

    def trials(self, session_id: str) -> list[TrialInfo]:
        return self.recording.trials(session_id)

    def record_step(self, session_id: str, step: StepRecord) -> StepKey:
        return self.recording.record_step(session_id, step)

    def resume(self, session_id: str) -> ResumePoint:
        return self.recording.resume(session_id)

    def read_step(self, key: StepKey, load_observation: bool = True) -> StoredStep:
        return self.recording.read_step(key, load_observation)

    def load_observation(self, step: StoredStep) -> Observation:
        return self.recording.load_observation(step)

    def steps(self, session_id: str, trial: int | None = None, load_observation: bool = False,
              problems: list[StepProblem] | None = None) -> Iterator[StoredStep]:
        return self.recording.steps(session_id, trial, load_observation, problems)

    def verify(self, session_id: str) -> list[StepProblem]:
        return self.recording.verify(session_id)

    # --- annotations: store.annotations ------------------------------------------------------------

    def annotate(self, key: StepKey, kind: AnnotationKind | str, value, author: str = "",
                 created: float | None = None) -> AnnotationRevision:
        return self.annotations.annotate(key, kind, value, author, created)

    def annotate_stage1(self, key: StepKey, value: Stage1Annotation | None, author: str = "") -> AnnotationRevision:
        return self.annotations.annotate_stage1(key, value, author)

    def annotate_ranking(self, key: StepKey, value: RankingAnnotation | None, author: str = "") -> AnnotationRevision:
        return self.annotations.annotate_ranking(key, value, author)

    def add_auxiliary(self, key: StepKey, actions: Sequence[Action], author: str = "") -> AnnotationRevision:
        return self.annotations.add_auxiliary(key, actions, author)

    def annotation_history(self, key: StepKey, kind: AnnotationKind | str) -> tuple[AnnotationRevision, ...]:
        return self.annotations.annotation_history(key, kind)

    # --- events: store.journal ---------------------------------------------------------------------

    def log_event(self, session_id: str, kind: str, payload: dict | None = None, *, trial: int | None = None,
                  step: int | None = None, time: float | None = None) -> Event:
        return self.journal.log_event(session_id, kind, payload, trial=trial, step=step, time=time)

    def events(self, session_id: str) -> list[Event]:
        return self.journal.events(session_id)

    # --- targets: store.target_shelf ---------------------------------------------------------------

    def save_target(self, task, object_name: str, cloud: PointCloud, note: str = "", *,
                    session_id: str | None = None, created: float | None = None) -> TargetInfo:
        return self.target_shelf.save_target(task, object_name, cloud, note, session_id=session_id, created=created)

    def targets(self, task, object_name: str | None = None, load: bool = False) -> list[TargetInfo]:
        return self.target_shelf.targets(task, object_name, load)

    def latest_target(self, task, object_name: str, load: bool = True) -> TargetInfo | None:
        return self.target_shelf.latest_target(task, object_name, load)

    def load_target(self, target: TargetInfo) -> PointCloud:
        return self.target_shelf.load_target(target)

    # --- integrity: store.recovery -----------------------------------------------------------------

    def check(self) -> IntegrityReport:
        return self.recovery.check()

    def repair(self) -> RepairReport:
        return self.recovery.repair()


def open_store(root: str | os.PathLike | None = None, *, create: bool = True,
               read_only: bool = False) -> SQLiteSessionStore:
    """The store at ``root`` (or ``$DEFORMPAM_SESSIONS``, or ./data/sessions); ``read_only`` for
    commands that only read (never writes, works on read-only media)."""
    return SQLiteSessionStore(root, create=create, read_only=read_only)
