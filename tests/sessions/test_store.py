"""The SQLite store: round trips, ordering rules, resume, selection, and bad files refused clearly."""

from __future__ import annotations

import dataclasses
import json
import sqlite3

import numpy as np
import pytest

from hardware.metrics import Metrics
from hardware.primitives import Action, PrimitiveKind
from hardware.tasks import get_task
from sessions import (
    DEFAULT_ROOT,
    SCHEMA_VERSION,
    CorruptBlobError,
    CorruptRecordError,
    Decision,
    DuplicateError,
    InvalidRecordError,
    MissingBlobError,
    SchemaVersionError,
    SessionStore,
    SQLiteSessionStore,
    StepKey,
    StoreCorruptError,
    StoreNotFoundError,
    UnknownSessionError,
    default_root,
)
from sessions.synthetic import synthetic_step
from tests.sessions.conftest import assert_same_step, record_n


def test_the_sqlite_store_satisfies_the_protocol(store):
    assert isinstance(store, SessionStore)


def test_a_recorded_step_reads_back_identically(store, session):
    want = synthetic_step("rope", 0, 0, seed=1, with_frame=True, metrics=Metrics(0.4, 0.5, 0.02))
    key = store.record_step(session.id, want)
    got = store.read_step(key)
    assert_same_step(got.record, want)
    assert got.record.metrics_after == Metrics(0.4, 0.5, 0.02)
    assert (got.n_points, got.has_frame, got.stage1_revision, got.ranking_revision) == (3000, True, 1, 1)
    assert got.record.observation.frame.intrinsics == want.observation.frame.intrinsics
    np.testing.assert_array_equal(got.record.observation.frame.camera_to_world, want.observation.frame.camera_to_world)


def test_nan_metrics_survive_as_nan(store, session):
    key = store.record_step(session.id, synthetic_step("rope", 0, 0, metrics=Metrics(0.4, 0.5, float("nan"))))
    assert np.isnan(store.read_step(key, load_observation=False).record.metrics_after.emd)


def test_session_info_is_recorded(store, session):
    info = store.get_session(session.id)
    assert (info.task, info.mode.value, info.operator, info.primitive) == ("rope", "ranking", "alice", PrimitiveKind.PICK_PLACE)
    assert info.cell_hash == "ab" * 32 and info.policy == {"sl": "sha256:01"} and info.code_version
    assert info.params == get_task("rope").params


def test_steps_are_recorded_in_order_without_gaps_or_duplicates(store, session):
    record_n(store, session.id, 2)
    with pytest.raises(DuplicateError, match="trial 0 step 1 is already recorded"):
        store.record_step(session.id, synthetic_step("rope", 0, 1))
    with pytest.raises(InvalidRecordError, match="would leave a gap"):
        store.record_step(session.id, synthetic_step("rope", 0, 5))
    with pytest.raises(UnknownSessionError, match="no trial 3"):
        store.record_step(session.id, synthetic_step("rope", 3, 0))
    assert [s.key.index for s in store.steps(session.id)] == [0, 1]


def test_an_ended_trial_takes_no_more_steps(store, session):
    record_n(store, session.id, 1)
    store.end_trial(session.id, 0, "success")
    with pytest.raises(InvalidRecordError, match="has ended"):
        store.record_step(session.id, synthetic_step("rope", 0, 1))
    with pytest.raises(DuplicateError, match="already ended"):
        store.end_trial(session.id, 0, "stopped")


def test_a_new_trial_needs_the_previous_one_ended(store, session):
    with pytest.raises(InvalidRecordError, match="still open"):
        store.start_trial(session.id)
    store.end_trial(session.id, 0, "done")
    assert store.start_trial(session.id, seed=8).index == 1


def test_steps_of_another_primitive_are_refused(store, session):
    sweep = synthetic_step("granular", 0, 0)
    with pytest.raises(InvalidRecordError, match="uses primitive 'sweep', but session .* uses 'pick_place'"):
        store.record_step(session.id, sweep)


def test_a_step_needs_its_observation(store, session):
    with pytest.raises(InvalidRecordError, match="observation"):
        store.record_step(session.id, dataclasses.replace(synthetic_step("rope", 0, 0), observation=None))


