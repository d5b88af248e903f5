"""hardware.files: the one durable write that checkpoints, training states and the session store share."""

from __future__ import annotations

import os
import shutil
import stat

import pytest

from hardware import files
from hardware.files import atomic_folder, atomic_write, ensure_dir, is_temp_name, temp_pid


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def listing(folder):
    return sorted(p.name for p in folder.iterdir())


def test_atomic_write_writes_the_bytes_with_the_mode_and_leaves_no_temp_file(tmp_path, umask_022):
    target = tmp_path / "a" / "b" / "model.safetensors"  # missing folders are created
    atomic_write(target, b"x" * 100_000)
    assert target.read_bytes() == b"x" * 100_000
    assert stat.S_IMODE(target.stat().st_mode) == 0o644  # shared, although a temporary file started it
    assert listing(target.parent) == ["model.safetensors"]
    atomic_write(target, b"new", mode=0o600)
    assert target.read_bytes() == b"new" and stat.S_IMODE(target.stat().st_mode) == 0o600
    assert listing(target.parent) == ["model.safetensors"]


def test_atomic_write_fsyncs_the_file_before_the_rename_and_the_folder_after(tmp_path, monkeypatch):
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", stat.S_ISDIR(os.fstat(fd).st_mode)))
        real_fsync(fd)

    def replace(a, b):
        events.append(("replace", None))
        real_replace(a, b)

    monkeypatch.setattr(files.os, "fsync", fsync)
    monkeypatch.setattr(files.os, "replace", replace)
    atomic_write(tmp_path / "f.json", b"{}")
    assert events == [("fsync", False), ("replace", None), ("fsync", True)]


class Boom(Exception):
    pass


def test_a_failed_write_leaves_the_old_file_and_no_temp_file(tmp_path, monkeypatch):
    target = tmp_path / "policy.json"
    atomic_write(target, b"old")

    def failing_fsync(fd):
        raise Boom("disk full")

    monkeypatch.setattr(files.os, "fsync", failing_fsync)
    with pytest.raises(Boom):
        atomic_write(target, b"new")
    assert target.read_bytes() == b"old"
    assert listing(tmp_path) == ["policy.json"]


def test_a_failed_rename_leaves_no_temp_file(tmp_path):
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "x").write_text("a folder that cannot be replaced by a file")
    with pytest.raises(OSError):
        atomic_write(tmp_path / "taken", b"data")
    assert listing(tmp_path) == ["taken"]


def test_temporary_names_are_recognised_and_carry_the_writer_pid(tmp_path):
    name = files.temp_name(tmp_path / "t0000-s0001.npz").name
    assert is_temp_name(name) and temp_pid(name) == os.getpid()
    assert not is_temp_name("t0000-s0001.npz") and temp_pid("t0000-s0001.npz") == -1


def test_ensure_dir_creates_the_missing_parents(tmp_path):
    ensure_dir(tmp_path / "x" / "y" / "z")
    assert (tmp_path / "x" / "y" / "z").is_dir()
    ensure_dir(tmp_path / "x" / "y" / "z")  # already there: nothing to do


def test_atomic_folder_appears_whole_with_everything_fsynced(tmp_path, monkeypatch):
    synced = []
    real_fsync = os.fsync

    def fsync(fd):
        synced.append(os.fstat(fd).st_ino)
        real_fsync(fd)

    monkeypatch.setattr(files.os, "fsync", fsync)
    out = tmp_path / "export"
    with atomic_folder(out) as tmp:
        assert not out.exists() and tmp.parent == tmp_path and tmp.name.startswith(".export")
        (tmp / "states").mkdir()
        (tmp / "states" / "a.npz").write_bytes(b"a")
        (tmp / "manifest.jsonl").write_text("{}\n")
    assert listing(tmp_path) == ["export"]
    assert (out / "states" / "a.npz").read_bytes() == b"a" and (out / "manifest.jsonl").read_text() == "{}\n"
    inodes = {p.stat().st_ino for p in (out, out / "states", out / "states" / "a.npz", out / "manifest.jsonl", tmp_path)}
    assert inodes <= set(synced)


def test_atomic_folder_removes_its_work_on_an_exception(tmp_path):
    out = tmp_path / "export"
    with pytest.raises(Boom), atomic_folder(out) as tmp:
        (tmp / "half.npz").write_bytes(b"half")
        raise Boom("interrupted")
    assert listing(tmp_path) == []


def test_atomic_folder_replaces_an_empty_folder_and_refuses_a_full_one_unless_told(tmp_path):
    out = tmp_path / "export"
    out.mkdir()
    with atomic_folder(out) as tmp:
        (tmp / "new").write_text("1")
    assert listing(out) == ["new"]
    with pytest.raises(OSError), atomic_folder(out) as tmp:  # not empty: no `replace` given
        (tmp / "newer").write_text("2")
    assert listing(out) == ["new"] and listing(tmp_path) == ["export"]
    with atomic_folder(out, replace=shutil.rmtree) as tmp:
        (tmp / "newer").write_text("2")
    assert listing(out) == ["newer"] and listing(tmp_path) == ["export"]
