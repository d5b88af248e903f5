"""A fast fit: the network must place samples near the annotations of the states it was trained on.

Sized by counts (2 states, 200 optimiser steps of the tiny network), so a network, loss or schedule
change that costs precision fails here in seconds; the 10-state, 10-minute figure is ``bench fit``."""

import numpy as np
import pytest

from hardware.tasks import get_task
from policy.bench_fit import bench_fit, collect_fit_states, nearest_label, oracle_fidelity, sample_fidelity
from policy.config import ModelConfig
from policy.model import DiffusionPolicy


@pytest.fixture(scope="module")
def states():
    return collect_fit_states("rope", 2, seed=0, per_trial=2)


def test_fit_states_come_from_the_real_observation_path_with_vetted_labels(states):
    assert len(states) == 2 and all(s.split == "train" for s in states)
    for s in states:
        assert s.points.shape[1] == 3 and len(s.points) > 500  # a segmented camera cloud, not sim particles
        assert len(s.actions) >= 2  # a0 and at least one vetted alternative


def test_tiny_network_learns_to_place_samples_near_its_labels(states):
    untrained = sample_fidelity(DiffusionPolicy("rope", ModelConfig.preset("tiny", get_task("rope")), device="cpu"),
                                states, n=32, seed=1000)
    r = bench_fit("rope", 2, epochs=200, model="tiny", states=states, progress=False,
                  train_overrides={"noise_draws": 4}, eval_every=100)
    assert untrained.median_cm > 10
    assert r["median_cm"] < 5.0 and r["median_cm"] < 0.35 * untrained.median_cm, r
    assert r["point_median_cm"][0] < 3.0, r  # the pick lands on the rope, near the labelled stretch
    assert r["oracle_median_cm"] < 0.05  # the sampler with a perfect denoiser is exact
    assert [c["epoch"] for c in r["curve"]] == [100, 200]


def test_nearest_label_takes_the_worse_point_and_either_order_for_unordered():
    labels = np.array([[[0, 0, 0], [1, 0, 0]]], dtype=float)
    s = np.array([[[0.01, 0, 0], [1.03, 0, 0]], [[1.0, 0, 0], [0.0, 0.02, 0]]])
    d, per = nearest_label(s, labels, ordered=True)
    assert d[0] == pytest.approx(0.03) and per[0] == pytest.approx([0.01, 0.03])
    assert d[1] == pytest.approx(1.0, abs=1e-3)
    d2, _ = nearest_label(s, labels, ordered=False)
    assert d2[1] == pytest.approx(0.02)


def test_oracle_of_the_shipped_schedule_is_sub_millimetre(states):
    pol = DiffusionPolicy("rope", ModelConfig.preset("tiny", get_task("rope")), device="cpu")
    assert oracle_fidelity(pol, states, n=64).median_cm < 0.05