def test_resume_continues_the_open_trial_or_starts_the_next(store, session):
    assert store.resume(session.id).trial_open and store.resume(session.id).step == 0
    record_n(store, session.id, 3)
    rp = store.resume(session.id)
    assert (rp.trial, rp.step, rp.trial_open) == (0, 3, True)
    store.end_trial(session.id, 0, "max_steps")
    rp = store.resume(session.id)
    assert (rp.trial, rp.step, rp.trial_open) == (1, 0, False)


def test_reopening_the_store_resumes_where_it_stopped(tmp_path):
    with SQLiteSessionStore(tmp_path) as s:
        sid = s.create_session("rope", "guided", "bob").id
        s.start_trial(sid)
        record_n(s, sid, 4)
    with SQLiteSessionStore(tmp_path) as s:
        assert s.resume(sid).step == 4
        s.record_step(sid, synthetic_step("rope", 0, 4))
        assert len(list(s.steps(sid))) == 5


def test_sessions_are_selected_by_task_operator_dates_and_ids(store):
    a = store.create_session("rope", "guided", "alice", created=1000.0)
    b = store.create_session("rope", "ranking", "bob", created=2000.0)
    c = store.create_session("granular", "guided", "alice", created=3000.0)
    ids = lambda infos: [i.id for i in infos]  # noqa: E731
    assert ids(store.list_sessions()) == [a.id, b.id, c.id]
    assert ids(store.list_sessions(task="rope")) == [a.id, b.id]
    assert ids(store.list_sessions(operator="alice")) == [a.id, c.id]
    assert ids(store.list_sessions(since=2000.0)) == [b.id, c.id]
    assert ids(store.list_sessions(until=2000.0)) == [a.id]
    assert ids(store.list_sessions(session_ids=[c.id, a.id])) == [a.id, c.id]
    assert store.list_sessions(session_ids=[]) == []


def test_short_ids_resolve_when_unique(store):
    a = store.create_session("rope", "guided", "alice", session_id="lab-a-001")
    store.create_session("rope", "guided", "alice", session_id="lab-a-002")
    assert store.resolve_session_id("lab-a-001") == a.id
    with pytest.raises(UnknownSessionError, match="ambiguous"):
        store.resolve_session_id("lab-a")
    with pytest.raises(UnknownSessionError, match="no session 'zzz'"):
        store.resolve_session_id("zzz")


def test_session_ids_are_unique_and_path_safe(store):
    store.create_session("rope", "guided", "alice", session_id="s1")
    with pytest.raises(DuplicateError, match="already exists"):
        store.create_session("rope", "guided", "alice", session_id="s1")
    with pytest.raises(InvalidRecordError, match="session id"):
        store.create_session("rope", "guided", "alice", session_id="../escape")


@pytest.mark.parametrize("kwargs, match", [
    ({"task": "dough"}, "unknown task"),
    ({"mode": "party"}, "mode must be one of"),
    ({"operator": " "}, "operator"),
    ({"policy": {"sl": 3}}, "policy identities"),
])
def test_bad_session_fields_are_refused(store, kwargs, match):
    args = {"task": "rope", "mode": "guided", "operator": "alice", **kwargs}
    policy = args.pop("policy", None)
    with pytest.raises(ValueError, match=match):
        store.create_session(args["task"], args["mode"], args["operator"], policy=policy)


def test_events_are_logged_in_order(store, session):
    store.log_event(session.id, "mode_changed", {"to": "autonomous"}, time=5.0)
    store.log_event(session.id, "estop", {"reason": "operator"}, trial=0, step=2)
    kinds = [e.kind for e in store.events(session.id)]
    assert kinds == ["session_created", "trial_started", "mode_changed", "estop"]
    assert store.events(session.id)[-1].payload == {"reason": "operator"}
    with pytest.raises(InvalidRecordError, match="JSON"):
        store.log_event(session.id, "bad", {"x": float("inf")})


def test_trials_record_seed_outcome_and_initial_metrics(store, session):
    store.end_trial(session.id, 0, "success", ended=123.0)
    store.start_trial(session.id, seed=9, initial_metrics=Metrics(0.1, 0.2, 0.3))
    t0, t1 = store.trials(session.id)
    assert (t0.seed, t0.outcome.value, t0.ended, t0.is_open) == (7, "success", 123.0, False)
    assert (t1.seed, t1.initial_metrics, t1.is_open) == (9, Metrics(0.1, 0.2, 0.3), True)
    with pytest.raises(InvalidRecordError, match="outcome must be one of"):
        store.end_trial(session.id, 1, "exploded")


