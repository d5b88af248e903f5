"""The session store: the ``SessionStore`` protocol and its SQLite + blob-file implementation.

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
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import secrets
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Protocol, runtime_checkable

from hardware.annotation import RankingAnnotation
from hardware.cloud import PointCloud
from hardware.files import atomic_write, ensure_dir, is_temp_name
from hardware.primitives import Action, PrimitiveKind, PrimitiveParams
from hardware.version import code_version as running_code_version  # `code_version` is a field name here
from sessions import codec, locks
from sessions.blobs import read_blob, stale_temp, sweep_temp_files
from sessions.errors import (
    BlobError,
    CorruptBlobError,
    CorruptRecordError,
    DuplicateError,
    InvalidRecordError,
    SchemaVersionError,
    StoreCorruptError,
    StoreLocationError,
    StoreNotFoundError,
    StoreReadOnlyError,
    UnknownSessionError,
)
from sessions.integrity import (
    IntegrityReport,
    Interruption,
    RepairReport,
    final_blob_rel,
    full_check,
    list_files,
    referenced,
)
from sessions.records import (
    AnnotationKind,
    AnnotationRevision,
    Event,
    FinalInfo,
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
    check_json_dict,
    is_metrics,
)

SCHEMA_VERSION = 3  # 1: sessions, trials, steps, annotations, events; 2: + targets; 3: + trial_finals
DB_NAME = "sessions.db"
ENV_VAR = "DEFORMPAM_SESSIONS"
DEFAULT_ROOT = Path("data/sessions")
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE sessions (
    id TEXT PRIMARY KEY,
    task TEXT NOT NULL,
    mode TEXT NOT NULL,
    operator TEXT NOT NULL,
    primitive TEXT NOT NULL,
    params_json TEXT NOT NULL,
    cell_hash TEXT,
    policy_json TEXT NOT NULL,
    code_version TEXT NOT NULL,
    created REAL NOT NULL,
    notes TEXT NOT NULL DEFAULT ''
);
CREATE TABLE trials (
    session_id TEXT NOT NULL REFERENCES sessions(id),
    idx INTEGER NOT NULL CHECK (idx >= 0),
    seed INTEGER,
    started REAL NOT NULL,
    ended REAL,
    outcome TEXT,
    initial_metrics_json TEXT,
    PRIMARY KEY (session_id, idx)
);
CREATE TABLE steps (
    session_id TEXT NOT NULL,
    trial INTEGER NOT NULL,
    idx INTEGER NOT NULL CHECK (idx >= 0),
    created REAL NOT NULL,
    blob TEXT NOT NULL,
    blob_sha256 TEXT NOT NULL,
    n_points INTEGER NOT NULL,
    has_frame INTEGER NOT NULL,
    fields_json TEXT NOT NULL,
    decision TEXT NOT NULL,
    n_candidates INTEGER NOT NULL,
    PRIMARY KEY (session_id, trial, idx),
    FOREIGN KEY (session_id, trial) REFERENCES trials(session_id, idx)
);
CREATE TABLE annotations (
    session_id TEXT NOT NULL,
    trial INTEGER NOT NULL,
    step INTEGER NOT NULL,
    kind TEXT NOT NULL CHECK (kind IN ('stage1', 'ranking')),
    revision INTEGER NOT NULL CHECK (revision >= 1),
    created REAL NOT NULL,
    author TEXT NOT NULL,
    value_json TEXT NOT NULL,
    PRIMARY KEY (session_id, trial, step, kind, revision),
    FOREIGN KEY (session_id, trial, step) REFERENCES steps(session_id, trial, idx)
);
CREATE TABLE events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    session_id TEXT NOT NULL REFERENCES sessions(id),
    time REAL NOT NULL,
    kind TEXT NOT NULL,
    trial INTEGER,
    step INTEGER,
    payload_json TEXT NOT NULL
);
CREATE INDEX events_by_session ON events(session_id, id);
"""
# Version 2: captured targets (a task's goal shape for one object), cloud in a blob file like a step's.
_SCHEMA_V2 = """
CREATE TABLE targets (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    task TEXT NOT NULL,
    object TEXT NOT NULL,
    created REAL NOT NULL,
    note TEXT NOT NULL DEFAULT '',
    session_id TEXT REFERENCES sessions(id),
    blob TEXT NOT NULL UNIQUE,
    blob_sha256 TEXT NOT NULL,
    n_points INTEGER NOT NULL CHECK (n_points > 0)
);
CREATE INDEX targets_by_object ON targets(task, object, id);
"""
# Version 3: a trial's final observation (the cell observed once more as the trial ended), one blob per trial.
# A table of its own, not columns of ``trials``: the upgrade only adds, and a trial without one has no row.
_SCHEMA_V3 = """
CREATE TABLE trial_finals (
    session_id TEXT NOT NULL,
    trial INTEGER NOT NULL,
    created REAL NOT NULL,
    blob TEXT NOT NULL UNIQUE,
    blob_sha256 TEXT NOT NULL,
    n_points INTEGER NOT NULL CHECK (n_points > 0),
    has_frame INTEGER NOT NULL,
    PRIMARY KEY (session_id, trial),
    FOREIGN KEY (session_id, trial) REFERENCES trials(session_id, idx)
);
"""
_TABLES = {"meta", "sessions", "trials", "steps", "annotations", "events", "targets", "trial_finals"}
# A trial's row with its final observation's (NULLs without one); the first six columns are the trial's.
_TRIAL_SELECT = (
    "SELECT t.idx, t.seed, t.started, t.ended, t.outcome, t.initial_metrics_json, "
    "f.blob, f.blob_sha256, f.n_points, f.has_frame, f.created FROM trials t "
    "LEFT JOIN trial_finals f ON f.session_id = t.session_id AND f.trial = t.idx"
)


