"""Per-session writer locks, so a later open can tell a dead writer's open trial from a live one's.

A writer holds ``locks/<session>.lock`` with ``fcntl.flock`` from the moment it opens or continues a
trial until it ends the trial or closes the store. The kernel drops the lock when the process dies
(SIGKILL included), so "the lock can be taken" means "no live process is writing this session",
without trusting pids (which are reused) or clocks. The file's text says who holds or last held it:
``writing`` while held, ``released`` after a clean release; a free lock still saying ``writing`` (or
unreadable) is a writer that died. POSIX only; a store on a network share needs working locks there.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path

from sessions.blobs import pid_alive
from sessions.errors import SessionBusyError

LOCK_DIR = "locks"
WRITING = "writing"
RELEASED = "released"
CLAIM_TIMEOUT_S = 30.0  # a recovering open holds a free lock for one transaction: wait at most that long
OPENING_LOCK = ".opening.lock"  # not a session id (those never start with a dot)
OPENING_TIMEOUT_S = 120.0  # an open creates or upgrades the schema: seconds, even on a busy machine


@dataclass(frozen=True)
class WriterInfo:
    """What a session's lock file says about its writer (informational: liveness is the lock itself)."""

    state: str  # "writing" (held, or its holder died) or "released" (let go cleanly)
    pid: int | None = None
    host: str | None = None
    since: float | None = None  # Unix seconds: when it took the lock (or released it)

    def to_json(self) -> dict:
        return {"state": self.state, "pid": self.pid, "host": self.host, "since": self.since}

    def describe(self) -> str:
        who = f"pid {self.pid}" + (f" on {self.host}" if self.host else "")
        when = "" if self.since is None else time.strftime(" since %Y-%m-%d %H:%M:%S", time.localtime(self.since))
        return who + when


def lock_path(root: Path, session_id: str) -> Path:
    return root / LOCK_DIR / f"{session_id}.lock"


def _read(fd: int) -> WriterInfo | None:
    try:
        d = json.loads(os.pread(fd, 4096, 0).decode())
        return WriterInfo(str(d["state"]), d.get("pid"), d.get("host"), d.get("since"))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None  # empty (killed before writing it), damaged, or not ours


def _write(fd: int, state: str) -> None:
    text = json.dumps({"state": state, "pid": os.getpid(), "host": socket.gethostname(), "since": time.time()})
    os.ftruncate(fd, 0)
    os.pwrite(fd, text.encode(), 0)
    os.fsync(fd)


def _try_flock(fd: int, mode: int) -> bool:
    try:
        fcntl.flock(fd, mode | fcntl.LOCK_NB)
        return True
    except OSError as exc:
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return False
        raise


class SessionLock:
    """A held lock on one session's lock file; ``release`` (or process death) lets it go."""

    def __init__(self, path: Path, fd: int, previous: WriterInfo | None):
        self.path = path
        self._fd: int | None = fd
        self.previous = previous  # what the file said when the lock was taken

    @property
    def held(self) -> bool:
        return self._fd is not None

    def mark_writing(self) -> None:
        assert self._fd is not None
        _write(self._fd, WRITING)

    def release(self, clean: bool = True) -> None:
        """Let go; ``clean`` records that this writer left on purpose (its open trial may be resumed)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            if clean:
                with contextlib.suppress(OSError):
                    _write(fd, RELEASED)
        finally:
            os.close(fd)  # closing the descriptor drops the flock


def try_lock(root: Path, session_id: str) -> SessionLock | None:
    """The session's lock if no live process holds it (created when missing), else None. Never waits."""
    path = lock_path(root, session_id)
    path.parent.mkdir(exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    if not _try_flock(fd, fcntl.LOCK_EX):
        os.close(fd)
        return None
    return SessionLock(path, fd, _read(fd))


def claim(root: Path, session_id: str, timeout_s: float | None = None) -> SessionLock:
    """Take the session's lock as its writer, waiting out a recovering open; a live writer is refused."""
    end = time.monotonic() + (CLAIM_TIMEOUT_S if timeout_s is None else timeout_s)
    while True:
        lock = try_lock(root, session_id)
        if lock is not None:
            lock.mark_writing()
            return lock
        holder = probe(root, session_id)[1]
        if _live_writer(holder) or time.monotonic() >= end:
            who = f" ({holder.describe()})" if holder is not None and holder.state == WRITING else ""
            raise SessionBusyError(
                f"session {session_id} is being recorded by another writer{who}: one writer per session. "
                "Wait for that run to end, or record into a new session."
            )
        time.sleep(0.01)


@contextlib.contextmanager
def opening(root: Path, timeout_s: float = OPENING_TIMEOUT_S):
    """Hold the root's opening lock while a writer connects, switches to WAL and creates or upgrades
    the schema. SQLite answers "database is locked" at once (no busy wait) to some of these steps when
    several connections do them on a fresh file together; one opener at a time never meets that."""
    path = root / LOCK_DIR / OPENING_LOCK
    path.parent.mkdir(exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        end = time.monotonic() + timeout_s
        while not _try_flock(fd, fcntl.LOCK_EX):
            if time.monotonic() >= end:
                raise SessionBusyError(
                    f"another process has been opening the session store at {root} for {timeout_s:.0f} s "
                    f"(it holds {path}): is it stuck? Stop it, or retry once it has finished."
                )
            time.sleep(0.01)
        yield
    finally:
        os.close(fd)


def _live_writer(info: WriterInfo | None) -> bool:
    """The holder is a recording process on this host (not an open recovering a dead writer's trial,
    which holds the lock for a moment without writing the file)."""
    return (info is not None and info.state == WRITING and info.host == socket.gethostname()
            and isinstance(info.pid, int) and pid_alive(info.pid))


def probe(root: Path, session_id: str) -> tuple[bool, WriterInfo | None]:
    """(a live process holds the lock, what the file says), without writing anything: read-only stores
    can be probed. A missing lock file means no writer of this version ever held it."""
    path = lock_path(root, session_id)
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return False, None
    try:
        info = _read(fd)
        if not _try_flock(fd, fcntl.LOCK_SH):
            return True, info
        return False, info
    finally:
        os.close(fd)
