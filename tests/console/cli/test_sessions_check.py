"""``deformpam sessions check [--repair]`` through the real CLI entry point (issue 13, item 4)."""

from __future__ import annotations

import json
import os

from console.cli import main
from sessions import SQLiteSessionStore, locks
from tests.sessions.conftest import record_n
from tests.sessions.test_crash_recovery import _planted


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def _dead_writer_store(tmp_path):
    """A store whose one trial was left open by a writer that took no lock (nothing can hold it)."""
    root = tmp_path / "store"
    with SQLiteSessionStore(root) as s:
        sid = s.create_session("rope", "guided", "bob", session_id="rope-b").id
        s.start_trial(sid)
        record_n(s, sid, 2)
    for p in (root / locks.LOCK_DIR).iterdir():
        p.unlink()
    return root, sid


def test_a_clean_store_checks_ok(tmp_path, capsys):
    root = tmp_path / "store"
    with SQLiteSessionStore(root) as s:
        sid = s.create_session("rope", "guided", "bob").id
        s.start_trial(sid)
        record_n(s, sid, 2)
        s.end_trial(sid, 0, "done")
    code, out, _ = run(capsys, "sessions", "--sessions", str(root), "check")
    assert code == 0 and "ok: nothing needs attention" in out and "2 blobs checked" in out
    code, out, _ = run(capsys, "sessions", "check", "--sessions", str(root), "--json")
    rep = json.loads(out)
    assert code == 0 and rep["ok"] and rep["blobs_checked"] == 2 and rep["orphans"] == rep["temp_files"] == []


def test_check_reports_the_debris_and_repair_removes_only_it(tmp_path, capsys):
    root, sid, orphans, temps = _planted(tmp_path)
    code, out, _ = run(capsys, "sessions", "--sessions", str(root), "check")
    assert code == 1
    for rel in (*orphans, *temps, f"blobs/{sid}/t0000-s0001.npz", f"blobs/{sid}/t0000-s0002.npz"):
        assert rel in out, rel
    assert "--repair" in out and "cannot be repaired" in out
    assert all((root / r).exists() for r in orphans + temps)  # a check changes nothing
    code, out, _ = run(capsys, "sessions", "--sessions", str(root), "check", "--repair", "--json")
    rep = json.loads(out)
    assert code == 1 and not rep["ok"]  # the missing and the damaged blob remain
    assert sorted(rep["removed"]) == sorted(orphans + temps)
    assert rep["orphans"] == rep["temp_files"] == [] and len(rep["missing"]) == len(rep["corrupt"]) == 1
    assert not any((root / r).exists() for r in orphans + temps)
    assert (root / f"blobs/{sid}/t0000-s0001.npz").exists()  # damaged, but never removed


def test_a_dead_writers_trial_is_reported_then_marked_interrupted_by_repair(tmp_path, capsys):
    root, sid = _dead_writer_store(tmp_path)
    code, out, _ = run(capsys, "sessions", "--sessions", str(root), "check")
    assert code == 1 and f"open trial whose writer died: session {sid} trial 0 (2 steps)" in out
    code, out, _ = run(capsys, "sessions", "--sessions", str(root), "check", "--repair")
    assert code == 0, out
    assert f"marked interrupted: session {sid} trial 0 (2 committed steps kept)" in out and "ok:" in out
    code, out, _ = run(capsys, "sessions", "--sessions", str(root), "show", sid, "--json")
    assert [t["outcome"] for t in json.loads(out)["trials"]] == ["interrupted"]


def test_repair_on_a_read_only_store_says_so_and_check_still_reads_it(tmp_path, capsys, monkeypatch):
    import sessions.store as store_mod

    root, sid = _dead_writer_store(tmp_path)
    before = (root / "sessions.db").read_bytes()
    real = os.access
    monkeypatch.setattr(store_mod.os, "access",  # what a read-only mount looks like (chmod does not stop root)
                        lambda p, mode: False if mode & os.W_OK and str(p).startswith(str(root)) else real(p, mode))
    code, _, err = run(capsys, "sessions", "--sessions", str(root), "check", "--repair")
    assert code == 2 and "cannot repair" in err and "read-only" in err and str(root) in err
    assert "Traceback" not in err
    code, out, _ = run(capsys, "sessions", "--sessions", str(root), "check", "--json")
    assert code == 1 and [t["writer"] for t in json.loads(out)["open_trials"]] == ["gone"]
    assert (root / "sessions.db").read_bytes() == before


def test_a_damaged_database_is_a_problem_found(tmp_path, capsys):
    r = tmp_path / "s"
    r.mkdir()
    (r / "sessions.db").write_bytes(b"not a database" * 100)
    code, out, _ = run(capsys, "sessions", "--sessions", str(r), "check", "--json")
    assert code == 1 and json.loads(out)["ok"] is False and "sessions.db" in json.loads(out)["sqlite"][0]
