"""Durable file writes: a file or folder under its final name is either absent/old or complete.

One implementation for every layer (checkpoints, training states, session blobs, exports):

- ``atomic_write(path, data)``: write to a temporary name in the same folder, fsync the file,
  rename it over ``path`` (atomic on POSIX), fsync the folder so the rename itself survives a
  power cut. A crash at any moment leaves ``path`` with its old bytes or all of the new ones, plus
  at most a temporary file (``is_temp_name``) that a later sweep may remove.
- ``atomic_folder(path)``: build a whole folder under a hidden sibling name, fsync every file and
  folder in it, rename it to ``path`` and fsync the parent.
- ``ensure_dir(path)``: ``mkdir -p`` whose new entries are fsynced into their parents.

Without the fsyncs a rename can reach the disk before the data it names: after a power cut the
file exists under its final name but is empty.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

#: Marks the temporary name of a file ``atomic_write`` has not renamed yet: ``.<name>.tmp-<pid>-<hex>``.
TEMP_MARK = ".tmp-"
#: Marks the hidden sibling ``atomic_folder`` builds a folder in: ``.<name>.partial-<hex>``.
PARTIAL_MARK = ".partial-"


def fsync_dir(path: str | os.PathLike) -> None:
    """Make a rename or creation inside ``path`` durable (a no-op where folders cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse fsync on a folder; the rename is then as durable as they allow
        pass
    finally:
        os.close(fd)


def ensure_dir(path: str | os.PathLike) -> None:
    """Create ``path`` and its missing parents, each new entry fsynced into its parent."""
    path = Path(path)
    if path.is_dir():
        return
    missing = []
    p = path
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    path.mkdir(parents=True, exist_ok=True)
    for d in reversed(missing):
        fsync_dir(d.parent)


def temp_name(path: Path) -> Path:
    """A fresh temporary name beside ``path`` that ``is_temp_name`` recognises and ``temp_pid`` reads."""
    return path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}-{secrets.token_hex(4)}")


def is_temp_name(name: str) -> bool:
    """A name ``atomic_write`` gives a file before renaming it (never a final name)."""
    return name.startswith(".") and TEMP_MARK in name


def temp_pid(name: str) -> int:
    """The pid of the process that wrote a temporary file (-1 if the name does not say)."""
    try:
        return int(name.split(TEMP_MARK, 1)[1].split("-", 1)[0])
    except (IndexError, ValueError):
        return -1


def atomic_write(path: str | os.PathLike, data: bytes, mode: int = 0o644) -> None:
    """Write ``data`` to ``path`` durably: ``path`` holds either its old bytes (or nothing) or all of ``data``.

    The file is created with ``mode`` (less the process umask, as ``open`` does); the folder is created
    when missing. On any error, the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    ensure_dir(path.parent)
    tmp = temp_name(path)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        try:
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)


def fsync_tree(root: str | os.PathLike) -> None:
    """fsync every file and folder under ``root`` (files first, then their folders, ``root`` last)."""
    for folder, _dirs, files in os.walk(root, topdown=False):
        for name in files:
            p = os.path.join(folder, name)
            if os.path.islink(p):
                continue
            fd = os.open(p, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(folder)


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike, *, replace: Callable[[Path], None] | None = None) -> Iterator[Path]:
    """Build the folder ``path`` in one step: yields a hidden sibling folder to fill, then makes it ``path``.

    When the block ends normally every file and folder built is fsynced, the folder is renamed to
    ``path`` and the parent fsynced. ``path`` must be absent or an empty folder, unless ``replace`` is
    given: it is then called with ``path`` (when it exists) just before the rename, to move the old
    folder out of the way (e.g. ``shutil.rmtree``). When the block raises, the sibling is removed and
    ``path`` is left as it was.
    """
    out = Path(path)
    ensure_dir(out.parent)
    tmp = out.parent / f".{out.name}{PARTIAL_MARK}{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        yield tmp
        fsync_tree(tmp)
        if out.exists():
            if replace is not None:
                replace(out)
            else:
                out.rmdir()  # only an empty folder may be replaced; anything else raises OSError
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fsync_dir(out.parent)
