from types import SimpleNamespace

import numpy as np
import pytest

from hardware.annotation import RankingAnnotation
from hardware.tasks import get_task
from policy.pairs import (
    A0,
    PairConfig,
    PreferenceError,
    PreferenceSample,
    PreferenceState,
    count_pairs,
    preference_pairs,
    state_pairs,
)

ROPE = get_task("rope")


def a0_action():
    return ROPE.make_action(np.array([[0.0, 0.0, 0.005], [0.05, 0.0, 0.005]], np.float32))


def as_tuples(pairs):
    return [(p.winner, p.loser) for p in pairs]


def test_full_example_with_a0_unrankable_and_unjudged():
    # Sorted sequence: a0 ≻ 3 ≻ 1 ≻ 4 ≻ {0}; candidate 2 is unjudged (only a0 beats it, place unknown).
    ann = RankingAnnotation(5, ranking=(3, 1, 4), unrankable=(0,), a0=a0_action(), a0_better=True)
    pairs = preference_pairs(ann, 5)
    assert as_tuples(pairs) == [
        (A0, 0),                      # distance 4
        (A0, 4), (3, 0),              # distance 3 (better winner first)
        (A0, 1), (3, 4), (1, 0),      # distance 2
        (A0, 3), (3, 1), (1, 4), (4, 0),  # distance 1
        (A0, 2),                      # a0 over the unjudged candidate: last
    ]
    assert [p.distance for p in pairs] == [4, 3, 3, 2, 2, 2, 1, 1, 1, 1, None]
    assert [p.kind for p in pairs[:3]] == ["a0", "a0", "ranked>unrankable"]
    assert count_pairs([PreferenceSample(np.zeros((3, 3)), np.zeros((5, 2, 3)), ann)]) == {
        "ranked": 3, "ranked>unrankable": 3, "a0": 5, "states": 1, "states_without_pairs": 0}


def test_without_a0_and_with_a_cap_most_distant_first():
    # 2 ≻ 0 ≻ 3 ≻ {1}; a0 annotated but not better, so no a0 pairs.
    ann = RankingAnnotation(4, ranking=(2, 0, 3), unrankable=(1,), a0=a0_action(), a0_better=False)
    full = [(2, 1), (2, 3), (0, 1), (2, 0), (0, 3), (3, 1)]
    assert as_tuples(preference_pairs(ann, 4)) == full
    assert as_tuples(preference_pairs(ann, 4, PairConfig(max_per_state=3))) == full[:3]
    assert as_tuples(preference_pairs(ann, 4, PairConfig(ranked_vs_unrankable=False))) == [(2, 3), (2, 0), (0, 3)]


def test_unrankable_keep_their_listed_order_and_small_cases():
    ann = RankingAnnotation(4, ranking=(0,), unrankable=(3, 1, 2))
    assert as_tuples(preference_pairs(ann)) == [(0, 3), (0, 1), (0, 2)]
    assert preference_pairs(RankingAnnotation(3, ranking=(1,), unrankable=())) == ()
    assert preference_pairs(RankingAnnotation(3, ranking=(), unrankable=(0, 1, 2))) == ()
    only_a0 = RankingAnnotation(2, ranking=(), unrankable=(1, 0), a0=a0_action(), a0_better=True)
    assert as_tuples(preference_pairs(only_a0)) == [(A0, 1), (A0, 0)]


def test_malformed_annotations_are_refused_with_the_field_named():
    with pytest.raises(ValueError, match="appears twice"):
        RankingAnnotation(4, ranking=(0, 1), unrankable=(1,))
    # Duck-typed annotations (no constructor checks) are re-checked by the pair builder.
    dup = SimpleNamespace(n_candidates=4, ranking=(0, 1, 0), unrankable=(), a0=None, a0_better=False)
    with pytest.raises(PreferenceError, match=r"candidate 0 appears twice \(in ranking and ranking\)"):
        preference_pairs(dup)
    out = SimpleNamespace(n_candidates=4, ranking=(0,), unrankable=(4,), a0=None, a0_better=False)
    with pytest.raises(PreferenceError, match=r"'annotation.unrankable' has candidate index 4, outside 0..3"):
        preference_pairs(out)
    no_a0 = SimpleNamespace(n_candidates=3, ranking=(0, 1), unrankable=(2,), a0=None, a0_better=True)
    with pytest.raises(PreferenceError, match=r"a0_better is set but a0 is missing \(field 'annotation.a0'\)"):
        preference_pairs(no_a0)
    bad_a0 = SimpleNamespace(n_candidates=3, ranking=(0,), unrankable=(), a0=np.zeros((3, 3)), a0_better=True)
    with pytest.raises(PreferenceError, match=r"a0 must be finite with shape \(2, 3\)"):
        preference_pairs(bad_a0)
    ann = RankingAnnotation(8, ranking=(0, 1), unrankable=(2,))
    state = PreferenceSample(np.zeros((10, 3), np.float32), np.zeros((6, 2, 3), np.float32), ann)
    with pytest.raises(PreferenceError, match=r"preference state 3: the annotation is for 8 candidates but the state "
                                              r"has 6 \(field 'annotation.n_candidates'\)"):
        state_pairs(state, 3)
    with pytest.raises(ValueError, match="max_per_state"):
        PairConfig(max_per_state=0)


def test_state_pairs_index_a0_after_the_candidates():
    rng = np.random.default_rng(0)
    cands = rng.normal(size=(3, 2, 3)).astype(np.float32)
    ann = RankingAnnotation(3, ranking=(2, 0), unrankable=(1,), a0=a0_action(), a0_better=True)
    sp = state_pairs(PreferenceSample(rng.normal(size=(20, 3)).astype(np.float32), cands, ann), 0)
    assert sp.actions.shape == (4, 2, 3)
    np.testing.assert_array_equal(sp.actions[3], ann.a0.points)
    np.testing.assert_array_equal(sp.actions[:3], cands)
    # a0 ≻ 2 ≻ 0 ≻ {1}: (a0,1) d3; (a0,0), (2,1) d2; (a0,2), (2,0), (0,1) d1.
    assert sp.pairs.tolist() == [[3, 1], [3, 0], [2, 1], [3, 2], [2, 0], [0, 1]]


def test_sessions_preference_state_satisfies_the_protocol():
    from sessions.datasets import PreferenceState as SessionsPreferenceState
    from sessions.records import StepKey

    ann = RankingAnnotation(2, ranking=(1,), unrankable=(0,))
    s = SessionsPreferenceState(StepKey("s1", 0, 0), np.zeros((5, 3), np.float32), np.zeros((2, 2, 3), np.float32),
                                ann, None, "train")
    assert isinstance(s, PreferenceState)
    sp = state_pairs(s, 0)
    assert sp.pairs.tolist() == [[1, 0]] and sp.trial == ("s1", 0) and sp.split == "train"
