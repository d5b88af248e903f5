"""The scripted stand-ins for the operator: what guided mode's expert records and what it executes."""

from __future__ import annotations

import numpy as np
import pytest

from console.runtime.operators import expert_choice
from console.runtime.wiring import build_cell_loop
from hardware.errors import UsageError


def test_the_mixture_executes_one_of_the_labels_it_records(store):
    setup = build_cell_loop("rope", store, "guided", seed=4)
    try:
        loop = setup.loop
        loop.start_trial(seed=4)
        observed = loop.observe()
        proposal = loop.propose(observed.cloud)
        executed = set()
        for s in range(6):
            a0 = expert_choice(k_aux=3)(setup, observed, proposal, np.random.default_rng(s))
            mix = expert_choice(k_aux=3, execute="mixture")(setup, observed, proposal, np.random.default_rng(s))
            # The same labels either way (the draw comes after the annotation); a0 executes a0.
            assert np.array_equal(mix.stage1.a0.points, a0.stage1.a0.points)
            assert [a.points.tolist() for a in mix.stage1.auxiliary] == [a.points.tolist() for a in a0.stage1.auxiliary]
            assert a0.action is a0.stage1.a0
            labels = [mix.stage1.a0, *mix.stage1.auxiliary]
            [i] = [j for j, lab in enumerate(labels) if lab is mix.action]
            executed.add(i)
        assert 0 in executed and len(executed) >= 3  # a0 and auxiliary labels both run
    finally:
        setup.close()
    with pytest.raises(UsageError, match="execute"):
        expert_choice(execute="best")