def default_root(explicit: str | os.PathLike | None = None) -> Path:
    """The sessions root: ``explicit`` (``--sessions DIR``), else ``$DEFORMPAM_SESSIONS``, else ./data/sessions."""
    if explicit is not None and str(explicit) != "":
        return Path(explicit)
    env = os.environ.get(ENV_VAR)
    return Path(env) if env else DEFAULT_ROOT


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 of a file (the cell file a session ran with is recorded by this hash)."""
    return codec.sha256(Path(path).read_bytes())


def _to_timestamp(value: float | datetime | None) -> float | None:
    if value is None:
        return None
    if isinstance(value, datetime):
        return value.timestamp()  # naive datetimes are local time
    return float(value)


def check_session_id(session_id: str) -> str:
    """Session ids name folders: letters, digits, '.', '_', '-' only."""
    if not isinstance(session_id, str) or not _ID_RE.match(session_id):
        raise InvalidRecordError(
            f"session id must be 1-128 letters, digits, '.', '_' or '-' (not starting with a symbol), got {session_id!r}"
        )
    return session_id


@runtime_checkable
class SessionStore(Protocol):
    """Where the console records and training reads. One writer per session, many readers."""

    root: Path

    def create_session(self, task, mode: SessionMode | str, operator: str, *, cell_hash: str | None = None,
                       policy: dict[str, str] | None = None, code_version: str | None = None, notes: str = "",
                       session_id: str | None = None, created: float | None = None,
                       primitive: PrimitiveKind | None = None, params: PrimitiveParams | None = None) -> SessionInfo: ...
    def get_session(self, session_id: str) -> SessionInfo: ...
    def resolve_session_id(self, prefix: str) -> str: ...
    def list_sessions(self, *, task: str | None = None, operator: str | None = None,
                      since: float | datetime | None = None, until: float | datetime | None = None,
                      session_ids: Sequence[str] | None = None) -> list[SessionInfo]: ...
    def start_trial(self, session_id: str, *, seed: int | None = None, initial_metrics=None,
                    started: float | None = None) -> TrialInfo: ...
    def end_trial(self, session_id: str, trial: int, outcome: TrialOutcome | str,
                  ended: float | None = None, final: Observation | None = None) -> TrialInfo: ...
    def record_final(self, session_id: str, trial: int, final: Observation,
                     created: float | None = None) -> TrialInfo: ...
    def load_final(self, trial: TrialInfo) -> Observation | None: ...
    def trials(self, session_id: str) -> list[TrialInfo]: ...
    def record_step(self, session_id: str, step: StepRecord) -> StepKey: ...
    def resume(self, session_id: str) -> ResumePoint: ...
    def read_step(self, key: StepKey, load_observation: bool = True) -> StoredStep: ...
    def load_observation(self, step: StoredStep) -> Observation: ...
    def steps(self, session_id: str, trial: int | None = None, load_observation: bool = False,
              problems: list[StepProblem] | None = None) -> Iterator[StoredStep]: ...
    def annotate(self, key: StepKey, kind: AnnotationKind | str, value, author: str = "",
                 created: float | None = None) -> AnnotationRevision: ...
    def annotate_stage1(self, key: StepKey, value: Stage1Annotation | None, author: str = "") -> AnnotationRevision: ...
    def annotate_ranking(self, key: StepKey, value: RankingAnnotation | None, author: str = "") -> AnnotationRevision: ...
    def add_auxiliary(self, key: StepKey, actions: Sequence[Action], author: str = "") -> AnnotationRevision: ...
    def annotation_history(self, key: StepKey, kind: AnnotationKind | str) -> tuple[AnnotationRevision, ...]: ...
    def log_event(self, session_id: str, kind: str, payload: dict | None = None, *, trial: int | None = None,
                  step: int | None = None, time: float | None = None) -> Event: ...
    def events(self, session_id: str) -> list[Event]: ...
    def save_target(self, task, object_name: str, cloud: PointCloud, note: str = "", *,
                    session_id: str | None = None, created: float | None = None) -> TargetInfo: ...
    def targets(self, task, object_name: str | None = None, load: bool = False) -> list[TargetInfo]: ...
    def latest_target(self, task, object_name: str, load: bool = True) -> TargetInfo | None: ...
    def load_target(self, target: TargetInfo) -> PointCloud: ...
    def verify(self, session_id: str) -> list[StepProblem]: ...
    def close(self) -> None: ...


class SQLiteSessionStore:
    """The embedded default: SQLite for records, compressed .npz files for observations.

    ``create=False`` refuses a root without a store (for commands that only read).
    ``read_only=True`` opens the database read-only and never writes (no schema, no migration):
    what list / show / export use, so a store on read-only media can still be read.
    """

    def __init__(self, root: str | os.PathLike | None = None, *, create: bool = True, read_only: bool = False):
        self.root = default_root(root)
        self.db_path = self.root / DB_NAME
        self.read_only = read_only
        where = f"(--sessions DIR or ${ENV_VAR})"
        if self.root.exists() and not self.root.is_dir():
            raise StoreLocationError(f"{self.root} is a file, not a sessions folder: give {where} a folder "
                                     "(new or holding a sessions.db)")
        if self.db_path.exists() and not self.db_path.is_file():
            raise StoreLocationError(f"{self.db_path} is not a file: {self.root} is not a session store; "
                                     f"give {where} another folder")
        if not self.db_path.exists():
            if not create or read_only:
                raise StoreNotFoundError(f"no session store at {self.root} (no {DB_NAME}): nothing recorded there yet")
            try:
                ensure_dir(self.root)
            except OSError as exc:
                raise StoreLocationError(f"cannot create the sessions folder {self.root}: {exc.strerror or exc}. "
                                         f"Record into a writable folder {where}") from None
        elif read_only and self.db_path.stat().st_size == 0:
            raise StoreNotFoundError(f"{self.db_path} is empty (0 bytes): no session store was written there yet "
                                     "(nothing was changed)")
        if not read_only:
            self._require_writable()
        self._lock = threading.RLock()
        self._sessions: dict[str, SessionInfo] = {}
        self._claims: dict[str, locks.SessionLock] = {}  # sessions this store is the writer of
        self._conn = self._open()
        self.interrupted: tuple[Interruption, ...] = ()  # dead writers' trials this open marked interrupted
        if not read_only:
            try:
                self.interrupted = self._recover()
            except BaseException:
                self._conn.close()
                raise

    # --- opening, schema ---------------------------------------------------------------------

    def _require_writable(self) -> None:
        """Refuse a writer up front, by path, where the folder or the database cannot be written
        (read-only media, permissions): otherwise SQLite fails at the first write, mid-run."""
        blocked = [p for p in (self.root, self.db_path) if p.exists() and not os.access(p, os.W_OK)]
        if blocked:
            raise self._read_only(f"{blocked[0]} is not writable")

    def _read_only(self, why: str) -> StoreReadOnlyError:
        return StoreReadOnlyError(
            f"the session store at {self.root} is read-only ({why}): recording needs a writable store. Make it "
            f"writable, or record into another folder (--sessions DIR or ${ENV_VAR}); a read-only store can "
            "still be listed, shown and exported (deformpam sessions list / show / export)."
        )

    def _corrupt(self, why: str) -> StoreCorruptError:
        return StoreCorruptError(
            f"{self.db_path} is not a readable deformpam session store ({why}). "
            f"Move it aside and restore it from a backup or an export; nothing was changed."
        )

    def _connect(self) -> sqlite3.Connection:
        if not self.read_only:
            return sqlite3.connect(self.db_path, isolation_level=None, check_same_thread=False, timeout=30)
        uri = self.db_path.resolve().as_uri()
        try:  # read-only; where SQLite cannot keep its WAL index beside it (read-only media), as immutable
            conn = sqlite3.connect(f"{uri}?mode=ro", uri=True, isolation_level=None, check_same_thread=False,
                                   timeout=30)
            conn.execute("SELECT count(*) FROM sqlite_master").fetchone()
            return conn
        except sqlite3.OperationalError:
            return sqlite3.connect(f"{uri}?mode=ro&immutable=1", uri=True, isolation_level=None,
                                   check_same_thread=False, timeout=30)

    def _open(self) -> sqlite3.Connection:
        try:
            conn = self._connect()
        except sqlite3.Error as exc:
            raise self._corrupt(str(exc)) from None
        try:
            conn.execute("PRAGMA foreign_keys = ON")
            if not self.read_only:
                conn.execute("PRAGMA journal_mode = WAL").fetchone()
                conn.execute("PRAGMA synchronous = FULL")
            check = conn.execute("PRAGMA quick_check").fetchone()[0]
            if check != "ok":
                raise self._corrupt(f"integrity check: {check}")
            tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            if not tables and self.read_only:
                raise self._corrupt("a SQLite file without any tables")
            if not tables:
                tables = self._create_schema(conn)
            if "meta" not in tables:
                raise self._corrupt(f"a SQLite file without the store's tables; it has {sorted(tables)}")
            row = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        except sqlite3.DatabaseError as exc:
            conn.close()
            if "readonly" in str(exc) or "read-only" in str(exc):
                raise self._read_only(str(exc)) from None
            raise self._corrupt(str(exc)) from None
        except StoreCorruptError:
            conn.close()
            raise
        try:
            version = int(row[0]) if row else None
        except ValueError:
            version = None
        if version is None:
            conn.close()
            raise self._corrupt("no readable schema_version in its meta table")
        if version > SCHEMA_VERSION:
            conn.close()
            raise SchemaVersionError(
                f"{self.db_path} was written with session schema version {version}; this deformpam "
                f"({running_code_version()}) reads up to version {SCHEMA_VERSION}. Upgrade deformpam to open it."
            )
        if version < 1:
            conn.close()
            raise SchemaVersionError(f"{self.db_path} has unknown session schema version {version}")
        if version == 2 and self.read_only and "trial_finals" not in tables:
            # Version 3 only adds the trials' final observations: a reader sees a version-2 store as one
            # without any, through an empty table in the connection's own temporary (in-memory) database.
            # Nothing is written; the first writable open upgrades the file.
            try:
                conn.execute(_SCHEMA_V3.replace("CREATE TABLE", "CREATE TEMP TABLE"))
            except sqlite3.DatabaseError as exc:
                conn.close()
                raise self._corrupt(str(exc)) from None
            tables = tables | {"trial_finals"}
        elif version < SCHEMA_VERSION and self.read_only:
            conn.close()
            raise SchemaVersionError(f"{self.db_path} uses session schema version {version}; reading it needs the "
                                     f"upgrade to {SCHEMA_VERSION}, which writes: open it once where it is writable "
                                     "(any recording command upgrades it)")
        if version < SCHEMA_VERSION and not self.read_only:
            try:
                tables = self._migrate(conn)
            except BaseException:
                conn.close()
                raise
        missing = _TABLES - tables
        if missing:
            conn.close()
            raise self._corrupt(f"tables missing: {sorted(missing)}")
        return conn

    def _create_schema(self, conn: sqlite3.Connection) -> set[str]:
        """Create the tables, unless another process did so first (checked under the write lock)."""
        conn.execute("BEGIN IMMEDIATE")
        try:
            tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            if tables:
                conn.execute("ROLLBACK")
                return tables
            for stmt in (_SCHEMA + _SCHEMA_V2 + _SCHEMA_V3).split(";"):
                if stmt.strip():
                    conn.execute(stmt)
            conn.executemany(
                "INSERT INTO meta (key, value) VALUES (?, ?)",
                [("schema_version", str(SCHEMA_VERSION)), ("created", repr(time.time())), ("code_version", str(running_code_version()))],
            )
            conn.execute("COMMIT")
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        return set(_TABLES) | {"sqlite_sequence"}

    @staticmethod
    def _migrate(conn: sqlite3.Connection) -> set[str]:
        """Bring an older store up to ``SCHEMA_VERSION`` in one transaction (only adds tables, so
        what an older version wrote stays as it was); another process may have done it first."""
        conn.execute("BEGIN IMMEDIATE")
        try:
            version = int(conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0])
            for since, schema in ((2, _SCHEMA_V2), (3, _SCHEMA_V3)):
                if version < since:
                    for stmt in schema.split(";"):
                        if stmt.strip():
                            conn.execute(stmt)
            conn.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),))
            conn.execute("COMMIT")
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        return {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}

    @property
    def schema_version(self) -> int:
        return int(self._query_one("SELECT value FROM meta WHERE key = 'schema_version'")[0])

    def close(self) -> None:
        """Close the database and let go of the sessions this store writes: a clean release, so a
        trial left open here stays open for ``resume`` (a writer that dies instead is interrupted)."""
        with self._lock:
            try:
                for lock in self._claims.values():
                    lock.release(clean=True)
                self._claims.clear()
            finally:
                self._conn.close()

    def __enter__(self) -> SQLiteSessionStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            if self.read_only:
                raise self._read_only("it was opened read-only, for reading")
            try:
                self._conn.execute("BEGIN IMMEDIATE")
            except sqlite3.OperationalError as exc:
                if "readonly" in str(exc):
                    raise self._read_only(str(exc)) from None
                raise
            try:
                yield self._conn
            except sqlite3.OperationalError as exc:
                self._conn.execute("ROLLBACK")
                if "readonly" in str(exc):
                    raise self._read_only(str(exc)) from None
                raise
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            self._conn.execute("COMMIT")

    def _query(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self._lock:
            return self._conn.execute(sql, args).fetchall()

    def _query_one(self, sql: str, args: tuple = ()) -> tuple | None:
        with self._lock:
            return self._conn.execute(sql, args).fetchone()

    @staticmethod
    def _event(conn: sqlite3.Connection, sid: str, t: float, kind: str, payload: dict,
               trial: int | None = None, step: int | None = None) -> int:
        cur = conn.execute(
            "INSERT INTO events (session_id, time, kind, trial, step, payload_json) VALUES (?, ?, ?, ?, ?, ?)",
            (sid, t, kind, trial, step, codec.dumps(payload)),
        )
        return int(cur.lastrowid)

    # --- sessions ------------------------------------------------------------------------------

    def create_session(self, task, mode, operator, *, cell_hash=None, policy=None, code_version=None, notes="",
                       session_id=None, created=None, primitive=None, params=None) -> SessionInfo:
        """Start a session. ``task``: a task name or TaskSpec (its primitive and params are recorded)."""
        from hardware.tasks import TaskSpec, get_task

        if isinstance(task, TaskSpec):
            spec = task
        elif primitive is not None and params is not None:
            spec = None  # e.g. an import of a task this version does not know
        else:
            spec = get_task(task)
        task_name = spec.name if spec is not None else str(task)
        prim = PrimitiveKind(primitive) if primitive is not None else spec.primitive
        prm = params if params is not None else spec.params
        try:
            mode = SessionMode(mode)
        except ValueError:
            raise InvalidRecordError(f"mode must be one of {[m.value for m in SessionMode]}, got {mode!r}") from None
        if not isinstance(operator, str) or not operator.strip():
            raise InvalidRecordError(f"operator must be a non-empty name, got {operator!r}")
        policy = dict(policy or {})
        for k, v in policy.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise InvalidRecordError(f"policy identities map role names to strings, got {k!r}: {v!r}")
        created = time.time() if created is None else float(created)
        if session_id is None:
            stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(created))
            session_id = f"{stamp}-{re.sub(r'[^A-Za-z0-9]+', '', task_name) or 'task'}-{secrets.token_hex(3)}"
        check_session_id(session_id)
        info = SessionInfo(
            id=session_id, task=task_name, mode=mode, operator=operator, primitive=prim, params=prm,
            cell_hash=cell_hash, policy=policy, code_version=code_version or str(running_code_version()),
            created=created, notes=notes,
        )
        try:
            with self._tx() as c:
                c.execute(
                    "INSERT INTO sessions (id, task, mode, operator, primitive, params_json, cell_hash, policy_json, "
                    "code_version, created, notes) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (info.id, info.task, info.mode.value, info.operator, info.primitive.value,
                     codec.dumps(codec.params_to_json(info.params)), info.cell_hash, codec.dumps(info.policy),
                     info.code_version, info.created, info.notes),
                )
                self._event(c, info.id, created, "session_created",
                            {"task": info.task, "mode": info.mode.value, "operator": info.operator})
        except sqlite3.IntegrityError:
            raise DuplicateError(f"a session with id {session_id!r} already exists in {self.root}") from None
        ensure_dir(self._blob_dir(info.id))
        self._sessions[info.id] = info
        return info

    def _session_from_row(self, row: tuple) -> SessionInfo:
        sid = row[0]
        try:
            return SessionInfo(
                id=sid, task=row[1], mode=SessionMode(row[2]), operator=row[3], primitive=PrimitiveKind(row[4]),
                params=codec.params_from_json(json.loads(row[5])), cell_hash=row[6], policy=json.loads(row[7]),
                code_version=row[8], created=float(row[9]), notes=row[10],
            )
        except (ValueError, TypeError, KeyError) as exc:
            raise CorruptRecordError(f"session {sid}: its record does not decode ({exc})") from None

    _SESSION_COLS = "id, task, mode, operator, primitive, params_json, cell_hash, policy_json, code_version, created, notes"

    def get_session(self, session_id: str) -> SessionInfo:
        if session_id in self._sessions:
            return self._sessions[session_id]
        row = self._query_one(f"SELECT {self._SESSION_COLS} FROM sessions WHERE id = ?", (session_id,))
        if row is None:
            raise UnknownSessionError(f"no session {session_id!r} in {self.root}")
        info = self._session_from_row(row)
        self._sessions[session_id] = info
        return info

    def resolve_session_id(self, prefix: str) -> str:
        """The one session whose id is ``prefix`` or starts with it (so the CLI accepts short ids)."""
        if self._query_one("SELECT 1 FROM sessions WHERE id = ?", (prefix,)):
            return prefix
        like = prefix.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%"
        rows = [r[0] for r in self._query("SELECT id FROM sessions WHERE id LIKE ? ESCAPE '\\' ORDER BY id", (like,))]
        if not rows:
            raise UnknownSessionError(f"no session {prefix!r} in {self.root}")
        if len(rows) > 1:
            raise UnknownSessionError(f"session id {prefix!r} is ambiguous: {', '.join(rows[:5])}{' ...' if len(rows) > 5 else ''}")
        return rows[0]

    def list_sessions(self, *, task=None, operator=None, since=None, until=None, session_ids=None) -> list[SessionInfo]:
        """Sessions, oldest first; ``since`` inclusive, ``until`` exclusive (Unix seconds or datetimes)."""
        where, args = [], []
        if task is not None:
            where.append("task = ?")
            args.append(task)
        if operator is not None:
            where.append("operator = ?")
            args.append(operator)
        if since is not None:
            where.append("created >= ?")
            args.append(_to_timestamp(since))
        if until is not None:
            where.append("created < ?")
            args.append(_to_timestamp(until))
        if session_ids is not None:
            ids = list(session_ids)
            if not ids:
                return []
            where.append(f"id IN ({', '.join('?' * len(ids))})")
            args += ids
        sql = f"SELECT {self._SESSION_COLS} FROM sessions"
        if where:
            sql += " WHERE " + " AND ".join(where)
        return [self._session_from_row(r) for r in self._query(sql + " ORDER BY created, id", tuple(args))]

    # --- trials -------------------------------------------------------------------------------

    def _trial_from_row(self, sid: str, row: tuple) -> TrialInfo:
        idx, seed, started, ended, outcome, m, blob, digest, n_points, has_frame, created = row
        try:
            final = None if blob is None else FinalInfo(blob, digest, int(n_points), bool(has_frame), float(created))
            return TrialInfo(sid, int(idx), seed, float(started), ended, TrialOutcome(outcome) if outcome else None,
                             codec.metrics_from_json(json.loads(m)) if m else None, final)
        except (ValueError, TypeError, KeyError) as exc:
            raise CorruptRecordError(f"session {sid} trial {idx}: its record does not decode ({exc})") from None

    def _trial_row(self, c, sid: str, trial: int):
        return c.execute(f"{_TRIAL_SELECT} WHERE t.session_id = ? AND t.idx = ?", (sid, trial)).fetchone()

    def start_trial(self, session_id, *, seed=None, initial_metrics=None, started=None) -> TrialInfo:
        """Open the next trial; the previous one must be ended first."""
        self.get_session(session_id)
        if initial_metrics is not None and not is_metrics(initial_metrics):
            raise InvalidRecordError(f"initial_metrics must be a hardware.metrics.Metrics, got {type(initial_metrics).__name__}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise InvalidRecordError(f"trial seed must be an integer, got {seed!r}")
        started = time.time() if started is None else float(started)
        self._claim(session_id)
        with self._tx() as c:
            last = c.execute("SELECT idx, ended FROM trials WHERE session_id = ? ORDER BY idx DESC LIMIT 1",
                             (session_id,)).fetchone()
            if last is not None and last[1] is None:
                raise InvalidRecordError(f"trial {last[0]} of session {session_id} is still open: end it before starting another")
            idx = 0 if last is None else last[0] + 1
            c.execute(
                "INSERT INTO trials (session_id, idx, seed, started, initial_metrics_json) VALUES (?, ?, ?, ?, ?)",
                (session_id, idx, seed, started,
                 None if initial_metrics is None else codec.dumps(codec.metrics_to_json(initial_metrics))),
            )
            self._event(c, session_id, started, "trial_started", {"seed": seed}, trial=idx)
        return TrialInfo(session_id, idx, seed, started, initial_metrics=initial_metrics)

    def end_trial(self, session_id, trial, outcome, ended=None, final=None) -> TrialInfo:
        """End an open trial with its outcome. ``final``: the observation of the cell after the trial's last
        step (an ``Observation``), stored as the trial's final observation blob: written (temporary name,
        fsync, rename) inside the transaction that ends the trial, so the end and its final commit together
        and a crash leaves at most an unreferenced file (removed when the trial is recovered)."""
        try:
            outcome = TrialOutcome(outcome)
        except ValueError:
            raise InvalidRecordError(f"outcome must be one of {[o.value for o in TrialOutcome]}, got {outcome!r}") from None
        ended = time.time() if ended is None else float(ended)
        self.get_session(session_id)
        data = None if final is None else self._final_bytes(final)
        self._claim(session_id)
        with self._tx() as c:
            row = self._trial_row(c, session_id, trial)
            if row is None:
                raise UnknownSessionError(f"session {session_id!r} has no trial {trial}")
            if row[3] is not None:
                raise DuplicateError(f"trial {trial} of session {session_id} already ended ({row[4]})")
            if final is not None:
                self._write_final(c, session_id, trial, final, data, ended)
            c.execute("UPDATE trials SET ended = ?, outcome = ? WHERE session_id = ? AND idx = ?",
                      (ended, outcome.value, session_id, trial))
            self._event(c, session_id, ended, "trial_ended", {"outcome": outcome.value}, trial=trial)
            row = self._trial_row(c, session_id, trial)
        self._release(session_id)  # no open trial left to protect; the next start_trial claims again
        return self._trial_from_row(session_id, row)

    def record_final(self, session_id, trial, final, created=None) -> TrialInfo:
        """Add the final observation of an ended trial that has none (an import of a trial whose end is
        already in the store); a trial still open takes it from ``end_trial``, and one that has a final
        keeps it (``DuplicateError``)."""
        info = self.get_session(session_id)
        data = self._final_bytes(final)
        with self._tx() as c:
            row = self._trial_row(c, session_id, trial)
            if row is None:
                raise UnknownSessionError(f"session {session_id!r} has no trial {trial}")
            if row[3] is None:
                raise InvalidRecordError(f"trial {trial} of session {session_id} is open: its final observation "
                                         "is recorded when it ends (end_trial(..., final=...))")
            if row[6] is not None:
                raise DuplicateError(f"trial {trial} of session {session_id} already has a final observation")
            self._write_final(c, info.id, trial, final, data, float(row[3]) if created is None else float(created))
            row = self._trial_row(c, session_id, trial)
        return self._trial_from_row(session_id, row)

    @staticmethod
    def _final_bytes(final) -> bytes:
        if not isinstance(final, Observation):
            raise InvalidRecordError(f"a trial's final observation is an Observation, got {type(final).__name__}")
        return codec.npz_bytes(codec.observation_arrays(final))

    def _write_final(self, c, sid: str, trial: int, final: Observation, data: bytes, created: float) -> None:
        """Inside the caller's transaction: the blob written durably, then its row (committed with the caller's)."""
        rel = self._final_rel(sid, trial)
        path = self.root / rel
        ensure_dir(path.parent)
        atomic_write(path, data)
        c.execute("INSERT INTO trial_finals (session_id, trial, created, blob, blob_sha256, n_points, has_frame) "
                  "VALUES (?, ?, ?, ?, ?, ?, ?)",
                  (sid, trial, created, rel, codec.sha256(data), len(final.cloud), int(final.frame is not None)))

    def load_final(self, trial: TrialInfo) -> Observation | None:
        """A trial's final observation (None when it has none); a missing or damaged blob raises an error
        naming the trial."""
        if trial.final is None:
            return None
        where = f"session {trial.session_id} trial {trial.index} final observation"
        path = self.root / trial.final.blob
        arrays = read_blob(path, trial.final.blob_sha256, where)
        try:
            return codec.observation_from_arrays(arrays)
        except (ValueError, KeyError) as exc:
            raise CorruptBlobError(f"{where}: blob holds invalid arrays ({exc}): {path}", where, path) from None

    def trials(self, session_id) -> list[TrialInfo]:
        self.get_session(session_id)
        rows = self._query(f"{_TRIAL_SELECT} WHERE t.session_id = ? ORDER BY t.idx", (session_id,))
        return [self._trial_from_row(session_id, r) for r in rows]

    # --- steps --------------------------------------------------------------------------------

    def _blob_dir(self, sid: str) -> Path:
        return self.root / "blobs" / sid

    @staticmethod
    def _blob_rel(sid: str, trial: int, index: int) -> str:
        return f"blobs/{sid}/t{trial:04d}-s{index:04d}.npz"

    @staticmethod
    def _final_rel(sid: str, trial: int) -> str:
        return final_blob_rel(sid, trial)

    def _check_primitive(self, info: SessionInfo, prim: PrimitiveKind | None, what: str) -> None:
        if prim is not None and prim is not info.primitive:
            raise InvalidRecordError(
                f"{what} uses primitive '{prim.value}', but session {info.id} ({info.task}) uses '{info.primitive.value}'"
            )

    def record_step(self, session_id, step: StepRecord) -> StepKey:
        """Store one step: blob first (temp, fsync, rename), then one transaction with its row and annotations.

        Steps are recorded in order: index must be the trial's next one, and the trial must be open.
        """
        if not isinstance(step, StepRecord):
            raise InvalidRecordError(f"record_step takes a StepRecord, got {type(step).__name__}")
        if step.observation is None:
            raise InvalidRecordError("a step is recorded with its observation (got observation=None)")
        info = self.get_session(session_id)
        self._check_primitive(info, step.primitive, f"step {step.index} of trial {step.trial}")
        data = codec.npz_bytes(codec.observation_arrays(step.observation))
        digest = codec.sha256(data)
        created = time.time() if step.created is None else step.created
        fields = codec.step_fields_to_json(step)
        fields["created"] = created
        rel = self._blob_rel(session_id, step.trial, step.index)
        key = StepKey(session_id, step.trial, step.index)
        self._claim(session_id)
        with self._tx() as c:
            row = self._trial_row(c, session_id, step.trial)
            if row is None:
                raise UnknownSessionError(f"session {session_id} has no trial {step.trial}: start it first")
            if row[3] is not None:
                raise InvalidRecordError(f"trial {step.trial} of session {session_id} has ended ({row[4]}); start a new trial")
            n = c.execute("SELECT COUNT(*) FROM steps WHERE session_id = ? AND trial = ?", (session_id, step.trial)).fetchone()[0]
            if step.index < n:
                raise DuplicateError(f"{key} is already recorded (the trial has {n} steps)")
            if step.index > n:
                raise InvalidRecordError(f"{key} would leave a gap: the trial has {n} steps, the next index is {n}")
            blob_path = self.root / rel
            ensure_dir(blob_path.parent)
            atomic_write(blob_path, data)
            c.execute(
                "INSERT INTO steps (session_id, trial, idx, created, blob, blob_sha256, n_points, has_frame, fields_json, "
                "decision, n_candidates) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (session_id, step.trial, step.index, created, rel, digest, len(step.observation.cloud),
                 int(step.observation.frame is not None), codec.dumps(fields), step.decision.kind.value,
                 len(step.candidates)),
            )
            for kind, value in ((AnnotationKind.STAGE1, step.stage1), (AnnotationKind.RANKING, step.ranking)):
                if value is not None:
                    c.execute(
                        "INSERT INTO annotations (session_id, trial, step, kind, revision, created, author, value_json) "
                        "VALUES (?, ?, ?, ?, 1, ?, ?, ?)",
                        (session_id, step.trial, step.index, kind.value, created, info.operator,
                         codec.dumps(self._annotation_to_json(kind, value))),
                    )
        return key

    def resume(self, session_id) -> ResumePoint:
        """The next step to record: continue the open trial, or start the next one. Sweeps crash leftovers."""
        self.get_session(session_id)
        sweep_temp_files(self._blob_dir(session_id))
        last = self._query_one("SELECT idx, ended FROM trials WHERE session_id = ? ORDER BY idx DESC LIMIT 1", (session_id,))
        if last is None:
            return ResumePoint(session_id, 0, 0, False)
        if last[1] is not None:
            return ResumePoint(session_id, last[0] + 1, 0, False)
        n = self._query_one("SELECT COUNT(*) FROM steps WHERE session_id = ? AND trial = ?", (session_id, last[0]))[0]
        return ResumePoint(session_id, last[0], n, True)

    _STEP_COLS = "trial, idx, created, blob, blob_sha256, n_points, has_frame, fields_json"

    def _latest_annotations(self, sid: str, trial: int | None = None, index: int | None = None) -> dict:
        sql = "SELECT trial, step, kind, revision, value_json FROM annotations WHERE session_id = ?"
        args: list = [sid]
        if trial is not None:
            sql += " AND trial = ?"
            args.append(trial)
        if index is not None:
            sql += " AND step = ?"
            args.append(index)
        latest: dict = {}
        for t, s, kind, rev, value in self._query(sql + " ORDER BY revision", tuple(args)):
            latest[(t, s, kind)] = (rev, value)
        return latest

    def _decode_step(self, info: SessionInfo, row: tuple, latest: dict, load: bool,
                     problems: list[StepProblem] | None) -> StoredStep:
        trial, idx, created, blob, digest, n_points, has_frame, fields_json = row
        key = StepKey(info.id, trial, idx)
        p = info.params
        try:
            f = json.loads(fields_json)
            s1 = latest.get((trial, idx, "stage1"))
            rk = latest.get((trial, idx, "ranking"))
            record = StepRecord(
                trial=trial, index=idx, observation=None,
                decision=codec.decision_from_json(f["decision"], p),
                candidates=codec.actions_from_json(f["candidates"], p),
                rewards=None if f["rewards"] is None else tuple(f["rewards"]),
                scorer=f["scorer"],
                stage1=codec.stage1_from_json(json.loads(s1[1]), p) if s1 else None,
                ranking=codec.ranking_from_json(json.loads(rk[1]), p) if rk else None,
                safety=codec.safety_from_json(f["safety"]),
                execution=codec.execution_from_json(f["execution"]),
                metrics_after=codec.metrics_from_json(f["metrics_after"]),
                timings=f["timings"],
                created=float(created),
            )
        except (ValueError, TypeError, KeyError, IndexError) as exc:
            raise CorruptRecordError(f"{key}: its record does not decode ({type(exc).__name__}: {exc})", key) from None
        stored = StoredStep(key, record, blob, digest, int(n_points), bool(has_frame),
                            s1[0] if s1 else None, rk[0] if rk else None)
        if not load:
            return stored
        try:
            return dataclasses.replace(stored, record=_with_observation(record, self.load_observation(stored)))
        except BlobError as exc:
            if problems is None:
                raise
            problems.append(StepProblem(key, str(exc), str(self.root / blob)))
            return dataclasses.replace(stored, problem=str(exc))

    def load_observation(self, step: StoredStep) -> Observation:
        """The observation of a step read without it; a missing or damaged blob raises an error naming the step."""
        path = self.root / step.blob
        arrays = read_blob(path, step.blob_sha256, step.key)
        try:
            return codec.observation_from_arrays(arrays)
        except (ValueError, KeyError) as exc:
            raise CorruptBlobError(f"{step.key}: observation blob holds invalid arrays ({exc}): {path}", step.key, path) from None

    def read_step(self, key: StepKey, load_observation: bool = True) -> StoredStep:
        """One step with its latest annotations; a missing or damaged blob raises an error naming the step."""
        info = self.get_session(key.session_id)
        row = self._query_one(f"SELECT {self._STEP_COLS} FROM steps WHERE session_id = ? AND trial = ? AND idx = ?",
                              (key.session_id, key.trial, key.index))
        if row is None:
            raise UnknownSessionError(f"no step {key}")
        return self._decode_step(info, row, self._latest_annotations(key.session_id, key.trial, key.index),
                                 load_observation, None)

    def steps(self, session_id, trial=None, load_observation=False, problems=None) -> Iterator[StoredStep]:
        """The session's steps in order. With a ``problems`` list, unreadable steps are reported there
        (a step whose blob is missing is still yielded, observation None, ``problem`` set) instead of raising."""
        info = self.get_session(session_id)
        sql = f"SELECT {self._STEP_COLS} FROM steps WHERE session_id = ?"
        args: tuple = (session_id,)
        if trial is not None:
            sql += " AND trial = ?"
            args += (trial,)
        rows = self._query(sql + " ORDER BY trial, idx", args)
        latest = self._latest_annotations(session_id, trial)

        def gen() -> Iterator[StoredStep]:
            for row in rows:
                try:
                    yield self._decode_step(info, row, latest, load_observation, problems)
                except CorruptRecordError as exc:
                    if problems is None:
                        raise
                    problems.append(StepProblem(exc.key, str(exc)))

        return gen()

    def verify(self, session_id) -> list[StepProblem]:
        """Every step whose record or blob cannot be read (missing, damaged, sha mismatch)."""
        problems: list[StepProblem] = []
        for _ in self.steps(session_id, load_observation=True, problems=problems):
            pass
        return problems

    # --- writers, crash leftovers, integrity ------------------------------------------------------

    def _claim(self, session_id: str) -> None:
        """Become the session's writer (its lock) before writing a trial or step; a live other writer
        is refused with ``SessionBusyError``."""
        with self._lock:
            if session_id not in self._claims:
                try:
                    self._claims[session_id] = locks.claim(self.root, session_id)
                except OSError as exc:
                    raise self._read_only(f"cannot take the writer lock {locks.lock_path(self.root, session_id)}: "
                                          f"{exc.strerror or exc}") from None

    def _release(self, session_id: str) -> None:
        with self._lock:
            lock = self._claims.pop(session_id, None)
            if lock is not None:
                lock.release(clean=True)

    def _recover(self) -> tuple[Interruption, ...]:
        """The cheap check of every writable open: an open trial whose session lock is free, and that
        its writer did not release cleanly, belongs to a writer that died; mark it ``interrupted``.
        Reads no blob and lists only those sessions' folders. A live writer's trial is never touched."""
        out = []
        for sid, idx in self._query("SELECT session_id, idx FROM trials WHERE ended IS NULL ORDER BY session_id, idx"):
            if sid in self._claims:
                continue
            try:
                lock = locks.try_lock(self.root, sid)
            except OSError:
                continue  # its lock cannot be opened here (another user's file): cannot tell, leave it
            if lock is None:
                continue  # a live process holds it: its trial is being recorded
            try:
                if lock.previous is not None and lock.previous.state == locks.RELEASED:
                    continue  # left open at a clean close: resumable
                done = self._interrupt(sid, int(idx), lock.previous)
            finally:
                lock.release(clean=False)  # keep what the file says about the dead writer
            if done is not None:
                out.append(done)
        return tuple(out)

    def _interrupt(self, sid: str, trial: int, writer) -> Interruption | None:
        """End a dead writer's trial as ``interrupted`` (with events), removing its temporary files, the
        blob of the step it did not commit and the final observation of an end it did not commit, once this
        transaction has shown no row refers to them."""
        t = _now()
        removed: list[str] = []
        with self._tx() as c:
            row = self._trial_row(c, sid, trial)
            if row is None or row[3] is not None:
                return None  # another open recovered it first
            n = c.execute("SELECT COUNT(*) FROM steps WHERE session_id = ? AND trial = ?", (sid, trial)).fetchone()[0]
            folder = self._blob_dir(sid)
            candidates = [p for p in folder.iterdir() if is_temp_name(p.name)] if folder.is_dir() else []
            candidates += [self.root / self._blob_rel(sid, trial, n), self.root / self._final_rel(sid, trial)]
            for p in candidates:
                rel = p.relative_to(self.root).as_posix()
                try:
                    if c.execute("SELECT 1 FROM steps WHERE session_id = ? AND blob = ? UNION ALL "
                                 "SELECT 1 FROM trial_finals WHERE session_id = ? AND blob = ?",
                                 (sid, rel, sid, rel)).fetchone() or (is_temp_name(p.name) and not stale_temp(p)):
                        continue
                    p.unlink()
                except FileNotFoundError:
                    continue
                removed.append(rel)
            c.execute("UPDATE trials SET ended = ?, outcome = ? WHERE session_id = ? AND idx = ?",
                      (t, TrialOutcome.INTERRUPTED.value, sid, trial))
            self._event(c, sid, t, "trial_ended", {"outcome": TrialOutcome.INTERRUPTED.value}, trial=trial)
            self._event(c, sid, t, "trial_interrupted",
                        {"steps": n, "writer": None if writer is None else writer.to_json(), "removed": removed},
                        trial=trial)
        return Interruption(sid, trial, int(n), writer, tuple(removed))

    def check(self) -> IntegrityReport:
        """The full check: SQLite's integrity_check, every blob against its sha256, orphan blobs,
        temporary files, open trials and whether their writers live. Reads only: works read-only."""
        with self._lock:
            return full_check(self._conn, self.root)

    def repair(self) -> RepairReport:
        """Mark dead writers' trials interrupted, then remove orphan blobs and temporary files: each
        only after the write transaction (which no step is between its blob and its commit) has shown
        that no committed row refers to it. Missing or damaged blobs cannot be repaired (see ``check``)."""
        interrupted = self.interrupted + self._recover()
        blobs, temps = list_files(self.root)
        removed: list[str] = []
        kept: list[str] = []
        with self._tx() as c:
            refs = referenced(c)
            sessions = {r[0] for r in c.execute("SELECT id FROM sessions")}
            for rel in blobs + temps:
                if rel in refs:
                    continue  # committed since the listing
                p = self.root / rel
                try:
                    if is_temp_name(p.name) and not stale_temp(p):
                        kept.append(rel)  # its process lives: it may still be writing it
                        continue
                    p.unlink()
                except FileNotFoundError:
                    continue
                removed.append(rel)
            by_session: dict[str, list[str]] = {}
            for rel in removed:
                parts = rel.split("/")
                if parts[0] == "blobs" and parts[1] in sessions:
                    by_session.setdefault(parts[1], []).append(rel)
            for sid, files in by_session.items():
                self._event(c, sid, _now(), "store_repaired", {"removed": files})
        return RepairReport(interrupted, tuple(removed), tuple(kept), self.check())

    # --- annotations ----------------------------------------------------------------------------

    @staticmethod
    def _annotation_to_json(kind: AnnotationKind, value) -> dict | None:
        return codec.stage1_to_json(value) if kind is AnnotationKind.STAGE1 else codec.ranking_to_json(value)

    def annotate(self, key, kind, value, author="", created=None) -> AnnotationRevision:
        """Add a revision (the next number) of a step's annotation; ``value`` None retracts it."""
        try:
            kind = AnnotationKind(kind)
        except ValueError:
            raise InvalidRecordError(f"annotation kind must be one of {[k.value for k in AnnotationKind]}, got {kind!r}") from None
        info = self.get_session(key.session_id)
        if kind is AnnotationKind.STAGE1:
            if value is not None and not isinstance(value, Stage1Annotation):
                raise InvalidRecordError(f"a stage1 annotation is a Stage1Annotation, got {type(value).__name__}")
            if value is not None and value.actions:
                self._check_primitive(info, value.actions[0].primitive, f"stage-1 annotation of {key}")
        else:
            if value is not None and not isinstance(value, RankingAnnotation):
                raise InvalidRecordError(f"a ranking annotation is a RankingAnnotation, got {type(value).__name__}")
            if value is not None and value.a0 is not None:
                self._check_primitive(info, value.a0.primitive, f"ranking a0 of {key}")
        created = time.time() if created is None else float(created)
        author = str(author or info.operator)
        payload = codec.dumps(self._annotation_to_json(kind, value))
        with self._tx() as c:
            row = c.execute("SELECT n_candidates FROM steps WHERE session_id = ? AND trial = ? AND idx = ?",
                            (key.session_id, key.trial, key.index)).fetchone()
            if row is None:
                raise UnknownSessionError(f"no step {key} to annotate")
            if kind is AnnotationKind.RANKING and value is not None and value.n_candidates != row[0]:
                raise InvalidRecordError(f"ranking judges {value.n_candidates} candidates, {key} has {row[0]}")
            rev = c.execute(
                "SELECT COALESCE(MAX(revision), 0) + 1 FROM annotations WHERE session_id = ? AND trial = ? AND step = ? AND kind = ?",
                (key.session_id, key.trial, key.index, kind.value),
            ).fetchone()[0]
            c.execute(
                "INSERT INTO annotations (session_id, trial, step, kind, revision, created, author, value_json) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (key.session_id, key.trial, key.index, kind.value, rev, created, author, payload),
            )
        return AnnotationRevision(key, kind, rev, created, author, value)

    def annotate_stage1(self, key, value, author="") -> AnnotationRevision:
        return self.annotate(key, AnnotationKind.STAGE1, value, author)

    def annotate_ranking(self, key, value, author="") -> AnnotationRevision:
        return self.annotate(key, AnnotationKind.RANKING, value, author)

    def add_auxiliary(self, key, actions, author="") -> AnnotationRevision:
        """A new stage-1 revision: the latest one (or none) with ``actions`` appended to its auxiliary actions."""
        hist = self.annotation_history(key, AnnotationKind.STAGE1)
        base = hist[-1].value if hist and hist[-1].value is not None else Stage1Annotation(None)
        return self.annotate_stage1(key, Stage1Annotation(base.a0, base.auxiliary + tuple(actions)), author)

    def annotation_history(self, key, kind) -> tuple[AnnotationRevision, ...]:
        """Every revision of a step's annotation, oldest first (the last is what reading shows)."""
        kind = AnnotationKind(kind)
        info = self.get_session(key.session_id)
        rows = self._query(
            "SELECT revision, created, author, value_json FROM annotations WHERE session_id = ? AND trial = ? AND step = ? "
            "AND kind = ? ORDER BY revision",
            (key.session_id, key.trial, key.index, kind.value),
        )
        if not rows and not self._query_one("SELECT 1 FROM steps WHERE session_id = ? AND trial = ? AND idx = ?",
                                            (key.session_id, key.trial, key.index)):
            raise UnknownSessionError(f"no step {key}")
        out = []
        for rev, created, author, value in rows:
            try:
                d = json.loads(value)
                v = codec.stage1_from_json(d, info.params) if kind is AnnotationKind.STAGE1 else codec.ranking_from_json(d, info.params)
            except (ValueError, TypeError, KeyError) as exc:
                raise CorruptRecordError(f"{key}: {kind.value} revision {rev} does not decode ({exc})", key) from None
            out.append(AnnotationRevision(key, kind, int(rev), float(created), author, v))
        return tuple(out)

    # --- events ---------------------------------------------------------------------------------

    def log_event(self, session_id, kind, payload=None, *, trial=None, step=None, time=None) -> Event:
        """Append to the session's event log (mode changes, stops, faults, target captures, ...)."""
        self.get_session(session_id)
        if not isinstance(kind, str) or not kind:
            raise InvalidRecordError(f"event kind must be a non-empty string, got {kind!r}")
        payload = check_json_dict(payload or {}, f"payload of event {kind!r}")
        t = _now() if time is None else float(time)
        with self._tx() as c:
            eid = self._event(c, session_id, t, kind, payload, trial, step)
        return Event(session_id, eid, t, kind, trial, step, payload)

    def events(self, session_id) -> list[Event]:
        self.get_session(session_id)
        rows = self._query("SELECT id, time, kind, trial, step, payload_json FROM events WHERE session_id = ? ORDER BY id",
                           (session_id,))
        return [Event(session_id, r[0], r[1], r[2], r[3], r[4], json.loads(r[5])) for r in rows]


    # --- targets --------------------------------------------------------------------------------

    _TARGET_COLS = "id, task, object, created, note, session_id, n_points, blob, blob_sha256"

    def save_target(self, task, object_name, cloud, note="", *, session_id=None, created=None) -> TargetInfo:
        """Record ``cloud`` as the newest target of ``object_name`` in ``task`` (earlier ones are kept).

        The blob is written (temporary name, fsync, rename) inside the row's transaction, before it
        commits, so a crash leaves at most an unreferenced file and a repair (which holds the write
        lock) never sees it without its row. With ``session_id`` the capture is also logged there."""
        from hardware.tasks import TaskSpec

        task_name = task.name if isinstance(task, TaskSpec) else str(task)
        for what, name in (("task", task_name), ("object name", object_name)):
            if not isinstance(name, str) or not _ID_RE.match(name):
                raise InvalidRecordError(f"target {what} must be 1-128 letters, digits, '.', '_' or '-', got {name!r}")
        if not isinstance(cloud, PointCloud):
            raise InvalidRecordError(f"a target is a hardware.cloud.PointCloud, got {type(cloud).__name__}")
        if len(cloud) == 0:
            raise InvalidRecordError(f"refusing an empty cloud as the target of {task_name}/{object_name}")
        if not isinstance(note, str):
            raise InvalidRecordError(f"a target note is a string, got {type(note).__name__}")
        if session_id is not None:
            self.get_session(session_id)
        created = time.time() if created is None else float(created)
        data = codec.npz_bytes(codec.observation_arrays(Observation(cloud)))
        digest = codec.sha256(data)
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(created))
        rel = f"targets/{task_name}/{object_name}/{stamp}-{secrets.token_hex(4)}.npz"
        path = self.root / rel
        with self._tx() as c:
            ensure_dir(path.parent)
            atomic_write(path, data)
            cur = c.execute(
                "INSERT INTO targets (task, object, created, note, session_id, blob, blob_sha256, n_points) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (task_name, object_name, created, note, session_id, rel, digest, len(cloud)),
            )
            tid = int(cur.lastrowid)
            if session_id is not None:
                self._event(c, session_id, created, "target_captured",
                            {"target": tid, "task": task_name, "object": object_name, "n_points": len(cloud),
                             "note": note})
        return TargetInfo(tid, task_name, object_name, created, note, session_id, len(cloud), rel, digest, cloud)

    def _target_from_row(self, row: tuple, load: bool) -> TargetInfo:
        info = TargetInfo(int(row[0]), row[1], row[2], float(row[3]), row[4], row[5], int(row[6]), row[7], row[8])
        return dataclasses.replace(info, cloud=self.load_target(info)) if load else info

    def targets(self, task, object_name=None, load=False) -> list[TargetInfo]:
        """Every captured target of ``task`` (of one object when given), oldest first."""
        from hardware.tasks import TaskSpec

        sql, args = f"SELECT {self._TARGET_COLS} FROM targets WHERE task = ?", [task.name if isinstance(task, TaskSpec) else str(task)]
        if object_name is not None:
            sql += " AND object = ?"
            args.append(object_name)
        return [self._target_from_row(r, load) for r in self._query(sql + " ORDER BY id", tuple(args))]

    def latest_target(self, task, object_name, load=True) -> TargetInfo | None:
        """The newest capture for ``object_name`` in ``task`` (its cloud loaded), or None if none was captured."""
        from hardware.tasks import TaskSpec

        row = self._query_one(f"SELECT {self._TARGET_COLS} FROM targets WHERE task = ? AND object = ? ORDER BY id DESC LIMIT 1",
                              (task.name if isinstance(task, TaskSpec) else str(task), object_name))
        return None if row is None else self._target_from_row(row, load)

    def load_target(self, target) -> PointCloud:
        """A target's cloud; a missing or damaged blob raises an error naming the target."""
        where = f"target {target.id} ({target.task}/{target.object})"
        path = self.root / target.blob
        arrays = read_blob(path, target.blob_sha256, where)
        try:
            return codec.observation_from_arrays(arrays).cloud
        except (ValueError, KeyError) as exc:
            raise CorruptBlobError(f"{where}: blob holds invalid arrays ({exc}): {path}", where, path) from None


def _now() -> float:  # log_event's ``time`` parameter shadows the module inside it
    return time.time()


def _with_observation(record: StepRecord, obs) -> StepRecord:
    return dataclasses.replace(record, observation=obs)


def open_store(root: str | os.PathLike | None = None, *, create: bool = True,
               read_only: bool = False) -> SQLiteSessionStore:
    """The store at ``root`` (or ``$DEFORMPAM_SESSIONS``, or ./data/sessions); ``read_only`` for
    commands that only read (never writes, works on read-only media)."""
    return SQLiteSessionStore(root, create=create, read_only=read_only)
