"""The step loop needs only part of the store: trials, steps and events (``TrialRecorder``), the session it
records into (``SessionRecorder``, the wiring) and the latest target (``TargetSource``, a real cell's
metrics). Driven here through stores that offer nothing else."""

from __future__ import annotations

import typing

import pytest

from console.runtime.headless import run_headless
from console.runtime.loop import CellLoop, Choice, captured_target_metrics
from console.runtime.wiring import build_cell_loop
from sessions import Decision, SessionRecorder, SessionStore, TargetSource, TrialOutcome, TrialRecorder
from tests.sessions.narrowed import Narrowed


def test_the_loop_and_its_wiring_are_typed_with_the_narrow_protocols():
    assert typing.get_type_hints(CellLoop)["store"] is TrialRecorder
    assert typing.get_type_hints(build_cell_loop)["store"] is SessionRecorder
    assert typing.get_type_hints(run_headless)["store"] is SessionRecorder
    assert typing.get_type_hints(captured_target_metrics)["store"] is TargetSource


def test_a_headless_run_records_through_a_session_recorder_alone(store):
    recorder = Narrowed(store, SessionRecorder)  # no reads, no targets, no annotations: an AttributeError
    assert not isinstance(recorder, SessionStore)
    report = run_headless("rope", "guided", recorder, steps=2, trials=2, seed=3, choose=_skip)
    assert report.outcomes == ["cut_short", "cut_short"] and report.errors == []
    assert [t.outcome for t in store.trials(report.session)] == [TrialOutcome.CUT_SHORT] * 2
    steps = [s.key for s in store.steps(report.session)]
    assert [(k.trial, k.index) for k in steps] == [(0, 0), (0, 1), (1, 0), (1, 1)]


def test_the_loop_itself_writes_only_through_a_trial_recorder(store):
    setup = build_cell_loop("rope", store, "guided", seed=0)
    try:
        loop = setup.loop
        loop.store = Narrowed(store, TrialRecorder)
        loop.start_trial(seed=0)
        observed = loop.observe()
        loop.finish_step(observed, loop.propose(observed.cloud), _skip())
        loop.emergency_stop("test stop")
        assert loop.clear_emergency_stop() == "test stop"
        loop.end_trial(TrialOutcome.STOPPED)
        kinds = [e.kind for e in store.events(loop.session_id)]
        assert kinds[-3:] == ["emergency_stop", "emergency_stop_cleared", "trial_ended"]
        assert [t.outcome for t in store.trials(loop.session_id)] == [TrialOutcome.STOPPED]
        assert len(list(store.steps(loop.session_id))) == 1
    finally:
        setup.close()


def _skip(*_) -> Choice:
    return Choice(Decision.skipped())  # nothing moves: a cheap step


def test_a_real_cells_metrics_need_only_a_target_source(store):
    setup = build_cell_loop("rope", store, "guided", seed=0)
    try:
        cloud = setup.loop.observe().cloud
        fn = captured_target_metrics(Narrowed(store, TargetSource), setup.loop.task)
        with pytest.raises(ValueError, match="no target captured for object 'rope'"):
            fn(cloud)
        store.save_target(setup.loop.task, "rope", cloud)
        assert fn(cloud).iou == pytest.approx(1.0)
    finally:
        setup.close()
