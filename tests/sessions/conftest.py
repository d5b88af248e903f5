"""Seeded fixtures for the session store: a store per test, a rope session, synthetic steps."""

from __future__ import annotations

import numpy as np
import pytest

from sessions import SQLiteSessionStore
from sessions.records import StepRecord
from sessions.synthetic import synthetic_step


@pytest.fixture
def store(tmp_path):
    with SQLiteSessionStore(tmp_path / "store") as s:
        yield s


@pytest.fixture
def session(store):
    """A ranking session of the rope task with trial 0 open."""
    info = store.create_session("rope", "ranking", "alice", cell_hash="ab" * 32, policy={"sl": "sha256:01"})
    store.start_trial(info.id, seed=7)
    return info


def record_n(store, sid: str, n: int, trial: int = 0, seed: int = 0, **kw) -> list[StepRecord]:
    steps = [synthetic_step("rope", trial, i, seed=seed, **kw) for i in range(n)]
    for s in steps:
        store.record_step(sid, s)
    return steps


def assert_same_step(got: StepRecord, want: StepRecord, annotations: bool = True) -> None:
    """Field-by-field equality of a read-back step with the one that was recorded."""
    assert (got.trial, got.index) == (want.trial, want.index)
    if want.observation is not None and got.observation is not None:
        np.testing.assert_array_equal(got.observation.cloud.points, want.observation.cloud.points)
        np.testing.assert_array_equal(got.observation.cloud.colors, want.observation.cloud.colors)
        assert (got.observation.frame is None) == (want.observation.frame is None)
        if want.observation.frame is not None:
            np.testing.assert_array_equal(got.observation.frame.depth, want.observation.frame.depth)
            np.testing.assert_array_equal(got.observation.frame.color, want.observation.frame.color)
            assert got.observation.frame.meta == want.observation.frame.meta
    assert len(got.candidates) == len(want.candidates)
    for a, b in zip(got.candidates, want.candidates, strict=True):
        assert a.primitive is b.primitive
        np.testing.assert_array_equal(a.points, b.points)
    assert got.rewards == want.rewards and got.scorer == want.scorer
    assert got.decision.kind is want.decision.kind and got.decision.candidate == want.decision.candidate
    assert got.safety == want.safety and got.execution == want.execution
    assert got.timings == want.timings and got.created == want.created
    if annotations:
        assert (got.stage1 is None) == (want.stage1 is None)
        if want.stage1 is not None:
            np.testing.assert_array_equal(got.stage1.a0.points, want.stage1.a0.points)
            assert len(got.stage1.auxiliary) == len(want.stage1.auxiliary)
        assert (got.ranking is None) == (want.ranking is None)
        if want.ranking is not None:
            r, w = got.ranking, want.ranking
            assert (r.ranking, r.unrankable, r.a0_better, r.n_candidates) == (w.ranking, w.unrankable, w.a0_better, w.n_candidates)
