"""What ``deformpam sessions check`` finds, and what ``--repair`` may remove.

A crash leaves three kinds of debris (issue 13): an orphan blob (a writer killed between renaming a
step's blob, or a trial's final observation, and committing its row), temporary files (killed while writing one), and a trial left
open. The full check reads every blob against its recorded sha256 and runs SQLite's
``integrity_check``; the store's open does only the cheap part (trials whose writer is gone). Files
are only ever removed after a transaction that excludes writers has shown that no row refers to them.
"""

from __future__ import annotations

import hashlib
import os
import sqlite3
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from hardware.files import is_temp_name, temp_pid
from sessions.locks import RELEASED, WriterInfo, probe

BLOB_DIRS = ("blobs", "targets")  # where the store writes files that rows refer to
LIVE, GONE, LEFT_OPEN = "live", "gone", "left open"


@dataclass(frozen=True)
class BlobProblem:
    """A committed row whose file is missing or does not hash to its recorded sha256."""

    path: str  # relative to the store's root
    owner: str  # "session S trial T step I", "session S trial T final observation" or "target N (task/object)"
    problem: str  # "missing" or "sha256 mismatch"

    def to_json(self) -> dict:
        return {"path": self.path, "owner": self.owner, "problem": self.problem}


@dataclass(frozen=True)
class OpenTrial:
    """A trial without an end. ``writer``: ``live`` (a process holds the session's lock: never touched),
    ``gone`` (its writer died: the next writable open marks it interrupted), ``left open`` (its writer
    closed the store cleanly: it may be resumed)."""

    session_id: str
    trial: int
    steps: int
    writer: str
    holder: WriterInfo | None = None

    def to_json(self) -> dict:
        return {"session": self.session_id, "trial": self.trial, "steps": self.steps, "writer": self.writer,
                "holder": None if self.holder is None else self.holder.to_json()}


@dataclass(frozen=True)
class Interruption:
    """A dead writer's trial that the store's open marked ``interrupted`` (and what it removed)."""

    session_id: str
    trial: int
    steps: int  # the steps it had committed: all of them kept
    writer: WriterInfo | None  # what its lock file said (None: a writer that took no lock)
    removed: tuple[str, ...] = ()  # its temporary files and the blob of the step it did not commit

    def to_json(self) -> dict:
        return {"session": self.session_id, "trial": self.trial, "steps": self.steps,
                "writer": None if self.writer is None else self.writer.to_json(), "removed": list(self.removed)}


@dataclass(frozen=True)
class IntegrityReport:
    """The whole store, checked. ``ok`` when nothing needs attention (a live writer's trial does not)."""

    root: Path
    sqlite: tuple[str, ...] = ()  # SQLite's integrity_check and foreign_key_check findings
    blobs_checked: int = 0
    missing: tuple[BlobProblem, ...] = ()
    corrupt: tuple[BlobProblem, ...] = ()
    orphans: tuple[str, ...] = ()  # blob files that no row refers to
    temp_files: tuple[str, ...] = ()
    open_trials: tuple[OpenTrial, ...] = ()

    @property
    def dead_trials(self) -> tuple[OpenTrial, ...]:
        return tuple(t for t in self.open_trials if t.writer == GONE)

    @property
    def repairable(self) -> bool:
        return bool(self.orphans or self.temp_files or self.dead_trials)

    @property
    def ok(self) -> bool:
        return not (self.sqlite or self.missing or self.corrupt or self.repairable)

    def to_json(self) -> dict:
        return {"root": str(self.root), "ok": self.ok, "sqlite": list(self.sqlite), "blobs_checked": self.blobs_checked,
                "missing": [p.to_json() for p in self.missing], "corrupt": [p.to_json() for p in self.corrupt],
                "orphans": list(self.orphans), "temp_files": list(self.temp_files),
                "open_trials": [t.to_json() for t in self.open_trials]}


@dataclass(frozen=True)
class RepairReport:
    """What ``repair`` did: trials the open marked interrupted, files removed or kept, the check after."""

    interrupted: tuple[Interruption, ...]
    removed: tuple[str, ...]
    kept: tuple[str, ...]  # temporary files a live process may still be writing
    after: IntegrityReport = field(repr=False)

    def to_json(self) -> dict:
        return {"interrupted": [i.to_json() for i in self.interrupted], "removed": list(self.removed),
                "kept": list(self.kept), "after": self.after.to_json()}


def list_files(root: Path) -> tuple[list[str], list[str]]:
    """(blob files, temporary files) under the store's blob folders, as root-relative posix paths."""
    blobs, temps = [], []
    for top in BLOB_DIRS:
        for folder, _, names in os.walk(root / top):
            for name in names:
                rel = (Path(folder) / name).relative_to(root).as_posix()
                if is_temp_name(name):
                    temps.append(rel)
                elif name.endswith(".npz"):
                    blobs.append(rel)
    return sorted(blobs), sorted(temps)


