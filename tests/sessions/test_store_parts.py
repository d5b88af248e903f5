"""The store as a facade: each part does its work through its attribute, and each public method of
``SQLiteSessionStore`` hands its arguments, unchanged, to the part that owns it."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from hardware.cloud import PointCloud
from sessions import (
    AnnotationKind,
    SQLiteSessionStore,
    Stage1Annotation,
    StepKey,
    StoreReadOnlyError,
    TrialOutcome,
)
from sessions.store.annotations import Annotations
from sessions.store.catalog import SessionCatalog
from sessions.store.journal import Journal
from sessions.store.recording import Recording
from sessions.store.recovery import Recovery
from sessions.store.targets import TargetShelf
from sessions.synthetic import synthetic_step
from tests.sessions.conftest import assert_same_step, record_n

# Every public method of the facade, by the part that owns it (the part's attribute and class).
OWNERS: dict[str, tuple[type, tuple[str, ...]]] = {
    "catalog": (SessionCatalog, ("create_session", "get_session", "resolve_session_id", "list_sessions")),
    "recording": (Recording, ("start_trial", "end_trial", "record_final", "load_final", "trials", "record_step",
                              "resume", "read_step", "load_observation", "steps", "verify")),
    "annotations": (Annotations, ("annotate", "annotate_stage1", "annotate_ranking", "add_auxiliary",
                                  "annotation_history")),
    "journal": (Journal, ("log_event", "events")),
    "target_shelf": (TargetShelf, ("save_target", "targets", "latest_target", "load_target")),
    "recovery": (Recovery, ("check", "repair")),
}
OWN = {"close"}  # the facade's own: the store as a whole (and the context manager)
DELEGATED = [(part, name) for part, (_, names) in OWNERS.items() for name in names]


def _cloud(n: int = 50, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    return PointCloud(rng.uniform(-0.2, 0.2, (n, 3)).astype(np.float32))


def test_every_public_method_of_the_facade_belongs_to_one_part():
    public = {n for n, v in vars(SQLiteSessionStore).items() if not n.startswith("_") and inspect.isfunction(v)}
    owned = [name for _, name in DELEGATED]
    assert len(owned) == len(set(owned))
    assert public == set(owned) | OWN


class _Spy:
    """Stands in for a part: remembers each call, returns a marker."""

    def __init__(self):
        self.calls: list[tuple[str, tuple, dict]] = []
        self.result = object()

    def __getattr__(self, name):
        def call(*args, **kwargs):
            self.calls.append((name, args, kwargs))
            return self.result
        return call


@pytest.mark.parametrize(("part", "name"), DELEGATED)
def test_each_method_hands_every_argument_to_its_part(store, part, name):
    cls = OWNERS[part][0]
    params = [p for p in inspect.signature(getattr(SQLiteSessionStore, name)).parameters.values() if p.name != "self"]
    given = {p.name: object() for p in params}  # one distinct marker per parameter
    spy = _Spy()
    setattr(store, part, spy)
    assert getattr(store, name)(**given) is spy.result
    [(called, args, kwargs)] = spy.calls
    assert called == name
    bound = inspect.signature(getattr(cls, name)).bind(None, *args, **kwargs)
    got = {k: v for k, v in bound.arguments.items() if k != "self"}
    assert got.keys() == given.keys() and all(got[k] is given[k] for k in given)


def test_the_parts_share_the_facades_core(store):
    assert {id(getattr(store, part)._core) for part in OWNERS} == {id(store.core)}
    assert store.root == store.core.root and store.db_path == store.core.db_path
    assert store.read_only is store.core.read_only is False
    assert store.schema_version == store.core.schema_version == 3


def test_the_catalogue_part_and_the_facade_see_the_same_sessions(store):
    a = store.catalog.create_session("rope", "guided", "alice", session_id="rope-a", created=1.0)
    b = store.create_session("rope", "ranking", "bob", session_id="rope-b", created=2.0)
    assert store.get_session("rope-a") is a and store.catalog.get_session("rope-b") is b
    assert [i.id for i in store.catalog.list_sessions()] == [i.id for i in store.list_sessions()] == ["rope-a", "rope-b"]
    assert store.catalog.resolve_session_id("rope-b") == store.resolve_session_id("rope-b") == "rope-b"
    assert [i.id for i in store.catalog.list_sessions(operator="bob")] == ["rope-b"]


def test_the_recording_part_and_the_facade_record_and_read_the_same_steps(store):
    sid = store.create_session("rope", "guided", "alice").id
    store.recording.start_trial(sid, seed=4)
    want = [synthetic_step("rope", 0, i, seed=1, n_points=200) for i in range(3)]
    store.recording.record_step(sid, want[0])
    store.record_step(sid, want[1])
    store.recording.record_step(sid, want[2])
    assert store.resume(sid) == store.recording.resume(sid)
    via_part = list(store.recording.steps(sid, load_observation=True))
    via_facade = list(store.steps(sid, load_observation=True))
    assert [s.key for s in via_part] == [s.key for s in via_facade] == [StepKey(sid, 0, i) for i in range(3)]
    for a, b, w in zip(via_part, via_facade, want, strict=True):
        assert_same_step(a.record, w)
        assert_same_step(b.record, w)
    key = StepKey(sid, 0, 1)
    assert_same_step(store.recording.read_step(key).record, store.read_step(key).record)
    ended = store.recording.end_trial(sid, 0, "done")
    [trial] = store.trials(sid)
    assert (trial.index, trial.outcome, trial.ended) == (ended.index, TrialOutcome.DONE, ended.ended)
    assert store.verify(sid) == store.recording.verify(sid) == []


def test_the_annotations_part_and_the_facade_share_the_revisions(store, session):
    [step] = record_n(store, session.id, 1)
    key = StepKey(session.id, 0, 0)
    first = store.annotations.annotate_stage1(key, Stage1Annotation(step.candidates[0], ()), author="carol")
    second = store.annotate_stage1(key, Stage1Annotation(step.candidates[1], ()), author="dave")
    third = store.annotations.add_auxiliary(key, [step.candidates[2]])
    part = store.annotations.annotation_history(key, AnnotationKind.STAGE1)
    facade = store.annotation_history(key, "stage1")
    assert [r.revision for r in part] == [r.revision for r in facade] == [1, 2, 3, 4]  # 1: recorded with the step
    assert (first.revision, second.revision, third.revision) == (2, 3, 4)
    assert [r.author for r in facade[1:]] == ["carol", "dave", "alice"]  # the operator when no author is given
    np.testing.assert_array_equal(store.read_step(key).record.stage1.auxiliary[0].points, step.candidates[2].points)


def test_the_journal_part_and_the_facade_log_to_one_journal(store, session):
    store.journal.log_event(session.id, "estop", {"cause": "operator"}, trial=0, step=1, time=5.0)
    store.log_event(session.id, "estop_cleared", {"by": "space"}, time=6.0)
    part, facade = store.journal.events(session.id), store.events(session.id)
    assert [(e.id, e.kind, e.payload) for e in part] == [(e.id, e.kind, e.payload) for e in facade]
    assert [e.kind for e in facade] == ["session_created", "trial_started", "estop", "estop_cleared"]
    assert (facade[2].trial, facade[2].step, facade[2].time) == (0, 1, 5.0)


def test_the_target_shelf_and_the_facade_keep_the_same_targets(store, session):
    first = store.target_shelf.save_target("rope", "rope", _cloud(seed=1), note="one", session_id=session.id)
    second = store.save_target("rope", "rope", _cloud(seed=2), note="two")
    assert [t.id for t in store.targets("rope")] == [t.id for t in store.target_shelf.targets("rope")] == [first.id, second.id]
    latest = store.target_shelf.latest_target("rope", "rope")
    assert latest.id == store.latest_target("rope", "rope").id == second.id
    np.testing.assert_array_equal(store.load_target(first).points, store.target_shelf.load_target(first).points)
    np.testing.assert_array_equal(latest.cloud.points, _cloud(seed=2).points)
    assert [e.kind for e in store.events(session.id)][-1] == "target_captured"  # the capture, in its session


def test_the_recovery_part_and_the_facade_check_the_same_store(store, session):
    record_n(store, session.id, 2)
    orphan = store.root / "blobs" / session.id / "t0000-s0009.npz"
    orphan.write_bytes(b"left by a crash")
    assert store.check().orphans == store.recovery.check().orphans == (f"blobs/{session.id}/t0000-s0009.npz",)
    fixed = store.repair()
    assert fixed.removed == (f"blobs/{session.id}/t0000-s0009.npz",) and not orphan.exists()
    assert store.recovery.check().ok and store.interrupted == store.recovery.interrupted == ()


def test_a_read_only_store_has_the_same_parts_and_refuses_their_writes(tmp_path):
    root = tmp_path / "s"
    with SQLiteSessionStore(root) as s:
        sid = s.create_session("rope", "guided", "alice").id
    with SQLiteSessionStore(root, read_only=True) as ro:
        assert ro.read_only and ro.catalog.get_session(sid).id == sid
        for write in (lambda: ro.recording.start_trial(sid), lambda: ro.journal.log_event(sid, "x"),
                      lambda: ro.target_shelf.save_target("rope", "rope", _cloud())):
            with pytest.raises(StoreReadOnlyError, match="opened read-only"):
                write()