def test_root_comes_from_the_flag_then_the_environment_then_the_default(monkeypatch, tmp_path):
    monkeypatch.delenv("DEFORMPAM_SESSIONS", raising=False)
    assert default_root() == DEFAULT_ROOT
    monkeypatch.setenv("DEFORMPAM_SESSIONS", str(tmp_path / "env"))
    assert default_root() == tmp_path / "env"
    assert default_root(tmp_path / "flag") == tmp_path / "flag"


def test_a_missing_store_is_not_created_for_reading(tmp_path):
    with pytest.raises(StoreNotFoundError, match="no session store"):
        SQLiteSessionStore(tmp_path / "none", create=False)
    assert not (tmp_path / "none").exists()


def test_the_database_uses_wal_and_foreign_keys(store):
    assert store.core.query_one("PRAGMA journal_mode")[0] == "wal"
    assert store.core.query_one("PRAGMA foreign_keys")[0] == 1
    assert store.schema_version == SCHEMA_VERSION == 3


# --- bad files ----------------------------------------------------------------------------------

def test_a_corrupt_database_file_is_refused_clearly(tmp_path):
    (tmp_path / "sessions.db").write_bytes(np.random.default_rng(0).bytes(8192))
    with pytest.raises(StoreCorruptError, match="sessions.db is not a readable deformpam session store"):
        SQLiteSessionStore(tmp_path)


