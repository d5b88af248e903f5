"""The vetted expert: auxiliary actions are good alternatives (lookahead), distinct, and a0 is the expert's."""

import numpy as np
import pytest

from hardware.sim.ceiling import RULES, run_rule
from hardware.sim.registry import make_cell, make_expert
from hardware.sim.vetted import VettedExpert, VettingConfig, action_distance, lookahead_gain


@pytest.mark.parametrize("task_name,seed", [("rope", 3), ("granular", 5)])
def test_auxiliary_actions_make_at_least_half_of_a0s_progress_and_lie_apart(task_name, seed):
    cell = make_cell(task_name, seed)
    before = cell.obj.state_arrays()
    vetted = make_expert(task_name)
    assert isinstance(vetted, VettedExpert)
    ann = vetted.annotate(cell, k=9, rng=np.random.default_rng(0))
    after = cell.obj.state_arrays()
    assert all(np.array_equal(before[k], after[k]) for k in before)  # vetting simulated on clones only

    raw = make_expert(task_name, vetted=False).annotate(cell, k=9, rng=np.random.default_rng(0))
    assert np.array_equal(ann.a0.points, raw.a0.points)  # a0 stays the expert's own choice
    assert ann.gains is not None and len(ann.gains) == 1 + len(ann.auxiliary) >= 3
    g0 = ann.gains[0]
    assert g0 == pytest.approx(lookahead_gain(cell, ann.a0))
    need = vetted.threshold(g0)
    for g, a in zip(ann.gains[1:], ann.auxiliary, strict=True):
        assert g >= need
        assert g == pytest.approx(lookahead_gain(cell, a))
    pts = [ann.a0.points, *(a.points for a in ann.auxiliary)]
    sep = VettingConfig().min_separation
    for i in range(len(pts)):
        for j in range(i):
            assert action_distance(pts[i], pts[j], cell.task.primitive.ordered) >= sep - 1e-6
    # Better labels than the expert's raw list, which is what stage 1 learned from before.
    raw_gains = [lookahead_gain(cell, a) for a in raw.auxiliary]
    assert np.mean(ann.gains[1:]) > np.mean(raw_gains)


def test_k0_is_just_the_experts_a0_and_feasibility_filters_labels():
    cell = make_cell("rope", 2)
    inner = make_expert("rope", vetted=False)
    a = VettedExpert(inner).annotate(cell, k=0, rng=np.random.default_rng(0))
    assert a.auxiliary == () and np.array_equal(a.a0.points, inner.annotate(cell, k=0).a0.points)
    none_pass = VettedExpert(inner, feasible=lambda action: False).annotate(cell, k=5, rng=np.random.default_rng(0))
    assert none_pass.auxiliary == () and len(none_pass.gains) == 1


def test_ceiling_rules_run_a_trial_and_refuse_unknown_rules():
    tr = run_rule("tshirt", 100000, "mixture", k=3)
    assert 1 <= tr.steps <= 10 and tr.labels >= 1 and np.isfinite(tr.final)
    a0 = run_rule("tshirt", 100000, "a0")
    assert a0.labels == 1.0 and a0.success  # the T-shirt expert's first fling succeeds
    assert set(RULES) == {"a0", "mixture", "auxiliary"}
    with pytest.raises(ValueError, match="unknown rule"):
        run_rule("tshirt", 1, "best")


def test_tshirt_labels_are_flings_the_two_arms_can_execute():
    from hardware.cell import load_cell
    from hardware.safety.checker import SafetyChecker

    cell = make_cell("tshirt", 306)  # a crumpled state where the raw expert's a0 collides the hands
    raw = make_expert("tshirt", vetted=False).annotate(cell, k=9, rng=np.random.default_rng(0))
    ann = make_expert("tshirt").annotate(cell, k=9, rng=np.random.default_rng(0))
    checker = SafetyChecker(load_cell(), cell.task)
    assert not checker.check(raw.a0).ok
    assert len(ann.auxiliary) >= 1
    for a in (ann.a0, *ann.auxiliary):
        assert checker.check(a).ok
    checker.close()


@pytest.mark.parametrize("task", ["granular", "rope", "tshirt"])
def test_a_cell_pickles_and_its_copy_looks_ahead_alike(task):
    """Lookaheads are independent of each other, so they may run in worker processes: a cell must survive
    pickling (its task by name) and give the same one-step gains as the original."""
    import dataclasses
    import pickle

    from hardware.tasks import get_task

    cell = make_cell(task, 5)
    copy = pickle.loads(pickle.dumps(cell))
    assert copy.task is get_task(task)
    a0 = make_expert(task).annotate(cell, k=0, rng=np.random.default_rng(0)).a0
    assert lookahead_gain(copy, a0) == lookahead_gain(cell, a0)
    with pytest.raises(TypeError, match="not the registered one"):
        pickle.dumps(dataclasses.replace(get_task(task), description="a modified copy"))


def test_a_lookahead_pool_gives_the_serial_labels():
    """The vetting's lookaheads in two spawned worker processes: the same a0, auxiliary actions and gains
    (the T-shirt's workers also run the labels' PyBullet feasibility check, each in its own world)."""
    from hardware.sim.vetted import LookaheadPool

    with LookaheadPool(2) as pool:
        for task in ("granular", "rope", "tshirt"):
            cell = make_cell(task, 7)
            serial = make_expert(task).annotate(cell, k=4, rng=np.random.default_rng(3))
            parallel = make_expert(task, pool=pool).annotate(cell, k=4, rng=np.random.default_rng(3))
            assert np.array_equal(serial.a0.points, parallel.a0.points) and serial.gains == parallel.gains
            assert [a.points.tolist() for a in serial.auxiliary] == [a.points.tolist() for a in parallel.auxiliary]
            assert len(serial.auxiliary) >= 1
    with pytest.raises(ValueError, match="workers"):
        LookaheadPool(0)


def test_an_error_inside_a_lookahead_pool_stops_its_workers():
    """After an error (or ctrl-c) the workers are terminated, not waited for, and report how they ended."""
    from hardware.sim.vetted import LookaheadPool

    with pytest.raises(RuntimeError, match="operator stopped"), LookaheadPool(2) as pool:  # noqa: PT012
        procs = list(pool._pool._pool)
        assert all(p.is_alive() for p in procs)
        raise RuntimeError("operator stopped stage 1")
    assert len(procs) == 2 and not any(p.is_alive() for p in procs)
    assert all(p.exitcode is not None and p.exitcode != 0 for p in procs)  # terminated, not a clean exit
