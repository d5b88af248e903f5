"""What every part of the store shares: the root and its files, the one SQLite connection (opened,
checked, upgraded), its transactions and the writer locks of the sessions this store writes.

The parts (``catalog``, ``recording``, ``annotations``, ``journal``, ``targets``, ``recovery``) hold
no connection of their own: each writes through ``StoreCore.tx`` and reads through ``query``, so the
store keeps one lock around the connection and one place that turns SQLite's errors into the store's.
"""

from __future__ import annotations

import os
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from hardware.files import ensure_dir
from hardware.version import code_version as running_code_version
from sessions import codec, locks
from sessions.blobs import read_blob
from sessions.errors import (
    CorruptBlobError,
    SchemaVersionError,
    StoreCorruptError,
    StoreLocationError,
    StoreNotFoundError,
    StoreReadOnlyError,
)
from sessions.integrity import final_blob_rel
from sessions.records import Observation
from sessions.store.schema import SCHEMA_V3, SCHEMA_VERSION, TABLES, create_schema, migrate, table_names

DB_NAME = "sessions.db"
ENV_VAR = "DEFORMPAM_SESSIONS"
DEFAULT_ROOT = Path("data/sessions")
_WHERE = f"(--sessions DIR or ${ENV_VAR})"


def default_root(explicit: str | os.PathLike | None = None) -> Path:
    """The sessions root: ``explicit`` (``--sessions DIR``), else ``$DEFORMPAM_SESSIONS``, else ./data/sessions."""
    if explicit is not None and str(explicit) != "":
        return Path(explicit)
    env = os.environ.get(ENV_VAR)
    return Path(env) if env else DEFAULT_ROOT


