"""Blob files of the store: read back against their sha256, and the temporary files of crashed writers swept.

Blobs are written with ``hardware.files.atomic_write`` (a temporary name in the same folder, fsync,
rename over the final name, fsync the folder). The step's database row, committed afterwards, is
what makes a blob part of the store: a blob without a row is an orphan of a crash and is overwritten
when that step is recorded again.
"""

from __future__ import annotations

import os
import time
import zipfile
from pathlib import Path

import numpy as np

from hardware.files import is_temp_name, temp_pid
from sessions.codec import npz_load, sha256
from sessions.errors import CorruptBlobError, MissingBlobError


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
