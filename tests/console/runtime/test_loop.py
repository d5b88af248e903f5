"""The step loop on the simulated cell: the same path the TUI drives, decided by scripted operators."""

import json

import numpy as np
import pytest

from console.cli import main
from console.runtime.headless import run_headless
from console.runtime.loop import Choice, Proposal
from console.runtime.operators import expert_choice
from console.runtime.wiring import build_cell_loop
from hardware.primitives import Action
from policy import DiffusionPolicy
from policy.config import ModelConfig
from sessions import Decision, open_store


def test_guided_run_records_expert_annotations_and_safe_executions(store):
    report = run_headless("rope", "guided", store, steps=2, seed=3)
    steps = [s.record for s in store.steps(report.session)]
    assert [s.index for s in steps] == [0, 1]
    for st in steps:
        assert st.decision.kind.value == "overridden"
        # The vetted expert's auxiliary actions: at most K = 9, each a good alternative (lookahead).
        assert st.stage1 is not None and st.stage1.a0 is not None and 1 <= len(st.stage1.auxiliary) <= 9
        assert st.safety and st.safety[-1].ok
        assert st.execution is not None and st.execution.ok
        assert st.metrics_after is not None and np.isfinite(st.metrics_after.emd)
    assert report.outcomes == ["cut_short"]  # 2 of the rope's 20 steps


def test_an_unsafe_choice_never_reaches_the_robot(store):
    setup = build_cell_loop("rope", store, "guided", seed=0)
    try:
        loop = setup.loop
        before = setup.sim.obj.state_arrays()
        observed = loop.observe()
        off = Action(loop.task.primitive, [[0.0, 0.0, 0.01], [0.7, 0.0, 0.01]], loop.task.params)
        out = loop.finish_step(observed, Proposal((), None, None, (), {}), Choice(Decision.overridden(off), off))
        assert out.execution is None and not out.verdicts[0].ok
        assert "off the table" in out.verdicts[0].reasons[0]
        assert setup.loop.robot.executed == []
        after = setup.sim.obj.state_arrays()
        assert all(np.array_equal(before[k], after[k]) for k in before)
        stored = next(iter(store.steps(loop.session_id))).record
        assert stored.execution is None and not stored.safety[0].ok
        with pytest.raises(ValueError, match="only an ok safety verdict"):
            loop.execute(object())
    finally:
        setup.close()


def _untrained_policy(task: str) -> DiffusionPolicy:
    from hardware.tasks import get_task

    t = get_task(task)
    return DiffusionPolicy(t, ModelConfig.tiny(n_points=256), seed=0)


def test_autonomous_run_takes_the_best_rewarded_safe_candidate(store):
    class ByX:
        identity = "test:x"

        def score(self, cloud, candidates):
            return -np.asarray(candidates)[:, 0, 0]  # prefers picks with small x

    report = run_headless("rope", "autonomous", store, steps=1, seed=2, proposer=_untrained_policy("rope"),
                          scorer=ByX(), n_candidates=4)
    step = report.trials[0][0]
    assert step.rewards is not None and len(step.rewards) == 4
    ok = [v for v in step.verdicts if v.ok]
    assert ok and step.chosen == ok[0].candidate
    refused = [v.candidate for v in step.verdicts if not v.ok]
    order = list(np.argsort(-np.asarray(step.rewards), kind="stable"))
    assert order[: len(refused) + 1] == [*refused, step.chosen]


def test_ranking_run_records_the_oracles_ranking(store):
    report = run_headless("rope", "ranking", store, steps=1, seed=5, proposer=_untrained_policy("rope"),
                          n_candidates=4)
    st = next(iter(store.steps(report.session))).record
    assert st.ranking is not None and st.ranking.n_candidates == 4 and st.ranking.a0 is not None
    assert len(st.candidates) == 4


