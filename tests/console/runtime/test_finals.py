"""The loop stores each trial's final observation when it ends after a step that ran the robot (issue 17),
on the simulated cell: one capture at most, none when the newest observation is still the cell's state."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from console.runtime.headless import run_headless
from console.runtime.loop import Choice
from console.runtime.operators import expert_choice
from console.runtime.wiring import build_cell_loop
from sessions import Decision, TrialOutcome


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance from each of a's points to the nearest of b's, top-down (xy)."""
    return float(cKDTree(b[:, :2]).query(a[:, :2])[0].mean())


def _skip(setup, observed, proposal, rng) -> Choice:
    return Choice(Decision.skipped())


def test_a_trial_that_moved_the_object_ends_with_the_cloud_after_its_last_step(store):
    report = run_headless("rope", "guided", store, steps=2, seed=3)
    [trial] = store.trials(report.session)
    assert trial.outcome is TrialOutcome.CUT_SHORT and trial.final is not None
    final = store.load_final(trial).cloud.points
    last = list(store.steps(report.session, load_observation=True))[-1].record.observation.cloud.points
    truth = report.final_points[0]  # the simulated rope's particles after the run
    # Every particle has a cloud point within millimetres after the run (1.2 mm here); the last step's cloud,
    # taken before that step moved the rope, is 8.6 mm from them on average here.
    assert _chamfer(truth, final) < 0.003 < _chamfer(truth, last)
    assert trial.final.n_points == len(final) and not trial.final.has_frame


def test_a_trial_whose_steps_moved_nothing_has_no_final_and_costs_no_capture(store):
    setup = build_cell_loop("rope", store, "guided", seed=0)
    try:
        loop = setup.loop
        loop.start_trial(seed=0)
        for _ in range(2):
            observed = loop.observe()
            loop.finish_step(observed, loop.propose(observed.cloud), Choice(Decision.skipped()))
        captures = loop.camera.captures
        loop.end_trial(TrialOutcome.DONE)
        assert loop.camera.captures == captures  # the last step's record already holds the state
        assert store.trials(loop.session_id)[0].final is None
    finally:
        setup.close()


def test_the_observation_after_the_move_is_reused_not_captured_again(store):
    """A real cell scores each step on a new capture (``metrics_fn``): that capture is the final one."""
    setup = build_cell_loop("rope", store, "guided", seed=1)
    try:
        loop = setup.loop
        seen = []

        def metrics_fn(cloud):
            seen.append(cloud)
            return setup.sim.metrics()

        loop.metrics_fn = metrics_fn
        real = loop.robot.execute

        def without_metrics(plan, timeout_s=None):  # a driver that does not score the cell itself
            result = real(plan, timeout_s=timeout_s)
            result.info.pop("metrics", None)
            return result

        loop.robot.execute = without_metrics
        loop.start_trial(seed=1)
        observed = loop.observe()
        proposal = loop.propose(observed.cloud)
        out = loop.finish_step(observed, proposal, expert_choice(k_aux=2)(setup, observed, proposal, np.random.default_rng(0)))
        assert out.executed and len(seen) == 1
        captures = loop.camera.captures
        assert captures == 2  # the step's observation and metrics_fn's
        loop.end_trial(TrialOutcome.SUCCESS)
        assert loop.camera.captures == captures  # nothing captured twice
        trial = store.trials(loop.session_id)[0]
        np.testing.assert_array_equal(store.load_final(trial).cloud.points, seen[0].points)
    finally:
        setup.close()


def test_the_next_steps_observation_is_the_final_of_a_trial_ended_before_deciding_it(store):
    """The console observes the next step, then the operator discards the trial: that observation is final."""
    setup = build_cell_loop("rope", store, "guided", seed=1)
    try:
        loop = setup.loop
        loop.start_trial(seed=1)
        observed = loop.observe()
        proposal = loop.propose(observed.cloud)
        loop.finish_step(observed, proposal, expert_choice(k_aux=2)(setup, observed, proposal, np.random.default_rng(0)))
        following = loop.observe()
        captures = loop.camera.captures
        loop.end_trial(TrialOutcome.DISCARDED)
        assert loop.camera.captures == captures
        trial = store.trials(loop.session_id)[0]
        assert trial.outcome is TrialOutcome.DISCARDED
        np.testing.assert_array_equal(store.load_final(trial).cloud.points, following.cloud.points)
    finally:
        setup.close()


def test_a_failed_final_capture_is_logged_and_the_trial_still_ends(store, monkeypatch):
    from hardware.errors import ObjectNotFoundError
    from hardware.segmentation import Open3DSegmenter

    setup = build_cell_loop("rope", store, "guided", seed=1)
    try:
        loop = setup.loop
        loop.start_trial(seed=1)
        observed = loop.observe()
        proposal = loop.propose(observed.cloud)
        loop.finish_step(observed, proposal, expert_choice(k_aux=2)(setup, observed, proposal, np.random.default_rng(0)))

        def blind(self, frame):
            raise ObjectNotFoundError("the rope fell off the table (test)")

        monkeypatch.setattr(Open3DSegmenter, "segment", blind)
        loop.end_trial(TrialOutcome.MAX_STEPS)
        trial = store.trials(loop.session_id)[0]
        assert trial.outcome is TrialOutcome.MAX_STEPS and trial.final is None
        [event] = [e for e in store.events(loop.session_id) if e.kind == "final_observation_failed"]
        assert event.trial == 0 and "fell off the table" in event.payload["error"]
    finally:
        setup.close()
