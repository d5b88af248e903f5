"""The store's SQLite schema: the tables of each version, the creation of a new store and the upgrade of
an older one. Kept apart from the code that reads and writes the rows: the file format is this module.

Each version only adds tables (1: sessions, trials, steps, annotations, events; 2: + targets;
3: + trial_finals), so an upgrade never rewrites what an older version wrote.
"""

from __future__ import annotations

import sqlite3
import time

from hardware.version import code_version as running_code_version

SCHEMA_VERSION = 3  # 1: sessions, trials, steps, annotations, events; 2: + targets; 3: + trial_finals

SCHEMA_V1 = """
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
SCHEMA_V2 = """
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
SCHEMA_V3 = """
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
TABLES = {"meta", "sessions", "trials", "steps", "annotations", "events", "targets", "trial_finals"}


def table_names(conn: sqlite3.Connection) -> set[str]:
    return {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}


def _execute_script(conn: sqlite3.Connection, schema: str) -> None:
    for stmt in schema.split(";"):
        if stmt.strip():
            conn.execute(stmt)


def create_schema(conn: sqlite3.Connection) -> set[str]:
    """Create the tables, unless another process did so first (checked under the write lock)."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        tables = table_names(conn)
        if tables:
            conn.execute("ROLLBACK")
            return tables
        _execute_script(conn, SCHEMA_V1 + SCHEMA_V2 + SCHEMA_V3)
        conn.executemany(
            "INSERT INTO meta (key, value) VALUES (?, ?)",
            [("schema_version", str(SCHEMA_VERSION)), ("created", repr(time.time())),
             ("code_version", str(running_code_version()))],
        )
        conn.execute("COMMIT")
    except BaseException:
        if conn.in_transaction:
            conn.execute("ROLLBACK")
        raise
    return set(TABLES) | {"sqlite_sequence"}


def migrate(conn: sqlite3.Connection) -> set[str]:
    """Bring an older store up to ``SCHEMA_VERSION`` in one transaction (only adds tables, so
    what an older version wrote stays as it was); another process may have done it first."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        version = int(conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0])
        for since, schema in ((2, SCHEMA_V2), (3, SCHEMA_V3)):
            if version < since:
                _execute_script(conn, schema)
        conn.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),))
        conn.execute("COMMIT")
    except BaseException:
        if conn.in_transaction:
            conn.execute("ROLLBACK")
        raise
    return table_names(conn)
