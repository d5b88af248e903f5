"""The narrow protocols of ``sessions.protocols``: the SQLite store implements each (with the same
signatures), and the consumers typed with one work through a store that offers only that one."""

from __future__ import annotations

import inspect
import typing

import numpy as np
import pytest

from sessions import (
    Selection,
    SessionLookup,
    SessionRecorder,
    SessionStore,
    SQLiteSessionStore,
    StoreReader,
    TargetSource,
    TrialRecorder,
    build_preference_dataset,
    build_sl_dataset,
    export_session,
    import_session,
)
from sessions.summary import stats, summarize
from sessions.synthetic import synthetic_step
from tests.sessions.narrowed import Narrowed, members

NARROW = (SessionLookup, StoreReader, TrialRecorder, SessionRecorder, TargetSource)


def _shape(fn) -> list[tuple]:
    """A signature without its annotations: names, kinds and defaults."""
    return [(p.name, p.kind, p.default) for p in inspect.signature(fn).parameters.values()]


@pytest.mark.parametrize("protocol", [*NARROW, SessionStore], ids=lambda p: p.__name__)
def test_the_sqlite_store_is_each_protocol_writable_or_read_only(tmp_path, protocol):
    with SQLiteSessionStore(tmp_path / "s") as s:
        assert isinstance(s, protocol)
    with SQLiteSessionStore(tmp_path / "s", read_only=True) as ro:
        assert isinstance(ro, protocol)


@pytest.mark.parametrize("protocol", [*NARROW, SessionStore], ids=lambda p: p.__name__)
def test_each_protocol_method_has_the_stores_signature(protocol):
    for name in members(protocol) - {"root"}:
        assert _shape(getattr(protocol, name)) == _shape(getattr(SQLiteSessionStore, name)), name


def test_the_wide_protocol_is_the_narrow_ones_and_the_rest():
    narrow = set().union(*(members(p) for p in NARROW))
    assert narrow < members(SessionStore)
    assert members(SessionStore) - narrow == {"record_final", "resume", "annotate", "annotate_stage1",
                                              "annotate_ranking", "add_auxiliary", "save_target", "targets",
                                              "load_target", "close"}
    assert members(TrialRecorder) == {"start_trial", "end_trial", "record_step", "log_event"}
    assert members(SessionRecorder) == members(TrialRecorder) | {"create_session"}
    assert members(TargetSource) == {"latest_target"}


def test_a_narrowed_store_is_only_its_protocol(store):
    recorder = Narrowed(store, TrialRecorder)
    assert isinstance(recorder, TrialRecorder)
    assert not isinstance(recorder, SessionRecorder) and not isinstance(recorder, StoreReader)
    reader = Narrowed(store, StoreReader)
    assert isinstance(reader, StoreReader) and not isinstance(reader, TrialRecorder)
    with pytest.raises(AttributeError):
        reader.record_step  # noqa: B018


@pytest.mark.parametrize(("fn", "protocol"), [(build_sl_dataset, StoreReader), (build_preference_dataset, StoreReader),
                                              (summarize, StoreReader), (stats, StoreReader),
                                              (export_session, StoreReader), (import_session, SessionStore)],
                         ids=lambda x: getattr(x, "__name__", ""))
def test_the_sessions_consumers_are_typed_with_their_protocol(fn, protocol):
    assert typing.get_type_hints(fn)["store"] is protocol


def _fill(store) -> str:
    info = store.create_session("rope", "ranking", "alice", created=1000.0)
    for t in range(3):
        store.start_trial(info.id, seed=t)
        for i in range(2):
            store.record_step(info.id, synthetic_step("rope", t, i, seed=2, n_points=300))
        store.end_trial(info.id, t, "max_steps")
    return info.id


def test_datasets_summaries_and_exports_need_only_a_reader(store, tmp_path):
    sid = _fill(store)
    reader = Narrowed(store, StoreReader)
    for build in (build_sl_dataset, build_preference_dataset):
        through_reader = build(reader, Selection("rope"), validation_fraction=0.34)
        direct = build(store, Selection("rope"), validation_fraction=0.34)
        assert [s.key for s in through_reader.states] == [s.key for s in direct.states] and len(direct) == 6
        assert [s.split for s in through_reader.states] == [s.split for s in direct.states]
        for a, b in zip(through_reader.states, direct.states, strict=True):
            np.testing.assert_array_equal(a.points, b.points)
    assert summarize(reader, sid) == summarize(store, sid)
    assert stats(reader) == stats(store)
    report = export_session(reader, sid, tmp_path / "exp")
    assert report.steps == 6
    with SQLiteSessionStore(tmp_path / "other") as other:
        assert import_session(other, tmp_path / "exp").steps_added == 6
