"""Training datasets: the right states with the right labels, a deterministic split by trial."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hardware.annotation import RankingAnnotation
from sessions import (
    InvalidRecordError,
    Selection,
    Stage1Annotation,
    StepKey,
    UnknownSessionError,
    build_preference_dataset,
    build_sl_dataset,
    split_trials,
)
from sessions.synthetic import synthetic_step


def fill(store, task="rope", operator="alice", trials=4, steps=3, created=1000.0, annotate=True, seed=0):
    info = store.create_session(task, "guided", operator, created=created)
    for t in range(trials):
        store.start_trial(info.id, seed=t)
        for i in range(steps):
            store.record_step(info.id, synthetic_step(task, t, i, seed=seed, n_points=300, with_annotations=annotate))
        store.end_trial(info.id, t, "max_steps")
    return info


def test_sl_dataset_holds_cloud_a0_and_auxiliary_per_state(store):
    info = fill(store)
    ds = build_sl_dataset(store, Selection("rope"), validation_fraction=0.25)
    assert len(ds) == 12 and ds.skipped == () and ds.primitive.value == "pick_place"
    s = ds.states[4]
    want = synthetic_step("rope", s.key.trial, s.key.index, n_points=300)
    np.testing.assert_array_equal(s.points, want.observation.cloud.points)
    np.testing.assert_array_equal(s.a0, want.stage1.a0.points)
    assert s.auxiliary.shape == (9, 2, 3) and s.auxiliary.dtype == np.float32 and s.points.dtype == np.float32
    np.testing.assert_array_equal(s.auxiliary[2], want.stage1.auxiliary[2].points)
    assert s.a0_source == "stage1" and s.key.session_id == info.id


def test_sl_dataset_uses_the_latest_revision(store):
    info = fill(store, trials=1, steps=2)
    key = StepKey(info.id, 0, 1)
    new_a0 = synthetic_step("rope", 5, 5).candidates[0]
    store.annotate_stage1(key, Stage1Annotation(new_a0, ()))
    store.annotate_stage1(StepKey(info.id, 0, 0), None)  # retracted: the state leaves the dataset
    ds = build_sl_dataset(store, Selection("rope"))
    assert [s.key for s in ds.states] == [key]
    np.testing.assert_array_equal(ds.states[0].a0, new_a0.points)
    assert ds.states[0].auxiliary.shape == (0, 2, 3)


def test_stage2_a0_feeds_sl_only_when_asked(store):
    info = store.create_session("rope", "ranking", "alice")
    store.start_trial(info.id)
    step = synthetic_step("rope", 0, 0, with_annotations=False)
    a0 = step.candidates[2]
    store.record_step(info.id, dataclasses.replace(step, ranking=RankingAnnotation(8, (1, 0), (), a0=a0, a0_better=True)))
    assert len(build_sl_dataset(store, Selection("rope"))) == 0
    ds = build_sl_dataset(store, Selection("rope"), use_ranking_a0=True)
    assert len(ds) == 1 and ds.states[0].a0_source == "ranking"
    np.testing.assert_array_equal(ds.states[0].a0, a0.points)


def test_preference_dataset_holds_cloud_candidates_and_ranking(store):
    fill(store, trials=2, steps=2)
    ds = build_preference_dataset(store, Selection("rope"))
    assert len(ds) == 4
    s = ds.states[3]
    want = synthetic_step("rope", s.key.trial, s.key.index, n_points=300)
    assert s.candidates.shape == (8, 2, 3)
    np.testing.assert_array_equal(s.candidates[5], want.candidates[5].points)
    assert s.annotation.ranking == want.ranking.ranking and s.annotation.a0_better == want.ranking.a0_better
    np.testing.assert_allclose(s.rewards, want.rewards, rtol=1e-6)


def test_unannotated_states_are_left_out(store):
    fill(store, annotate=False)
    assert len(build_sl_dataset(store, Selection("rope"))) == 0
    assert len(build_preference_dataset(store, Selection("rope"))) == 0


def test_selection_by_task_sessions_dates_and_operator(store):
    a = fill(store, operator="alice", created=1000.0, trials=1)
    b = fill(store, operator="bob", created=2000.0, trials=1)
    fill(store, task="granular", created=1500.0, trials=1)
    sids = lambda ds: {s.key.session_id for s in ds.states}  # noqa: E731
    assert sids(build_sl_dataset(store, Selection("rope"))) == {a.id, b.id}
    assert sids(build_sl_dataset(store, Selection("rope", operator="bob"))) == {b.id}
    assert sids(build_sl_dataset(store, Selection("rope", since=1500.0))) == {b.id}
    assert sids(build_sl_dataset(store, Selection("rope", until=1500.0))) == {a.id}
    assert sids(build_sl_dataset(store, Selection("rope", sessions=(b.id,)))) == {b.id}
    assert build_sl_dataset(store, Selection("granular")).primitive.value == "sweep"


def test_a_selection_naming_a_wrong_session_is_refused(store):
    g = fill(store, task="granular", trials=1)
    with pytest.raises(InvalidRecordError, match="not a 'rope' session"):
        build_sl_dataset(store, Selection("rope", sessions=(g.id,)))
    with pytest.raises(UnknownSessionError):
        build_sl_dataset(store, Selection("rope", sessions=("nope",)))
    with pytest.raises(InvalidRecordError, match="needs a task"):
        Selection("")


def test_split_is_by_trial_and_deterministic(store):
    fill(store, trials=10, steps=3)
    ds1 = build_sl_dataset(store, Selection("rope"), validation_fraction=0.3, split_seed=1)
    ds2 = build_sl_dataset(store, Selection("rope"), validation_fraction=0.3, split_seed=1)
    split = {s.key: s.split for s in ds1.states}
    assert split == {s.key: s.split for s in ds2.states}
    by_trial: dict = {}
    for s in ds1.states:
        by_trial.setdefault(s.key.trial, set()).add(s.split)
    assert all(len(v) == 1 for v in by_trial.values())  # no trial straddles the split
    assert sum(v == {"validation"} for v in by_trial.values()) == 3
    assert len(ds1.train) == 21 and len(ds1.validation) == 9
    ds3 = build_sl_dataset(store, Selection("rope"), validation_fraction=0.3, split_seed=2)
    assert {s.key.trial for s in ds3.validation} != {s.key.trial for s in ds1.validation}
    # SL and preference datasets of the same trials agree on the split.
    pref = build_preference_dataset(store, Selection("rope"), validation_fraction=0.3, split_seed=1)
    assert {s.key: s.split for s in pref.states} == split


def test_split_trials_edge_cases():
    trials = [("s", i) for i in range(5)]
    assert split_trials(trials, 0.0) == frozenset()
    assert len(split_trials(trials, 0.01)) == 1  # a requested validation set is never empty
    assert len(split_trials(trials, 0.99)) == 4  # ... and never takes everything
    assert len(split_trials(trials, 1.0)) == 5
    assert split_trials([("s", 0)], 0.5) == frozenset()
    assert split_trials(reversed(trials), 0.4, seed=3) == split_trials(trials, 0.4, seed=3)
    with pytest.raises(InvalidRecordError, match="validation_fraction"):
        split_trials(trials, 1.5)


def test_a_missing_blob_skips_its_state_and_says_so(store):
    info = fill(store, trials=1, steps=3)
    st = store.read_step(StepKey(info.id, 0, 1), load_observation=False)
    (store.root / st.blob).unlink()
    ds = build_sl_dataset(store, Selection("rope"))
    assert [s.key.index for s in ds.states] == [0, 2]
    assert [p.key for p in ds.skipped] == [st.key] and "missing" in ds.skipped[0].problem


def test_rerecorded_and_discarded_trials_stay_stored_but_leave_training_data_unless_asked(store):
    info = store.create_session("rope", "guided", "alice")
    for t, outcome in enumerate(["success", "rerecorded", "discarded", "max_steps"]):
        store.start_trial(info.id, seed=t)
        store.record_step(info.id, synthetic_step("rope", t, 0, n_points=300))
        store.end_trial(info.id, t, outcome)
    for build in (build_sl_dataset, build_preference_dataset):
        assert {s.key.trial for s in build(store, Selection("rope")).states} == {0, 3}
        every = build(store, Selection("rope", include_discarded=True))
        assert {s.key.trial for s in every.states} == {0, 1, 2, 3}
    assert [t.outcome.value for t in store.trials(info.id)] == ["success", "rerecorded", "discarded", "max_steps"]
    assert len(list(store.steps(info.id))) == 4  # marked, never deleted
