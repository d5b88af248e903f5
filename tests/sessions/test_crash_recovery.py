"""What a crash leaves behind (issue 13): the full check, ``repair``, and the open that marks a dead
writer's trial ``interrupted`` while a live writer's open trial is never touched.

Writers are real processes (SIGKILLed, or alive beside the test). Every wait is for a line the writer
prints or a count of its commits, with a generous deadline (``$DEFORMPAM_TEST_SLOWDOWN`` scales it):
nothing depends on the machine's speed.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hardware.cloud import PointCloud
from sessions import SessionBusyError, SQLiteSessionStore, StoreReadOnlyError, TrialOutcome, locks
from sessions.integrity import GONE, LEFT_OPEN, LIVE
from tests.sessions.conftest import record_n
from tests.sessions.crash_writer import expected_step

ROOT = Path(__file__).resolve().parents[2]
RECOVERY_WRITER = Path(__file__).with_name("recovery_writer.py")
CRASH_WRITER = Path(__file__).with_name("crash_writer.py")


def _deadline(seconds: float) -> float:
    """A hang guard, never a speed check: ``seconds`` times ``$DEFORMPAM_TEST_SLOWDOWN`` (default 1)."""
    try:
        return seconds * max(1.0, float(os.environ.get("DEFORMPAM_TEST_SLOWDOWN") or 1.0))
    except ValueError:
        return seconds


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


class Writer:
    """A recovery_writer.py process whose stdout lines arrive on a queue (so a wait has a deadline)."""

    def __init__(self, root: Path, sid: str, steps: int, *extra: str):
        self.proc = subprocess.Popen([sys.executable, str(RECOVERY_WRITER), str(root), sid, str(steps), *extra],
                                     cwd=ROOT, env=_env(), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.strip())
        self.lines.put("<eof>")

    def expect(self, prefix: str) -> str:
        try:
            line = self.lines.get(timeout=_deadline(120))
        except queue.Empty:
            raise AssertionError(f"writer never printed {prefix!r}") from None
        assert line.startswith(prefix), f"writer printed {line!r}, expected {prefix!r}"
        return line

    def send(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(timeout=_deadline(60))  # reaped: its pid is gone, not a zombie

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            self.proc.wait(timeout=_deadline(60))


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _planted(tmp_path):
    """A store with 3 steps and a target, then a crash's debris planted and two blobs damaged."""
    root = tmp_path / "store"
    with SQLiteSessionStore(root) as s:
        sid = s.create_session("rope", "ranking", "alice", session_id="rope-a").id
        s.start_trial(sid, seed=1)
        record_n(s, sid, 3)
        s.end_trial(sid, 0, "done")
        s.save_target("rope", "rope", PointCloud(np.zeros((5, 3), np.float32)))
    folder = root / "blobs" / sid
    orphans = [f"blobs/{sid}/t0000-s0003.npz", "targets/rope/rope/20200101-000000-deadbeef.npz"]
    for rel in orphans:
        (root / rel).write_bytes((folder / "t0000-s0000.npz").read_bytes())
    temps = [f"blobs/{sid}/.t0000-s0003.npz.tmp-{_dead_pid()}-00000000", "targets/rope/rope/.x.npz.tmp--1-00"]
    for rel in temps:
        (root / rel).write_bytes(b"half")
    damaged = folder / "t0000-s0001.npz"
    data = bytearray(damaged.read_bytes())
    data[len(data) // 2] ^= 0xFF
    damaged.write_bytes(bytes(data))
    (folder / "t0000-s0002.npz").unlink()
    return root, sid, sorted(orphans), sorted(temps)


def test_check_reports_orphans_temp_files_and_missing_or_damaged_blobs(tmp_path):
    root, sid, orphans, temps = _planted(tmp_path)
    for read_only in (True, False):  # the check only reads: the same on a read-only open
        with SQLiteSessionStore(root, read_only=read_only) as s:
            rep = s.check()
        assert rep.sqlite == () and rep.blobs_checked == 4 and not rep.ok
        assert [(p.path, p.problem) for p in rep.missing] == [(f"blobs/{sid}/t0000-s0002.npz", "missing")]
        assert [(p.path, p.owner, p.problem) for p in rep.corrupt] == [
            (f"blobs/{sid}/t0000-s0001.npz", f"session {sid} trial 0 step 1", "sha256 mismatch")]
        assert list(rep.orphans) == orphans and list(rep.temp_files) == temps
        assert rep.open_trials == ()


def test_repair_removes_only_orphans_and_temp_files_and_logs_it(tmp_path):
    root, sid, orphans, temps = _planted(tmp_path)
    before = {p: p.read_bytes() for p in root.rglob("*.npz")}
    with SQLiteSessionStore(root) as s:
        rep = s.repair()
        events = [e for e in s.events(sid) if e.kind == "store_repaired"]
    assert sorted(rep.removed) == sorted(orphans + temps) and rep.kept == ()
    for p, data in before.items():  # everything else is as it was, the damaged blob included
        rel = p.relative_to(root).as_posix()
        assert p.exists() != (rel in orphans)
        if p.exists():
            assert p.read_bytes() == data
    after = rep.after
    assert after.orphans == () and after.temp_files == ()
    assert len(after.missing) == 1 and len(after.corrupt) == 1 and not after.ok  # cannot be repaired
    assert len(events) == 1 and sorted(events[0].payload["removed"]) == sorted(r for r in orphans + temps if sid in r)
    with SQLiteSessionStore(root) as s:  # a second repair has nothing left to do
        assert s.repair().removed == ()


def test_repair_keeps_a_temporary_file_whose_process_lives(tmp_path):
    root = tmp_path / "store"
    with SQLiteSessionStore(root) as s:
        sid = s.create_session("rope", "guided", "bob").id
        live = root / "blobs" / sid / f".t0000-s0000.npz.tmp-{os.getpid()}-00000000"
        live.write_bytes(b"being written")
        rep = s.repair()
    assert rep.removed == () and rep.kept == (live.relative_to(root).as_posix(),) and live.exists()


def test_repair_on_a_read_only_store_is_refused_and_check_still_works(tmp_path):
    root, _, orphans, _ = _planted(tmp_path)
    with SQLiteSessionStore(root, read_only=True) as s:
        with pytest.raises(StoreReadOnlyError, match="read-only"):
            s.repair()
        assert list(s.check().orphans) == orphans
    assert all((root / r).exists() for r in orphans)


def test_a_killed_writers_trial_is_marked_interrupted_at_the_next_open(tmp_path):
    root = tmp_path / "store"
    with SQLiteSessionStore(root) as s:
        sid = s.create_session("rope", "ranking", "crash-test").id
    w = Writer(root, sid, 2, "--debris")
    pid = int(w.expect("ready").split()[1])
    w.kill()
    with SQLiteSessionStore(root, read_only=True) as s:  # a read-only open sees it, changes nothing
        assert s.interrupted == ()
        rep = s.check()
        assert [(t.trial, t.steps, t.writer, t.holder.pid) for t in rep.open_trials] == [(0, 2, GONE, pid)]
        assert len(rep.orphans) == 1 and len(rep.temp_files) == 1 and not rep.ok
    with SQLiteSessionStore(root) as s:
        (got,) = s.interrupted
        assert (got.session_id, got.trial, got.steps, got.writer.pid) == (sid, 0, 2, pid)
        assert sorted(got.removed) == sorted([f"blobs/{sid}/t0000-s0002.npz", *rep.temp_files])
        (trial,) = s.trials(sid)
        assert trial.outcome is TrialOutcome.INTERRUPTED and trial.ended is not None
        assert len(list(s.steps(sid))) == 2 and s.verify(sid) == []  # every committed step kept
        ev = {e.kind: e for e in s.events(sid) if e.trial == 0}
        assert ev["trial_ended"].payload == {"outcome": "interrupted"}
        assert ev["trial_interrupted"].payload["steps"] == 2 and ev["trial_interrupted"].payload["writer"]["pid"] == pid
        rp = s.resume(sid)
        assert (rp.trial, rp.step, rp.trial_open) == (1, 0, False)
        assert s.check().ok
    with SQLiteSessionStore(root) as s:  # once is enough
        assert s.interrupted == () and len([e for e in s.events(sid) if e.kind == "trial_interrupted"]) == 1


def test_a_live_writers_open_trial_is_never_touched(tmp_path, monkeypatch):
    monkeypatch.setattr(locks, "CLAIM_TIMEOUT_S", 1.0)
    root = tmp_path / "store"
    with SQLiteSessionStore(root) as s:
        sid = s.create_session("rope", "ranking", "live").id
    w = Writer(root, sid, 1)
    try:
        pid = int(w.expect("ready").split()[1])
        with SQLiteSessionStore(root) as s:  # another process opens, checks and repairs meanwhile
            assert s.interrupted == ()
            rep = s.check()
            assert [(t.trial, t.steps, t.writer, t.holder.pid) for t in rep.open_trials] == [(0, 1, LIVE, pid)]
            assert rep.ok  # a live recording is not a problem
            fixed = s.repair()
            assert fixed.interrupted == () and fixed.removed == ()
            with pytest.raises(SessionBusyError, match=f"being recorded by another writer \\(pid {pid}"):
                s.record_step(sid, expected_step(0, 1))
            with pytest.raises(SessionBusyError):
                s.end_trial(sid, 0, "done")
            assert s.trials(sid)[0].is_open
            assert not [e for e in s.events(sid) if e.kind == "trial_interrupted"]
        w.send("step")  # the live writer goes on recording into its trial
        assert w.expect("done") == "done 0 1"
    finally:
        w.kill()
    with SQLiteSessionStore(root) as s:  # now it is gone: interrupted, with both of its steps
        assert [(i.trial, i.steps) for i in s.interrupted] == [(0, 2)]


def test_a_trial_left_open_at_a_clean_close_can_be_resumed(tmp_path):
    root = tmp_path / "store"
    with SQLiteSessionStore(root) as s:
        sid = s.create_session("rope", "guided", "bob").id
    w = Writer(root, sid, 2)
    w.expect("ready")
    w.close()  # end of input: the writer closes the store, its trial still open
    with SQLiteSessionStore(root) as s:
        assert s.interrupted == ()
        assert [(t.trial, t.writer) for t in s.check().open_trials] == [(0, LEFT_OPEN)]
        rp = s.resume(sid)
        assert (rp.trial, rp.step, rp.trial_open) == (0, 2, True)


def test_a_trial_left_open_by_a_writer_that_took_no_lock_is_interrupted(tmp_path):
    """Stores written before writers took locks (issue 13 found 17 such trials): nothing can hold them."""
    root = tmp_path / "store"
    with SQLiteSessionStore(root) as s:
        sids = [s.create_session("rope", "guided", "bob").id for _ in range(3)]
        for sid in sids:
            s.start_trial(sid)
            record_n(s, sid, 1)
    for p in (root / locks.LOCK_DIR).iterdir():
        p.unlink()
    with SQLiteSessionStore(root) as s:
        assert sorted((i.session_id, i.writer) for i in s.interrupted) == sorted((sid, None) for sid in sids)


def _wait_commits(log: Path, count: int) -> None:
    end = time.monotonic() + _deadline(120)
    while time.monotonic() < end:
        if log.exists() and sum(ln.startswith("step ") for ln in log.read_text().splitlines()) >= count:
            return
        time.sleep(0.002)
    raise AssertionError(f"writer never logged {count} commits")


@pytest.mark.timeout(600)
def test_sigkill_loop_each_killed_trial_is_interrupted_and_nothing_is_left_behind(tmp_path):
    """The crash test's forked writers (crash_writer.py), killed after k commits and a random part of
    their next step: after each kill a read-only check sees the dead writer's open trial, the next
    writable open marks it interrupted and clears its debris, and the full check is clean."""
    rng = np.random.default_rng(13)
    root = tmp_path / "store"
    with SQLiteSessionStore(root) as s:
        sid = s.create_session("rope", "ranking", "crash-test").id
    zygote = subprocess.Popen([sys.executable, str(CRASH_WRITER), str(root), sid, "1000"], cwd=ROOT, env=_env(),
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    committed, interrupted = set(), 0
    try:
        assert zygote.stdout.readline().strip() == "zygote ready"
        for rnd in range(12):
            log = tmp_path / f"writer-{rnd}.log"
            zygote.stdin.write(f"fork {log}\n")
            zygote.stdin.flush()
            pid = int(zygote.stdout.readline())
            t0, k = time.monotonic(), int(rng.integers(1, 4))
            _wait_commits(log, k)
            time.sleep(rng.uniform(0.0, 1.0) * (time.monotonic() - t0) / k)  # inside its own next step
            os.kill(pid, signal.SIGKILL)
            assert zygote.stdout.readline().split()[0] == "exited"  # reaped by the zygote
            committed |= {(int(p[1]), int(p[2])) for p in (ln.split() for ln in log.read_text().splitlines())
                          if p[0] == "step"}
            with SQLiteSessionStore(root, read_only=True) as s:
                before = s.check()
            (dead,) = before.open_trials
            assert dead.writer == GONE and dead.holder.pid == pid
            with SQLiteSessionStore(root) as s:
                (got,) = s.interrupted
                assert (got.trial, got.steps) == (dead.trial, dead.steps) and got.steps >= k
                assert sorted(got.removed) == sorted(before.orphans + before.temp_files)
                after = s.check()
                assert after.ok, after
                keys = {(st.key.trial, st.key.index) for st in s.steps(sid)}
                assert committed <= keys
                assert all(t.outcome is TrialOutcome.INTERRUPTED for t in s.trials(sid))
            interrupted += 1
    finally:
        zygote.stdin.close()
        zygote.wait(timeout=_deadline(60))
    assert interrupted == 12
    with SQLiteSessionStore(root) as s:
        assert len([e for e in s.events(sid) if e.kind == "trial_interrupted"]) == 12
        assert sum(e.payload["steps"] for e in s.events(sid) if e.kind == "trial_interrupted") == len(list(s.steps(sid)))


def test_an_interrupted_trial_exports_and_imports_as_it_is(tmp_path):
    from sessions import export_session, import_session

    root = tmp_path / "store"
    with SQLiteSessionStore(root) as s:
        sid = s.create_session("rope", "guided", "bob").id
        s.start_trial(sid)
        record_n(s, sid, 2)
    (root / locks.LOCK_DIR / f"{sid}.lock").unlink()  # as if its writer had taken no lock
    with SQLiteSessionStore(root) as s:
        assert len(s.interrupted) == 1
        export_session(s, sid, tmp_path / "export")
        events = [(e.time, e.kind, e.trial, e.payload) for e in s.events(sid)]
    with SQLiteSessionStore(tmp_path / "other") as o:
        import_session(o, tmp_path / "export")
        assert [t.outcome for t in o.trials(sid)] == [TrialOutcome.INTERRUPTED]
        got = [(e.time, e.kind, e.trial, e.payload) for e in o.events(sid) if e.kind != "imported"]
        assert sorted(got, key=repr) == sorted(events, key=repr)
        assert import_session(o, tmp_path / "export").unchanged
