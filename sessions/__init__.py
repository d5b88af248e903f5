"""sessions layer: what happened at the cell and what it teaches (see docs/reference/session-store.md and docs/decisions/0023-0030).

The public API is re-exported here; the modules behind it are implementation detail.

    store = open_store()                      # --sessions DIR / $DEFORMPAM_SESSIONS / ./data/sessions
    info = store.create_session("rope", "ranking", operator="alice")
    store.start_trial(info.id, seed=3)
    store.record_step(info.id, StepRecord(trial=0, index=0, observation=..., decision=Decision.selected(2), ...))
    data = build_preference_dataset(store, Selection(task="rope"))

``SessionStore`` is everything the store does; its consumers are typed with the narrow protocols of
``sessions.protocols`` (the step loop: ``TrialRecorder``; dataset builders and exports: ``StoreReader``).

A LeRobotDataset v3.0 export lives in ``sessions.lerobot`` (``export_lerobot``), imported where it is used
(it reads parquet with pyarrow).
"""

from sessions.datasets import (
    PreferenceDataset,
    PreferenceState,
    Selection,
    SLDataset,
    SLState,
    build_preference_dataset,
    build_sl_dataset,
    split_trials,
)
from sessions.errors import (
    BlobError,
    CorruptBlobError,
    CorruptRecordError,
    DuplicateError,
    ExportFormatError,
    InvalidRecordError,
    MissingBlobError,
    SchemaVersionError,
    SessionBusyError,
    SessionStoreError,
    StoreCorruptError,
    StoreLocationError,
    StoreNotFoundError,
    StoreReadOnlyError,
    UnknownSessionError,
)
from sessions.integrity import BlobProblem, IntegrityReport, Interruption, OpenTrial, RepairReport
from sessions.portable import ExportReport, ImportReport, export_session, import_session
from sessions.protocols import SessionLookup, SessionRecorder, StoreReader, TargetSource, TrialRecorder
from sessions.records import (
    AnnotationKind,
    AnnotationRevision,
    Decision,
    DecisionKind,
    Event,
    ExecutionRecord,
    FinalInfo,
    Observation,
    ResumePoint,
    SafetyRecord,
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
from sessions.store import (
    DEFAULT_ROOT,
    ENV_VAR,
    SCHEMA_VERSION,
    SessionStore,
    SQLiteSessionStore,
    default_root,
    file_sha256,
    open_store,
)

__all__ = [
    "DEFAULT_ROOT", "ENV_VAR", "SCHEMA_VERSION",
    "AnnotationKind", "AnnotationRevision", "BlobError", "BlobProblem", "IntegrityReport", "Interruption", "OpenTrial",
    "RepairReport", "SessionBusyError", "CorruptBlobError", "CorruptRecordError", "Decision",
    "DecisionKind", "DuplicateError", "Event", "ExecutionRecord", "ExportFormatError", "ExportReport", "FinalInfo", "ImportReport",
    "InvalidRecordError", "MissingBlobError", "Observation", "PreferenceDataset", "PreferenceState", "ResumePoint",
    "SafetyRecord", "SchemaVersionError", "Selection", "SessionInfo", "SessionLookup", "SessionMode", "SessionRecorder",
    "SessionStore", "SessionStoreError", "StoreReader", "TargetSource", "TrialRecorder",
    "SLDataset", "SLState", "SQLiteSessionStore", "Stage1Annotation", "StepKey", "StepProblem", "StepRecord",
    "StoreCorruptError", "StoreLocationError", "StoreNotFoundError", "StoreReadOnlyError", "StoredStep", "TargetInfo", "TrialInfo", "TrialOutcome", "UnknownSessionError",
    "build_preference_dataset", "build_sl_dataset", "default_root", "export_session", "file_sha256", "import_session", "open_store",
    "split_trials",
]
