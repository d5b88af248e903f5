"""Captured targets in the session store: the goal shape a real cell scores its metrics against."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from hardware.cloud import PointCloud
from hardware.tasks import ROPE
from sessions import (
    SCHEMA_VERSION,
    CorruptBlobError,
    InvalidRecordError,
    MissingBlobError,
    SQLiteSessionStore,
    UnknownSessionError,
)


def cloud(seed: int, n: int = 300, colors: bool = True) -> PointCloud:
    rng = np.random.default_rng(seed)
    pts = rng.uniform((-0.3, -0.3, 0.0), (0.3, 0.3, 0.02), (n, 3))
    return PointCloud(pts, rng.integers(0, 256, (n, 3)) if colors else None)


def same_cloud(a: PointCloud, b: PointCloud) -> None:
    np.testing.assert_array_equal(a.points, b.points)
    if b.colors is None:
        assert a.colors is None
    else:
        np.testing.assert_array_equal(a.colors, b.colors)


def test_a_saved_target_reads_back_exactly_and_the_latest_wins(store):
    first, second = cloud(1), cloud(2, colors=False)
    a = store.save_target("rope", "rope", first, note="circle, first try", created=1000.0)
    b = store.save_target(ROPE, "rope", second, note="circle", created=2000.0)
    assert (a.id, b.id) == (1, 2) and b.task == "rope" and b.n_points == 300
    latest = store.latest_target("rope", "rope")
    assert latest.id == b.id and latest.note == "circle" and latest.created == 2000.0
    same_cloud(latest.cloud, second)
    listed = store.targets("rope")
    assert [t.id for t in listed] == [a.id, b.id] and all(t.cloud is None for t in listed)
    same_cloud(store.load_target(listed[0]), first)
    same_cloud(store.targets(ROPE, "rope", load=True)[0].cloud, first)


def test_targets_are_kept_per_task_and_object(store):
    store.save_target("rope", "rope-red", cloud(1))
    store.save_target("rope", "rope-blue", cloud(2))
    store.save_target("tshirt", "shirt-m", cloud(3))
    assert [t.object for t in store.targets("rope")] == ["rope-red", "rope-blue"]
    assert [t.object for t in store.targets("rope", "rope-blue")] == ["rope-blue"]
    same_cloud(store.latest_target("rope", "rope-red").cloud, cloud(1))
    assert store.latest_target("rope", "shirt-m") is None
    assert store.latest_target("granular", "nuts") is None


def test_a_capture_in_a_session_is_logged_there(store, session):
    t = store.save_target("rope", "rope", cloud(4), note="from the console", session_id=session.id)
    ev = [e for e in store.events(session.id) if e.kind == "target_captured"]
    assert len(ev) == 1
    assert ev[0].payload == {"target": t.id, "task": "rope", "object": "rope", "n_points": 300,
                             "note": "from the console"}
    assert store.latest_target("rope", "rope").session_id == session.id


def test_targets_survive_reopening_the_store(tmp_path):
    with SQLiteSessionStore(tmp_path / "s") as s:
        s.save_target("rope", "rope", cloud(5))
    with SQLiteSessionStore(tmp_path / "s", create=False) as s:
        same_cloud(s.latest_target("rope", "rope").cloud, cloud(5))


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"object_name": "../escape"}, InvalidRecordError, "object name must be"),
        ({"object_name": ""}, InvalidRecordError, "object name must be"),
        ({"task": "a/b"}, InvalidRecordError, "task must be"),
        ({"cloud": PointCloud(np.zeros((0, 3)))}, InvalidRecordError, "empty cloud"),
        ({"cloud": np.zeros((10, 3))}, InvalidRecordError, "PointCloud"),
        ({"session_id": "no-such-session"}, UnknownSessionError, "no session"),
    ],
)
def test_bad_targets_are_refused_and_nothing_is_written(store, kwargs, error, match):
    args = {"task": "rope", "object_name": "rope", "cloud": cloud(6)} | kwargs
    with pytest.raises(error, match=match):
        store.save_target(args.pop("task"), args.pop("object_name"), args.pop("cloud"), **args)
    assert store.targets("rope") == [] and store.targets("a/b") == []
    assert not (store.root / "targets").exists() or not any((store.root / "targets").rglob("*.npz"))


def test_a_damaged_or_missing_target_blob_names_the_target(store):
    t = store.save_target("rope", "rope", cloud(7))
    path = store.root / t.blob
    path.write_bytes(path.read_bytes()[:-7] + b"garbage")
    with pytest.raises(CorruptBlobError, match=f"target {t.id} \\(rope/rope\\)"):
        store.latest_target("rope", "rope")
    path.unlink()
    with pytest.raises(MissingBlobError, match=f"target {t.id} \\(rope/rope\\).*missing"):
        store.load_target(t)
    assert store.latest_target("rope", "rope", load=False).id == t.id  # the listing stays readable


def test_a_version_1_store_is_upgraded_in_place_and_keeps_its_sessions(tmp_path):
    root = tmp_path / "old"
    with SQLiteSessionStore(root) as s:
        sid = s.create_session("rope", "guided", "alice").id
    conn = sqlite3.connect(root / "sessions.db")  # what version 1 wrote: no targets table (nor trial_finals)
    conn.execute("DROP TABLE targets")
    conn.execute("DROP TABLE trial_finals")
    conn.execute("UPDATE meta SET value = '1' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    with SQLiteSessionStore(root) as s:
        assert s.schema_version == SCHEMA_VERSION == 3
        assert [i.id for i in s.list_sessions()] == [sid]
        s.save_target("rope", "rope", cloud(8), session_id=sid)
        assert s.latest_target("rope", "rope").n_points == 300