def final_blob_rel(session_id: str, trial: int) -> str:
    """Where a trial's final observation is written, relative to the store's root (schema version 3)."""
    return f"blobs/{session_id}/t{trial:04d}-final.npz"


def referenced(conn: sqlite3.Connection) -> set[str]:
    """Every blob path a committed row refers to (steps, targets, trials' final observations)."""
    return {r[0] for r in conn.execute("SELECT blob FROM steps UNION SELECT blob FROM targets "
                                       "UNION SELECT blob FROM trial_finals")}


def sqlite_findings(conn: sqlite3.Connection) -> tuple[str, ...]:
    """SQLite's full ``integrity_check`` and ``foreign_key_check``, as messages (empty: intact)."""
    found = [r[0] for r in conn.execute("PRAGMA integrity_check") if r[0] != "ok"]
    found += [f"foreign key: {table} row {rowid} refers to a missing {parent} row"
              for table, rowid, parent, _ in conn.execute("PRAGMA foreign_key_check")]
    return tuple(found)


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def check_blobs(conn: sqlite3.Connection, root: Path) -> tuple[int, list[BlobProblem], list[BlobProblem]]:
    """Read every committed row's blob and hash it: (how many, missing, corrupt)."""
    rows: Iterable = conn.execute(
        "SELECT 'session ' || session_id || ' trial ' || trial || ' step ' || idx, blob, blob_sha256 FROM steps "
        "UNION ALL SELECT 'target ' || id || ' (' || task || '/' || object || ')', blob, blob_sha256 FROM targets "
        "UNION ALL SELECT 'session ' || session_id || ' trial ' || trial || ' final observation', blob, blob_sha256 "
        "FROM trial_finals"
    ).fetchall()
    missing, corrupt, n = [], [], 0
    for owner, rel, digest in rows:
        n += 1
        try:
            ok = _sha256_file(root / rel) == digest
        except FileNotFoundError:
            missing.append(BlobProblem(rel, owner, "missing"))
            continue
        except OSError as exc:
            corrupt.append(BlobProblem(rel, owner, f"unreadable ({exc.strerror or exc})"))
            continue
        if not ok:
            corrupt.append(BlobProblem(rel, owner, "sha256 mismatch"))
    return n, missing, corrupt


def open_trials(conn: sqlite3.Connection, root: Path) -> list[OpenTrial]:
    """Every trial without an end, with whether its session's writer is alive (the lock, not a pid)."""
    rows = conn.execute(
        "SELECT t.session_id, t.idx, (SELECT COUNT(*) FROM steps s WHERE s.session_id = t.session_id AND s.trial = t.idx) "
        "FROM trials t WHERE t.ended IS NULL ORDER BY t.session_id, t.idx"
    ).fetchall()
    out = []
    for sid, idx, n in rows:
        live, info = probe(root, sid)
        writer = LIVE if live else (LEFT_OPEN if info is not None and info.state == RELEASED else GONE)
        out.append(OpenTrial(sid, int(idx), int(n), writer, info))
    return out


def in_flight(trials: Iterable[OpenTrial]) -> tuple[set[str], set[tuple[str, int]]]:
    """What a live writer may be writing right now: the blob of each live trial's next step and its final
    observation (the trial ending), and (session folder, pid) of its temporary files. The check does not
    call these debris."""
    blobs, temps = set(), set()
    for t in trials:
        if t.writer == LIVE:
            blobs.add(f"blobs/{t.session_id}/t{t.trial:04d}-s{t.steps:04d}.npz")
            blobs.add(final_blob_rel(t.session_id, t.trial))
            if t.holder is not None and t.holder.pid is not None:
                temps.add((f"blobs/{t.session_id}", int(t.holder.pid)))
    return blobs, temps


def full_check(conn: sqlite3.Connection, root: Path) -> IntegrityReport:
    """Everything: SQLite, every blob's sha256, orphans, temporary files, open trials.

    Files are listed before the rows are read, so a step that commits in between is seen as referenced;
    a live writer's step in flight (written, not yet committed) is not reported."""
    blobs, temps = list_files(root)
    sqlite = sqlite_findings(conn)
    trials = open_trials(conn, root)
    refs = referenced(conn)
    n, missing, corrupt = check_blobs(conn, root)
    flying_blobs, flying_temps = in_flight(trials)
    orphans = [b for b in blobs if b not in refs and b not in flying_blobs]
    temp_files = [t for t in temps if (t.rsplit("/", 1)[0], temp_pid(t.rsplit("/", 1)[1])) not in flying_temps]
    return IntegrityReport(root, sqlite, n, tuple(missing), tuple(corrupt), tuple(orphans), tuple(temp_files),
                           tuple(trials))
