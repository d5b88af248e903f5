"""Blob files written so that a crash never leaves a half-written file under a final name.

Write to a temporary name in the same folder, fsync it, rename over the final name, fsync the
folder. The step's database row, committed afterwards, is what makes a blob part of the store:
a blob without a row is an orphan of a crash and is overwritten when that step is recorded again.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import time
import zipfile
from pathlib import Path

import numpy as np

from sessions.codec import npz_load, sha256
from sessions.errors import CorruptBlobError, MissingBlobError

TEMP_MARK = ".tmp-"


def fsync_dir(path: Path) -> None:
    """Make a rename or creation inside ``path`` durable (no-op where folders cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def ensure_dir(path: Path) -> None:
    """Create ``path`` (and parents) durably."""
    if path.is_dir():
        return
    missing = []
    p = path
    while not p.exists():
        missing.append(p)
        p = p.parent
    path.mkdir(parents=True, exist_ok=True)
    for d in reversed(missing):
        fsync_dir(d.parent)


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that ``path`` holds either nothing/old bytes or all of ``data``."""
    tmp = path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}-{secrets.token_hex(4)}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    os.close(fd)
    os.replace(tmp, path)
    fsync_dir(path.parent)


def read_blob(path: Path, expected_sha256: str | None, key=None) -> dict[str, np.ndarray]:
    """The arrays of a blob, checked against its recorded sha256; errors name the step."""
    where = f"{key}: " if key is not None else ""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MissingBlobError(f"{where}observation blob is missing: {path}", key, path) from None
    if expected_sha256 is not None and sha256(data) != expected_sha256:
        raise CorruptBlobError(f"{where}observation blob does not match its recorded sha256 (damaged?): {path}", key, path)
    try:
        return npz_load(data)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise CorruptBlobError(f"{where}observation blob is not a readable .npz ({exc}): {path}", key, path) from None


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def is_temp_name(name: str) -> bool:
    """A name ``atomic_write`` gives a file before renaming it (never a committed row's blob)."""
    return name.startswith(".") and TEMP_MARK in name


def temp_pid(name: str) -> int:
    """The pid of the process that wrote a temporary file (-1 if the name does not say)."""
    try:
        return int(name.split(TEMP_MARK, 1)[1].split("-", 1)[0])
    except (IndexError, ValueError):
        return -1


def stale_temp(path: Path, max_age_s: float = 3600.0) -> bool:
    """A temporary file whose writer is gone (its pid dead, or the file old enough that the pid was reused)."""
    pid = temp_pid(path.name)
    return pid <= 0 or not pid_alive(pid) or time.time() - path.stat().st_mtime > max_age_s


def sweep_temp_files(folder: Path, max_age_s: float = 3600.0) -> int:
    """Remove temporary files a crashed writer left behind (its process gone, or old). Returns how many."""
    removed = 0
    if not folder.is_dir():
        return 0
    for p in folder.iterdir():
        if not is_temp_name(p.name):
            continue
        try:
            if stale_temp(p, max_age_s):
                p.unlink()
                removed += 1
        except FileNotFoundError:
            continue
    return removed
