"""``deformpam_toys``: the toy data sits below ``policy`` (imports ``hardware`` only), so its states are
plain dataclasses that the policy reads through its protocols (docs/decisions/0078-toy-data-outside-the-library.md)."""

import numpy as np

import deformpam_toys as toys
from policy.data import SLState, check_state, split_by_trial, trial_of
from policy.pairs import PreferenceState, count_pairs, state_pairs


def test_stage1_toys_are_sl_states_with_known_modes():
    for states in (toys.toy_states("rope", 4, k_aux=3, seed=1), toys.toy_sl_states("rope", 3, k_aux=3, seed=1)):
        for i, s in enumerate(states):
            assert isinstance(s, SLState)
            pts, acts = check_state(s, i)
            assert acts.shape == (4, 2, 3) and acts.dtype == np.float32
            np.testing.assert_array_equal(s.actions, acts)
            idx, dist = toys.assign_modes(acts, s.modes)  # every label is one of the two modes
            assert set(idx.tolist()) == {0, 1} and dist.max() < 1e-5


def test_stage2_toys_are_preference_states_with_pairs():
    states = toys.toy_preference_states("rope", 3, n_candidates=6, seed=2, split="train")
    for i, s in enumerate(states):
        assert isinstance(s, PreferenceState)
        sp = state_pairs(s, i)
        assert sp.trial == ("toy-pref", i) and sp.split == "train" and len(sp.pairs) > 0
    assert count_pairs(states)["states"] == 3


def test_toys_are_a_function_of_the_seed():
    a, b = toys.toy_states(seed=3), toys.toy_states(seed=3)
    assert all(np.array_equal(x.points, y.points) and np.array_equal(x.actions, y.actions) for x, y in zip(a, b, strict=True))
    np.testing.assert_array_equal(toys.sheet_cloud(seed=5), toys.sheet_cloud(seed=5))
    assert not np.array_equal(toys.sheet_cloud(seed=5), toys.sheet_cloud(seed=6))


def test_toy_trials_hold_out_whole_trials():
    states = toys.toy_states("rope", 8, n_trials=4, n_points=100)
    assert sorted({trial_of(s) for s in states}) == [("toy", t) for t in range(4)]
    train, val = split_by_trial(states, 0.25, seed=0)
    assert len({trial_of(states[i]) for i in val}) == 1
    assert not {trial_of(states[i]) for i in val} & {trial_of(states[i]) for i in train}