def test_a_truncated_database_is_refused(tmp_path):
    with SQLiteSessionStore(tmp_path) as s:
        sid = s.create_session("rope", "guided", "bob").id
        s.start_trial(sid)
        record_n(s, sid, 30, n_points=100)
        s.core.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    db = tmp_path / "sessions.db"
    data = db.read_bytes()
    db.write_bytes(data[: len(data) // 2])
    with pytest.raises(StoreCorruptError, match="not a readable"):
        SQLiteSessionStore(tmp_path)


def test_another_sqlite_file_is_not_taken_for_a_store(tmp_path):
    conn = sqlite3.connect(tmp_path / "sessions.db")
    conn.execute("CREATE TABLE something (x)")
    conn.commit()
    conn.close()
    with pytest.raises(StoreCorruptError, match="without the store's tables"):
        SQLiteSessionStore(tmp_path)


def test_a_store_from_a_newer_schema_is_refused(tmp_path):
    SQLiteSessionStore(tmp_path).close()
    conn = sqlite3.connect(tmp_path / "sessions.db")
    conn.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    with pytest.raises(SchemaVersionError, match="schema version 99; this deformpam .* reads up to version 3. Upgrade"):
        SQLiteSessionStore(tmp_path)


def test_a_missing_blob_is_reported_with_its_step_and_the_rest_stays_readable(store, session):
    want = record_n(store, session.id, 3)
    gone = store.read_step(StepKey(session.id, 0, 1), load_observation=False)
    (store.root / gone.blob).unlink()
    with pytest.raises(MissingBlobError, match="trial 0 step 1: observation blob is missing"):
        store.read_step(gone.key)
    assert_same_step(store.read_step(StepKey(session.id, 0, 2)).record, want[2])
    problems = []
    steps = list(store.steps(session.id, load_observation=True, problems=problems))
    assert [s.key.index for s in steps] == [0, 1, 2]
    assert steps[1].record.observation is None and "missing" in steps[1].problem
    assert steps[0].record.observation is not None
    assert [p.key for p in problems] == [gone.key]
    assert [p.key for p in store.verify(session.id)] == [gone.key]


def test_a_damaged_blob_is_detected_by_its_checksum(store, session):
    record_n(store, session.id, 2)
    st = store.read_step(StepKey(session.id, 0, 0), load_observation=False)
    path = store.root / st.blob
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptBlobError, match="trial 0 step 0: .*sha256"):
        store.read_step(st.key)
    assert store.read_step(StepKey(session.id, 0, 1)).record.observation is not None


def test_a_malformed_row_is_reported_and_the_others_stay_readable(store, session):
    record_n(store, session.id, 3)
    fields = json.loads(store.core.query_one("SELECT fields_json FROM steps WHERE idx = 1")[0])
    fields["decision"] = {"kind": "teleport", "candidate": None, "action": None}
    with store.core.tx() as c:
        c.execute("UPDATE steps SET fields_json = ? WHERE idx = 1", (json.dumps(fields),))
    with pytest.raises(CorruptRecordError, match="trial 0 step 1: its record does not decode"):
        store.read_step(StepKey(session.id, 0, 1))
    problems = []
    assert [s.key.index for s in store.steps(session.id, problems=problems)] == [0, 2]
    assert "decision kind" in problems[0].problem
    with pytest.raises(CorruptRecordError):
        list(store.steps(session.id))


def test_records_with_foreign_actions_are_refused_by_the_store(store, session):
    fling = Action(PrimitiveKind.FLING, np.zeros((2, 3)))
    rec = dataclasses.replace(synthetic_step("rope", 0, 0, n_candidates=0, with_annotations=False),
                              decision=Decision.overridden(fling))
    with pytest.raises(InvalidRecordError, match="fling"):
        store.record_step(session.id, rec)


def test_cell_files_are_identified_by_their_sha256(tmp_path):
    import hashlib

    from sessions import file_sha256

    cell = tmp_path / "cell.toml"
    cell.write_text("[table]\nwidth = 1.6\n")
    assert file_sha256(cell) == hashlib.sha256(cell.read_bytes()).hexdigest()


def test_stores_opened_at_once_on_a_fresh_root_all_work(tmp_path):
    import threading

    errors, stores = [], []

    def open_one():
        try:
            stores.append(SQLiteSessionStore(tmp_path / "fresh"))
        except Exception as exc:  # collected and asserted below
            errors.append(exc)

    threads = [threading.Thread(target=open_one) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and len(stores) == 4
    sid = stores[0].create_session("rope", "guided", "x").id
    assert stores[3].get_session(sid).operator == "x"
    for s in stores:
        s.close()


def test_a_writer_opens_only_while_no_other_opener_holds_the_root(tmp_path):
    """The fix for CI's "database is locked" on a fresh root: writers connect, switch to WAL and create
    the schema one at a time, under the root's opening lock."""
    import threading

    from sessions import locks
    from sessions.errors import SessionBusyError

    root = tmp_path / "fresh"
    root.mkdir()
    opened = []
    with locks.opening(root):
        with pytest.raises(SessionBusyError, match="opening the session store"), locks.opening(root, timeout_s=0.05):
            pass
        t = threading.Thread(target=lambda: opened.append(SQLiteSessionStore(root)))
        t.start()
        t.join(timeout=0.5)
        assert opened == [] and not (root / "sessions.db").exists()  # waits: nothing touched yet
    t.join(timeout=120)
    assert len(opened) == 1 and opened[0].schema_version >= 3
    opened[0].close()


# --- places that cannot hold or write a store: messages naming the path, never tracebacks ---------------

def _store_with_data(root):
    with SQLiteSessionStore(root) as s:
        info = s.create_session("rope", "ranking", "alice", session_id="ro-a")
        s.start_trial(info.id, seed=1)
        record_n(s, info.id, 2)
    return info.id


def _deny_writes(monkeypatch, under):
    """What a read-only mount or missing permissions look like to ``os.access`` (root included: chmod
    does not stop root, so the store's own check is what is exercised)."""
    import os

    import sessions.store as store_mod

    real = os.access
    under = str(under)
    monkeypatch.setattr(store_mod.os, "access",
                        lambda p, mode: False if mode & os.W_OK and str(p).startswith(under) else real(p, mode))


def test_a_read_only_open_reads_everything_and_never_writes(tmp_path):
    from sessions import StoreReadOnlyError

    root = tmp_path / "s"
    sid = _store_with_data(root)
    before = (root / "sessions.db").read_bytes()
    with SQLiteSessionStore(root, create=False, read_only=True) as ro:
        assert [i.id for i in ro.list_sessions()] == [sid]
        assert len(list(ro.steps(sid, load_observation=True))) == 2
        with pytest.raises(StoreReadOnlyError, match="opened read-only"):
            ro.create_session("rope", "ranking", "bob")
    assert (root / "sessions.db").read_bytes() == before


def test_a_zero_byte_database_gets_no_schema_from_a_reader(tmp_path):
    root = tmp_path / "s"
    root.mkdir()
    (root / "sessions.db").write_bytes(b"")
    with pytest.raises(StoreNotFoundError, match=r"empty \(0 bytes\)"):
        SQLiteSessionStore(root, create=False, read_only=True)
    assert (root / "sessions.db").stat().st_size == 0


@pytest.mark.parametrize("read_only", [False, True])
def test_a_regular_file_as_the_sessions_root_is_named(tmp_path, read_only):
    from sessions import StoreLocationError

    f = tmp_path / "notes.txt"
    f.write_text("hello")
    with pytest.raises(StoreLocationError, match=r"notes\.txt is a file, not a sessions folder"):
        SQLiteSessionStore(f, create=not read_only, read_only=read_only)
    with pytest.raises(StoreLocationError, match=r"cannot create the sessions folder .*notes\.txt/sub"):
        SQLiteSessionStore(f / "sub")  # a file on the way: NotADirectoryError, not a traceback
    assert f.read_text() == "hello"


def test_a_sessions_folder_under_a_read_only_parent_is_a_message(tmp_path, monkeypatch):
    import errno
    from pathlib import Path

    from sessions import StoreLocationError

    def erofs(self, *a, **k):
        raise OSError(errno.EROFS, "Read-only file system", str(self))
    monkeypatch.setattr(Path, "mkdir", erofs)
    with pytest.raises(StoreLocationError, match=r"cannot create the sessions folder .*new.*Read-only file system"
                                                 r".*--sessions DIR"):
        SQLiteSessionStore(tmp_path / "ro" / "new")


def test_recording_into_a_read_only_store_is_refused_up_front_and_it_stays_readable(tmp_path, monkeypatch):
    from sessions import StoreReadOnlyError

    root = tmp_path / "s"
    sid = _store_with_data(root)
    _deny_writes(monkeypatch, root)
    with pytest.raises(StoreReadOnlyError, match=rf"store at {root} is read-only.*can\s+still be listed"):
        SQLiteSessionStore(root)
    with SQLiteSessionStore(root, create=False, read_only=True) as ro:
        assert [i.id for i in ro.list_sessions()] == [sid]


def test_an_empty_read_only_folder_is_reported_as_read_only_not_corrupt(tmp_path, monkeypatch):
    from sessions import StoreReadOnlyError

    root = tmp_path / "empty"
    root.mkdir()
    _deny_writes(monkeypatch, root)
    with pytest.raises(StoreReadOnlyError, match="is read-only") as err:
        SQLiteSessionStore(root)
    assert "not a readable" not in str(err.value) and "move it aside" not in str(err.value).lower()
    assert list(root.iterdir()) == []


def test_a_database_that_turns_read_only_mid_run_gives_a_message_not_sqlite_error(tmp_path):
    from sessions import StoreReadOnlyError

    root = tmp_path / "s"
    _store_with_data(root)
    s = SQLiteSessionStore(root)
    s.core.conn.close()  # what SQLite gives a writer whose file became read-only: writes fail, reads work
    s.core.conn = sqlite3.connect((root / "sessions.db").resolve().as_uri() + "?mode=ro", uri=True,
                              isolation_level=None, check_same_thread=False)
    with pytest.raises(StoreReadOnlyError, match=rf"store at {root} is read-only.*readonly database"):
        s.create_session("rope", "ranking", "bob")
    s.close()


def test_real_permissions_when_not_root(tmp_path):
    import os

    from sessions import StoreReadOnlyError

    if os.geteuid() == 0:
        pytest.skip("root ignores file permissions; the simulated tests above cover the same paths")
    root = tmp_path / "s"
    sid = _store_with_data(root)
    (root / "sessions.db").chmod(0o444)
    root.chmod(0o555)
    try:
        with pytest.raises(StoreReadOnlyError):
            SQLiteSessionStore(root)
        with SQLiteSessionStore(root, create=False, read_only=True) as ro:
            assert [i.id for i in ro.list_sessions()] == [sid]
    finally:
        root.chmod(0o755)
        (root / "sessions.db").chmod(0o644)