class StoreCore:
    """The opened store: its folder checked, its database opened (read-only or upgraded for writing).

    ``create=False`` refuses a root without a store; ``read_only=True`` opens the database read-only and
    never writes (no schema, no migration), so a store on read-only media can still be read.
    """

    def __init__(self, root: str | os.PathLike | None = None, *, create: bool = True, read_only: bool = False):
        self.root = default_root(root)
        self.db_path = self.root / DB_NAME
        self.read_only = read_only
        if self.root.exists() and not self.root.is_dir():
            raise StoreLocationError(f"{self.root} is a file, not a sessions folder: give {_WHERE} a folder "
                                     "(new or holding a sessions.db)")
        if self.db_path.exists() and not self.db_path.is_file():
            raise StoreLocationError(f"{self.db_path} is not a file: {self.root} is not a session store; "
                                     f"give {_WHERE} another folder")
        if not self.db_path.exists():
            if not create or read_only:
                raise StoreNotFoundError(f"no session store at {self.root} (no {DB_NAME}): nothing recorded there yet")
            try:
                ensure_dir(self.root)
            except OSError as exc:
                raise StoreLocationError(f"cannot create the sessions folder {self.root}: {exc.strerror or exc}. "
                                         f"Record into a writable folder {_WHERE}") from None
        elif read_only and self.db_path.stat().st_size == 0:
            raise StoreNotFoundError(f"{self.db_path} is empty (0 bytes): no session store was written there yet "
                                     "(nothing was changed)")
        if not read_only:
            self._require_writable()
        self.lock = threading.RLock()  # around every use of the connection (readers on other threads too)
        self.claims: dict[str, locks.SessionLock] = {}  # sessions this store is the writer of
        self.conn = self._open()

    # --- errors ------------------------------------------------------------------------------------

    def _require_writable(self) -> None:
        """Refuse a writer up front, by path, where the folder or the database cannot be written
        (read-only media, permissions): otherwise SQLite fails at the first write, mid-run."""
        blocked = [p for p in (self.root, self.db_path) if p.exists() and not os.access(p, os.W_OK)]
        if blocked:
            raise self.read_only_error(f"{blocked[0]} is not writable")

    def read_only_error(self, why: str) -> StoreReadOnlyError:
        return StoreReadOnlyError(
            f"the session store at {self.root} is read-only ({why}): recording needs a writable store. Make it "
            f"writable, or record into another folder (--sessions DIR or ${ENV_VAR}); a read-only store can "
            "still be listed, shown and exported (deformpam sessions list / show / export)."
        )

    def corrupt_error(self, why: str) -> StoreCorruptError:
        return StoreCorruptError(
            f"{self.db_path} is not a readable deformpam session store ({why}). "
            f"Move it aside and restore it from a backup or an export; nothing was changed."
        )

    # --- opening -----------------------------------------------------------------------------------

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
        if self.read_only:
            return self._open_unlocked()
        with locks.opening(self.root):
            return self._open_unlocked()

    def _open_unlocked(self) -> sqlite3.Connection:
        try:
            conn = self._connect()
        except sqlite3.Error as exc:
            raise self.corrupt_error(str(exc)) from None
        try:
            conn.execute("PRAGMA foreign_keys = ON")
            if not self.read_only:
                conn.execute("PRAGMA journal_mode = WAL").fetchone()
                conn.execute("PRAGMA synchronous = FULL")
            check = conn.execute("PRAGMA quick_check").fetchone()[0]
            if check != "ok":
                raise self.corrupt_error(f"integrity check: {check}")
            tables = table_names(conn)
            if not tables and self.read_only:
                raise self.corrupt_error("a SQLite file without any tables")
            if not tables:
                tables = create_schema(conn)
            if "meta" not in tables:
                raise self.corrupt_error(f"a SQLite file without the store's tables; it has {sorted(tables)}")
            row = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        except sqlite3.DatabaseError as exc:
            conn.close()
            if "readonly" in str(exc) or "read-only" in str(exc):
                raise self.read_only_error(str(exc)) from None
            raise self.corrupt_error(str(exc)) from None
        except StoreCorruptError:
            conn.close()
            raise
        try:
            version = int(row[0]) if row else None
        except ValueError:
            version = None
        try:
            tables = self._bring_up_to_date(conn, version, tables)
        except BaseException:
            conn.close()
            raise
        missing = TABLES - tables
        if missing:
            conn.close()
            raise self.corrupt_error(f"tables missing: {sorted(missing)}")
        return conn

    def _bring_up_to_date(self, conn: sqlite3.Connection, version: int | None, tables: set[str]) -> set[str]:
        """Refuse a version this code cannot read; upgrade an older one (writers) or view it as the
        current one (readers of version 2). The tables the connection then sees."""
        if version is None:
            raise self.corrupt_error("no readable schema_version in its meta table")
        if version > SCHEMA_VERSION:
            raise SchemaVersionError(
                f"{self.db_path} was written with session schema version {version}; this deformpam "
                f"({running_code_version()}) reads up to version {SCHEMA_VERSION}. Upgrade deformpam to open it."
            )
        if version < 1:
            raise SchemaVersionError(f"{self.db_path} has unknown session schema version {version}")
        if version == 2 and self.read_only and "trial_finals" not in tables:
            # Version 3 only adds the trials' final observations: a reader sees a version-2 store as one
            # without any, through an empty table in the connection's own temporary (in-memory) database.
            # Nothing is written; the first writable open upgrades the file.
            try:
                conn.execute(SCHEMA_V3.replace("CREATE TABLE", "CREATE TEMP TABLE"))
            except sqlite3.DatabaseError as exc:
                raise self.corrupt_error(str(exc)) from None
            return tables | {"trial_finals"}
        if version < SCHEMA_VERSION and self.read_only:
            raise SchemaVersionError(f"{self.db_path} uses session schema version {version}; reading it needs the "
                                     f"upgrade to {SCHEMA_VERSION}, which writes: open it once where it is writable "
                                     "(any recording command upgrades it)")
        if version < SCHEMA_VERSION:
            return migrate(conn)
        return tables

    @property
    def schema_version(self) -> int:
        return int(self.query_one("SELECT value FROM meta WHERE key = 'schema_version'")[0])

    def close(self) -> None:
        """Close the database and let go of the sessions this store writes: a clean release, so a
        trial left open here stays open for ``resume`` (a writer that dies instead is interrupted)."""
        with self.lock:
            try:
                for lock in self.claims.values():
                    lock.release(clean=True)
                self.claims.clear()
            finally:
                self.conn.close()

    # --- transactions and queries ------------------------------------------------------------------

    @contextmanager
    def tx(self) -> Iterator[sqlite3.Connection]:
        """One write transaction (``BEGIN IMMEDIATE``: it waits for other writers), rolled back on any error."""
        with self.lock:
            if self.read_only:
                raise self.read_only_error("it was opened read-only, for reading")
            try:
                self.conn.execute("BEGIN IMMEDIATE")
            except sqlite3.OperationalError as exc:
                if "readonly" in str(exc):
                    raise self.read_only_error(str(exc)) from None
                raise
            try:
                yield self.conn
            except sqlite3.OperationalError as exc:
                self.conn.execute("ROLLBACK")
                if "readonly" in str(exc):
                    raise self.read_only_error(str(exc)) from None
                raise
            except BaseException:
                self.conn.execute("ROLLBACK")
                raise
            self.conn.execute("COMMIT")

    def query(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self.lock:
            return self.conn.execute(sql, args).fetchall()

    def query_one(self, sql: str, args: tuple = ()) -> tuple | None:
        with self.lock:
            return self.conn.execute(sql, args).fetchone()

    # --- writers -----------------------------------------------------------------------------------

    def claim(self, session_id: str) -> None:
        """Become the session's writer (its lock) before writing a trial or step; a live other writer
        is refused with ``SessionBusyError``."""
        with self.lock:
            if session_id not in self.claims:
                try:
                    self.claims[session_id] = locks.claim(self.root, session_id)
                except OSError as exc:
                    raise self.read_only_error(f"cannot take the writer lock {locks.lock_path(self.root, session_id)}: "
                                               f"{exc.strerror or exc}") from None

    def release(self, session_id: str) -> None:
        with self.lock:
            lock = self.claims.pop(session_id, None)
            if lock is not None:
                lock.release(clean=True)

    # --- files -------------------------------------------------------------------------------------

    def blob_dir(self, session_id: str) -> Path:
        return self.root / "blobs" / session_id

    @staticmethod
    def blob_rel(session_id: str, trial: int, index: int) -> str:
        """Where a step's observation blob lies, relative to the root (the ``steps.blob`` column)."""
        return f"blobs/{session_id}/t{trial:04d}-s{index:04d}.npz"

    @staticmethod
    def final_rel(session_id: str, trial: int) -> str:
        return final_blob_rel(session_id, trial)

    def read_observation(self, rel: str, sha256: str, where, what: str) -> Observation:
        """The observation in a blob (a step's, a trial's final, a target's), read against its sha256;
        a missing or damaged one raises an error naming ``where`` (``what``: how the message names it)."""
        path = self.root / rel
        arrays = read_blob(path, sha256, where)
        try:
            return codec.observation_from_arrays(arrays)
        except (ValueError, KeyError) as exc:
            raise CorruptBlobError(f"{where}: {what} invalid arrays ({exc}): {path}", where, path) from None
