"""Offline annotation: revisions are added, never overwritten; reading shows the latest."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.annotation import RankingAnnotation
from hardware.tasks import get_task
from sessions import InvalidRecordError, Stage1Annotation, StepKey, UnknownSessionError
from sessions.synthetic import synthetic_actions, synthetic_step
from tests.sessions.conftest import record_n

ROPE = get_task("rope")


@pytest.fixture
def key(store, session):
    store.record_step(session.id, synthetic_step("rope", 0, 0, with_annotations=False))
    return StepKey(session.id, 0, 0)


def test_a_step_without_annotations_has_none(store, key):
    st = store.read_step(key, load_observation=False)
    assert st.record.stage1 is None and st.record.ranking is None
    assert st.stage1_revision is None and store.annotation_history(key, "ranking") == ()


def test_revisions_count_up_and_reading_gives_the_latest(store, key):
    rng = np.random.default_rng(0)
    first = RankingAnnotation(8, (3, 1), (0, 2, 4, 5, 6, 7))
    second = RankingAnnotation(8, (1, 3, 5), (0, 2), a0=synthetic_actions(rng, ROPE, 1)[0], a0_better=True)
    r1 = store.annotate_ranking(key, first, author="alice")
    r2 = store.annotate_ranking(key, second, author="bob")
    assert (r1.revision, r2.revision) == (1, 2)
    st = store.read_step(key, load_observation=False)
    assert st.ranking_revision == 2 and st.record.ranking.ranking == (1, 3, 5) and st.record.ranking.a0_better
    hist = store.annotation_history(key, "ranking")
    assert [(h.revision, h.author, h.value.ranking) for h in hist] == [(1, "alice", (3, 1)), (2, "bob", (1, 3, 5))]


def test_auxiliary_actions_are_added_as_new_revisions(store, key):
    rng = np.random.default_rng(1)
    a0, *aux = synthetic_actions(rng, ROPE, 6)
    store.annotate_stage1(key, Stage1Annotation(a0, tuple(aux[:2])))
    store.add_auxiliary(key, aux[2:])
    hist = store.annotation_history(key, "stage1")
    assert [len(h.value.auxiliary) for h in hist] == [2, 5]
    latest = store.read_step(key, load_observation=False).record.stage1
    np.testing.assert_array_equal(latest.a0.points, a0.points)
    np.testing.assert_array_equal(latest.auxiliary[4].points, aux[4].points)


def test_auxiliary_actions_can_come_before_any_a0(store, key):
    aux = synthetic_actions(np.random.default_rng(2), ROPE, 2)
    rev = store.add_auxiliary(key, aux)
    assert rev.revision == 1 and rev.value.a0 is None and len(rev.value.auxiliary) == 2


def test_retracting_is_a_revision_too(store, key):
    store.annotate_ranking(key, RankingAnnotation(8, (0,), ()))
    store.annotate_ranking(key, None)
    assert store.read_step(key, load_observation=False).record.ranking is None
    assert [h.value is None for h in store.annotation_history(key, "ranking")] == [False, True]


def test_annotations_recorded_with_the_step_are_revision_one(store, session):
    record_n(store, session.id, 1)
    key = StepKey(session.id, 0, 0)
    hist = store.annotation_history(key, "stage1")
    assert [(h.revision, h.author) for h in hist] == [(1, "alice")]
    store.annotate_stage1(key, None, author="carol")
    assert store.read_step(key, load_observation=False).stage1_revision == 2


def test_bad_annotations_are_refused(store, key):
    with pytest.raises(InvalidRecordError, match="ranking judges 4 candidates, .* has 8"):
        store.annotate_ranking(key, RankingAnnotation(4, (0,), ()))
    sweep = synthetic_actions(np.random.default_rng(0), get_task("granular"), 1)[0]
    with pytest.raises(InvalidRecordError, match="sweep"):
        store.annotate_stage1(key, Stage1Annotation(sweep))
    with pytest.raises(InvalidRecordError, match="Stage1Annotation"):
        store.annotate_stage1(key, RankingAnnotation(8, (), ()))
    with pytest.raises(InvalidRecordError, match="annotation kind"):
        store.annotate(key, "stage3", None)
    with pytest.raises(UnknownSessionError, match="no step"):
        store.annotate_ranking(StepKey(key.session_id, 0, 5), None)
    assert store.annotation_history(key, "ranking") == ()