def test_run_cli_json_and_its_errors(tmp_path, capsys):
    root = tmp_path / "s"
    assert main(["run", "--task", "tshirt", "--mode", "guided", "--headless", "--steps", "1",
                 "--sessions", str(root), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert set(data) >= {"session", "steps"}
    assert set(data["steps"][0]) >= {"index", "decision", "chosen", "rewards", "verdict", "metrics"}
    assert set(data["steps"][0]["metrics"]) == {"iou", "coverage", "emd"}
    assert main(["run", "--task", "rope", "--mode", "ranking", "--headless", "--sessions", str(root)]) == 2
    assert "needs --policy" in capsys.readouterr().err
    assert main(["run", "--task", "rope", "--mode", "guided", "--sessions", str(root)]) == 2
    assert "--headless" in capsys.readouterr().err


def test_collection_sized_in_states_spans_trials(store):
    # The expert unfolds in one fling; a0 alone (k = 0) is enough here: no labels to vet.
    report = run_headless("tshirt", "guided", store, states=3, seed=0, choose=expert_choice(0))
    assert sum(len(t) for t in report.trials) == 3 and len(report.trials) == 3
    assert report.outcomes == ["success"] * 3
    assert [t.seed for t in store.trials(report.session)] == [0, 1, 2]


def test_autonomous_run_with_a_method_reuses_its_scores_and_order(store, tmp_path):
    from policy.methods import build_method

    sl = _untrained_policy("rope")
    dpo = DiffusionPolicy(sl.task, sl.model_config, seed=1)  # a different network: non-zero implicit rewards
    method = build_method("deformpam", {"sl": sl, "dpo": dpo}, check_reference=False)
    report = run_headless("rope", "autonomous", store, steps=1, seed=4, method=method, n_candidates=4)
    step = report.trials[0][0]
    rec = next(iter(store.steps(report.session))).record
    assert rec.scorer == method.scorer.identity and len(rec.rewards) == 4
    assert store.get_session(report.session).policy["method"] == "deformpam"
    # the loop's proposal is the method's own decision for the same cloud and seed, bit for bit
    setup = build_cell_loop("rope", store, "autonomous", seed=4, method=method, n_candidates=4)
    try:
        observed = setup.loop.observe()
        proposal = setup.loop.propose(observed.cloud, seed=123)
        direct = method.propose_and_score(observed.cloud, 4, seed=123)
        assert np.array_equal(np.stack([a.points for a in proposal.candidates]), direct.candidates.points)
        assert np.allclose(proposal.rewards, direct.rewards) and proposal.order == direct.order
        assert proposal.order == tuple(int(i) for i in np.argsort(-np.asarray(proposal.rewards), kind="stable"))
    finally:
        setup.close()
    assert step.chosen is None or step.chosen == next(v.candidate for v in step.verdicts if v.ok)


def test_run_cli_builds_the_method_its_checkpoints_name(tmp_path, capsys):
    sl, other = _untrained_policy("rope"), DiffusionPolicy(_untrained_policy("rope").task, ModelConfig.tiny(n_points=256),
                                                            seed=3)
    sl.save(tmp_path / "sl")
    other.save(tmp_path / "dpo")
    root = tmp_path / "s"
    args = ["run", "--task", "rope", "--mode", "autonomous", "--headless", "--steps", "1", "-n", "3",
            "--sessions", str(root), "--policy", str(tmp_path / "sl"), "--json"]
    assert main([*args, "--dpo", str(tmp_path / "dpo")]) == 0
    data = json.loads(capsys.readouterr().out)
    store = open_store(root, create=False)
    try:
        assert store.get_session(data["session"]).policy["method"] == "deformpam"
        assert len(data["steps"][0]["rewards"]) == 3
    finally:
        store.close()
    assert main([*args, "--method", "random"]) == 0
    capsys.readouterr()
    assert main([*args, "--dpo", str(tmp_path / "dpo"), "--method", "sl"]) == 2
    assert "also given: ['dpo']" in capsys.readouterr().err
    assert main([*args, "--method", "deformpam"]) == 2
    assert "needs checkpoints for roles ['sl', 'dpo']; missing: ['dpo']" in capsys.readouterr().err
    assert main([*args[:-3], "--policy", str(tmp_path / "sl"), "--task", "tshirt", "--json"]) == 2


def test_captured_target_metrics_score_against_the_latest_capture(store):
    from console.runtime.loop import captured_target_metrics

    setup = build_cell_loop("rope", store, "guided", seed=0)
    try:
        cloud = setup.loop.observe().cloud
        fn = captured_target_metrics(store, setup.loop.task)
        with pytest.raises(ValueError, match="no target captured for object 'rope'"):
            fn(cloud)
        store.save_target(setup.loop.task, "rope", cloud, session_id=setup.loop.session_id)
        m = fn(cloud)  # the cloud against itself
        assert m.iou == pytest.approx(1.0) and m.coverage == pytest.approx(1.0) and m.emd < 1e-3
        sim_m = setup.sim.metrics()
        assert abs(sim_m.iou - m.iou) > 0.1  # the simulated cell's own target is another shape
    finally:
        setup.close()


def test_a_segmentation_failure_ends_its_trial_and_the_run_goes_on(store, monkeypatch):
    from hardware.errors import ObjectNotFoundError
    from hardware.segmentation import Open3DSegmenter

    real = Open3DSegmenter.segment
    calls = {"n": 0}

    def flaky(self, frame):
        calls["n"] += 1
        if calls["n"] == 2:  # the second capture of the run: trial 0, step 1
            raise ObjectNotFoundError("none looks like the rope (test)")
        return real(self, frame)

    monkeypatch.setattr(Open3DSegmenter, "segment", flaky)
    report = run_headless("rope", "guided", store, steps=2, trials=2, seed=3)
    assert report.outcomes == ["failed", "cut_short"]
    assert len(report.trials[0]) == 1 and len(report.trials[1]) == 2
    assert report.errors == ["trial 0 step 1: none looks like the rope (test)"]
    events = [e for e in store.events(report.session) if e.kind == "perception_failed"]
    assert len(events) == 1 and events[0].trial == 0 and "rope (test)" in events[0].payload["error"]
    assert [t.outcome for t in store.trials(report.session)] == ["failed", "cut_short"]
    assert len(list(store.steps(report.session))) == 3  # what was recorded before the failure is kept


def _skip(setup, observed, proposal, rng) -> Choice:
    return Choice(Decision.skipped())  # nothing moves: a cheap step


def test_a_trial_ends_as_max_steps_only_at_the_tasks_step_limit(store):
    """A trial that the run's own budget ends early is ``cut_short`` (issue 17: ``--states 5`` on the rope,
    which allows 20 steps, was recorded as ``max_steps``)."""
    limit = run_headless("rope", "guided", store, seed=0, choose=_skip)
    assert [len(t) for t in limit.trials] == [20] and limit.outcomes == ["max_steps"]
    states = run_headless("rope", "guided", store, states=5, seed=0, choose=_skip)
    assert [len(t) for t in states.trials] == [5] and states.outcomes == ["cut_short"]
    steps = run_headless("rope", "guided", store, steps=3, seed=0, choose=_skip)
    assert steps.outcomes == ["cut_short"]
    assert [t.outcome for t in store.trials(states.session)] == ["cut_short"]


def test_a_run_that_never_sees_the_object_gives_up_with_the_reason(store, monkeypatch):
    from hardware.errors import ObjectNotFoundError, SegmentationError
    from hardware.segmentation import Open3DSegmenter

    def blind(self, frame):
        raise ObjectNotFoundError("no rope here (test)")

    monkeypatch.setattr(Open3DSegmenter, "segment", blind)
    with pytest.raises(SegmentationError, match="5 trials in a row could not see the object.*no rope here"):
        run_headless("rope", "guided", store, states=10, seed=0)


@pytest.mark.parametrize(("joint", "value", "words"), [(3, float("nan"), "not a finite angle"),
                                                     (12, 9.0, "beyond its limits")])
def test_an_invalid_joint_reading_stops_the_robot_and_is_recorded_not_planned_from(store, joint, value, words):
    setup = build_cell_loop("rope", store, "guided", seed=0)
    try:
        loop, robot = setup.loop, setup.loop.robot
        before = setup.sim.obj.state_arrays()
        observed = loop.observe()
        stops = []
        real_stop = robot.stop
        robot.stop = lambda reason: (stops.append(True), real_stop(reason))[1]
        checks = []
        real_check = loop.checker.check
        loop.checker.check = lambda *a, **k: (checks.append(a), real_check(*a, **k))[1]
        robot.corrupt_reading(joint, value)  # a broken encoder
        pick = Action(loop.task.primitive, [[0.15, -0.05, 0.01], [0.25, 0.15, 0.01]], loop.task.params)
        out = loop.finish_step(observed, Proposal((), None, None, (), {}), Choice(Decision.overridden(pick), pick))
        assert out.stopped and not out.executed and out.execution.status.value == "stopped"
        assert stops == [True] and checks == [] and robot.executed == []  # stopped, nothing planned or moved
        assert robot.joint_names[joint] in (robot.stop_latched or "")  # latched in the robot, with why
        name = robot.joint_names[joint]
        assert words in out.verdicts[0].reasons[0] and name in out.verdicts[0].reasons[0]
        after = setup.sim.obj.state_arrays()
        assert all(np.array_equal(before[k], after[k]) for k in before)
        (ev,) = [e for e in store.events(loop.session_id) if e.kind == "emergency_stop"]
        assert ev.payload["cause"] == "invalid_joint_state" and name in ev.payload["reason"]
        assert ev.trial == loop.trial and ev.step == 0
        stored = next(iter(store.steps(loop.session_id))).record
        assert stored.execution is not None and not stored.execution.ok and not stored.safety[0].ok
        assert loop.halted is not None and words in loop.halted
    finally:
        setup.close()


def test_an_emergency_stop_blocks_execution_until_a_person_clears_it(store):
    """Issue 17: after a stop nothing may run until it is cleared explicitly, and both are recorded."""
    setup = build_cell_loop("rope", store, "guided", seed=0)
    try:
        loop, robot = setup.loop, setup.loop.robot
        loop.start_trial(seed=0)
        observed = loop.observe()
        pick = Action(loop.task.primitive, [[0.15, -0.05, 0.01], [0.25, 0.15, 0.01]], loop.task.params)
        verdict = loop.check(pick)
        assert verdict.ok
        assert loop.emergency_stop("operator pressed E-STOP") == {"cause": "operator", "reason": "operator pressed E-STOP"}
        with pytest.raises(ValueError, match="emergency stop is engaged"):
            loop.execute(verdict)
        out = loop.finish_step(observed, Proposal((), None, None, (), {}), Choice(Decision.overridden(pick), pick))
        assert out.stopped and "not executed" in out.execution.message and robot.executed == []
        assert loop.clear_emergency_stop() == "operator pressed E-STOP" and loop.halted is None
        assert loop.clear_emergency_stop() is None  # nothing engaged: nothing recorded
        kinds = [(e.kind, e.payload.get("reason")) for e in store.events(loop.session_id)
                 if e.kind.startswith("emergency_stop")]
        assert kinds == [("emergency_stop", "operator pressed E-STOP"), ("emergency_stop_cleared", "operator pressed E-STOP")]
        out = loop.finish_step(loop.observe(), Proposal((), None, None, (), {}), Choice(Decision.overridden(pick), pick))
        assert out.executed and len(robot.executed) == 1
    finally:
        setup.close()


def test_a_stop_the_robot_reports_latches_the_loop_and_one_release_clears_both(store):
    """The robot's own stop (its button, a driver's stop) latches in the robot; the loop says so too
    (event, ``halted``), nothing runs, and ``clear_emergency_stop`` releases both."""
    from hardware.sim.fake_robot import Fault, FaultKind

    setup = build_cell_loop("rope", store, "guided", seed=0)
    try:
        loop, robot = setup.loop, setup.loop.robot
        observed = loop.observe()
        pick = Action(loop.task.primitive, [[0.15, -0.05, 0.01], [0.25, 0.15, 0.01]], loop.task.params)
        robot.inject(Fault(FaultKind.STOP, at=0.3, message="stop button on the teach pendant"))
        out = loop.finish_step(observed, Proposal((), None, None, (), {}), Choice(Decision.overridden(pick), pick))
        assert out.stopped and robot.stop_latched is not None
        assert loop.halted == "the robot stopped: stop button on the teach pendant"
        (ev,) = [e for e in store.events(loop.session_id) if e.kind == "emergency_stop"]
        assert ev.payload["cause"] == "robot"
        assert robot.home().status.value == "refused"  # latched: not even home
        assert loop.clear_emergency_stop() == "the robot stopped: stop button on the teach pendant"
        assert loop.halted is None and robot.stop_latched is None and robot.home().ok
    finally:
        setup.close()
