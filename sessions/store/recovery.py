"""After a crash (decision 0025): the cheap recovery of every writable open, and ``check`` / ``repair``
(``deformpam sessions check [--repair]``).

A trial whose writer died is ended ``interrupted``; a file is only removed after a write transaction,
which no step is between its blob and its commit, has shown that no committed row refers to it.
"""

from __future__ import annotations

import time

from hardware.files import is_temp_name
from sessions import locks
from sessions.blobs import stale_temp
from sessions.integrity import IntegrityReport, Interruption, RepairReport, full_check, list_files, referenced
from sessions.locks import WriterInfo
from sessions.records import TrialOutcome
from sessions.store.core import StoreCore
from sessions.store.journal import append_event
from sessions.store.recording import ENDED, trial_row


class Recovery:
    """``store.recovery``: dead writers' trials, orphan blobs and temporary files."""

    def __init__(self, core: StoreCore):
        self._core = core
        self.interrupted: tuple[Interruption, ...] = ()  # dead writers' trials this open marked interrupted

    def recover_at_open(self) -> None:
        """What a writable open does before anything else: ``recover``, remembered in ``interrupted``."""
        self.interrupted = self.recover()

    def recover(self) -> tuple[Interruption, ...]:
        """The cheap check of every writable open: an open trial whose session lock is free, and that
        its writer did not release cleanly, belongs to a writer that died; mark it ``interrupted``.
        Reads no blob and lists only those sessions' folders. A live writer's trial is never touched."""
        core = self._core
        out = []
        for sid, idx in core.query("SELECT session_id, idx FROM trials WHERE ended IS NULL ORDER BY session_id, idx"):
            if sid in core.claims:
                continue
            try:
                lock = locks.try_lock(core.root, sid)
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

    def _interrupt(self, sid: str, trial: int, writer: WriterInfo | None) -> Interruption | None:
        """End a dead writer's trial as ``interrupted`` (with events), removing its temporary files, the
        blob of the step it did not commit and the final observation of an end it did not commit, once this
        transaction has shown no row refers to them."""
        core = self._core
        t = time.time()
        removed: list[str] = []
        with core.tx() as c:
            row = trial_row(c, sid, trial)
            if row is None or row[ENDED] is not None:
                return None  # another open recovered it first
            n = c.execute("SELECT COUNT(*) FROM steps WHERE session_id = ? AND trial = ?", (sid, trial)).fetchone()[0]
            folder = core.blob_dir(sid)
            candidates = [p for p in folder.iterdir() if is_temp_name(p.name)] if folder.is_dir() else []
            candidates += [core.root / core.blob_rel(sid, trial, n), core.root / core.final_rel(sid, trial)]
            for p in candidates:
                rel = p.relative_to(core.root).as_posix()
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
            append_event(c, sid, t, "trial_ended", {"outcome": TrialOutcome.INTERRUPTED.value}, trial=trial)
            append_event(c, sid, t, "trial_interrupted",
                         {"steps": n, "writer": None if writer is None else writer.to_json(), "removed": removed},
                         trial=trial)
        return Interruption(sid, trial, int(n), writer, tuple(removed))

    def check(self) -> IntegrityReport:
        """The full check: SQLite's integrity_check, every blob against its sha256, orphan blobs,
        temporary files, open trials and whether their writers live. Reads only: works read-only."""
        with self._core.lock:
            return full_check(self._core.conn, self._core.root)

    def repair(self) -> RepairReport:
        """Mark dead writers' trials interrupted, then remove orphan blobs and temporary files: each
        only after the write transaction (which no step is between its blob and its commit) has shown
        that no committed row refers to it. Missing or damaged blobs cannot be repaired (see ``check``)."""
        core = self._core
        interrupted = self.interrupted + self.recover()
        blobs, temps = list_files(core.root)
        removed: list[str] = []
        kept: list[str] = []
        with core.tx() as c:
            refs = referenced(c)
            sessions = {r[0] for r in c.execute("SELECT id FROM sessions")}
            for rel in blobs + temps:
                if rel in refs:
                    continue  # committed since the listing
                p = core.root / rel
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
                append_event(c, sid, time.time(), "store_repaired", {"removed": files})
        return RepairReport(interrupted, tuple(removed), tuple(kept), self.check())
