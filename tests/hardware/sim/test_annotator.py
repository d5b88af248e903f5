import numpy as np
import pytest

from hardware.primitives import Action
from hardware.sim.annotator import LookaheadAnnotator
from hardware.sim.registry import make_cell, make_expert


@pytest.mark.parametrize("task_name", ["granular", "rope"])
def test_lookahead_ranks_by_simulated_progress(task_name):
    cell = make_cell(task_name, seed=4)
    expert = make_expert(task_name)
    before = cell.obj.state_arrays()
    good = list(expert.annotate(cell, k=3, rng=np.random.default_rng(0)).auxiliary)
    pts = cell.obj.object_points()
    p = pts[len(pts) // 2]
    noop = cell.task.make_action([p, p])  # picks or sweeps nowhere: no progress
    off_table = Action(cell.task.primitive, [[5.0, 0.0, 0.0], [0.0, 0.0, 0.0]], cell.task.params)
    cands = [*good, noop, off_table]
    res = LookaheadAnnotator(expert, k_expert=2).annotate(cell, cands, rng=np.random.default_rng(0))
    ann = res.annotation

    # Nothing in the real state changed while candidates were simulated.
    after = cell.obj.state_arrays()
    assert all(np.array_equal(before[k], after[k]) for k in before)
    # The invalid one failed with the task's message and is set aside, as is the no-op.
    i_noop, i_off = len(good), len(good) + 1
    assert set(res.failures) == {i_off} and "off the table" in res.failures[i_off]
    assert {i_noop, i_off} <= set(ann.unrankable)
    # Ranked ones are in order of gain, and all made progress.
    gains = [res.gains[i] for i in ann.ranking]
    assert gains == sorted(gains, reverse=True)
    assert all(g >= 0.005 for g in gains)
    assert set(ann.ranking) | set(ann.unrankable) == set(range(len(cands)))
    assert ann.a0 is not None
    assert ann.a0_better == (res.a0_gain > max(gains, default=-np.inf))
