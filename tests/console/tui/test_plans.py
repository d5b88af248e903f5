"""The console draws the checked plans in the viewer and puts a reviewed trial on its timeline (issue 17),
on the simulated cell and the fake robot."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from console.tui.app import ConsoleApp
from console.tui.screens import ReviewScreen
from console.viewer import PlanSketch, Viewer
from tests.console.tui.test_app import ready, steps, wait_until
from tests.console.tui.test_modes import Refusing, setup  # noqa: F401  (the seeded rope cell, 4 candidates)
from tests.waiting import deadline


@pytest.fixture
def viewer():
    v = Viewer(port=0)
    try:
        yield v
    finally:
        v.close()


@pytest.mark.asyncio
async def test_checked_candidates_plans_reach_the_viewer_and_a_new_step_clears_them(setup, store, viewer):  # noqa: F811
    robot = setup.loop.robot
    gate, real = threading.Event(), robot.execute

    def held(plan, timeout_s=None):  # the robot waits for the test: the plan is looked at while it "runs"
        gate.wait(deadline(120))
        return real(plan, timeout_s=timeout_s)

    robot.execute = held
    checker = Refusing(setup.loop.checker)
    setup.loop.checker = checker
    app = ConsoleApp(setup.loop, viewer=viewer)
    try:
        async with app.run_test() as pilot:
            await wait_until(pilot, ready(app))
            assert viewer.state.plans is None  # nothing checked yet
            await pilot.press("down", "a")  # candidate 1: checked, then held at the robot
            await wait_until(pilot, lambda: viewer.state.plans is not None and app.busy == "executing")
            plans = viewer.state.plans
            assert isinstance(plans[1], PlanSketch) and [plans[i] for i in (0, 2, 3)] == [None] * 3
            assert viewer.state.selected == 1 and viewer.handles.plan_path is not None  # drawn while it runs
            sketcher = app._sketcher
            assert sketcher is not None and sketcher.world is not checker.inner.world  # never the checker's world
            gate.set()
            await wait_until(pilot, lambda: len(setup.loop.history) == 1 and ready(app)())
            assert viewer.state.plans is None and app.plans == {}  # a new step: the old plans are gone

            checker.bad = [app.proposal.candidates[2].points]
            await pilot.press("h")  # check all: every ok verdict's plan, none for the refused one
            await wait_until(pilot, lambda: app.busy is None and len(app.safety) == 4)
            plans = viewer.state.plans
            assert plans[2] is None and all(isinstance(plans[i], PlanSketch) for i in (0, 1, 3))
            assert app._sketcher is sketcher  # one sketcher, reused
    finally:
        gate.set()


@pytest.mark.asyncio
async def test_a_failing_sketch_is_logged_and_the_step_goes_on(setup, store, viewer, monkeypatch):  # noqa: F811
    from console.viewer import PlanSketcher

    def broken(self, plan):
        raise RuntimeError("no forward kinematics today")

    monkeypatch.setattr(PlanSketcher, "sketch", broken)
    app = ConsoleApp(setup.loop, viewer=viewer)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        await pilot.press("a")
        await wait_until(pilot, lambda: len(setup.loop.history) == 1 and ready(app)())
        assert steps(store, app)[0].execution.ok and viewer.state.plans is None
        assert any("the plan of candidate 0 is not drawn: RuntimeError: no forward kinematics today" in m
                   for m in app.messages)


@pytest.mark.asyncio
async def test_review_puts_the_trial_on_the_viewers_timeline_and_leaving_clears_it(setup, store, viewer):  # noqa: F811
    calls: list[int] = []
    real = viewer.set_timeline

    def spy(frames):
        frames = list(frames)
        calls.append(len(frames))
        real(frames)

    viewer.set_timeline = spy
    app = ConsoleApp(setup.loop, viewer=viewer)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        await pilot.press("a")
        await wait_until(pilot, lambda: len(setup.loop.history) == 1 and ready(app)())
        await pilot.press("s")
        await wait_until(pilot, lambda: len(setup.loop.history) == 2 and ready(app)())
        recorded = list(store.steps(app.loop.session_id))
        await pilot.press("v")
        review = app.screen
        assert isinstance(review, ReviewScreen)
        assert calls == [3]  # two steps, then the state after them
        assert viewer.panel.review_folder.visible and viewer.frame == 0 and viewer.state.mode == "review"
        second = store.load_observation(recorded[1]).cloud
        np.testing.assert_array_equal(viewer.state.after.points, second.points)  # step 1's after: step 2's before
        await pilot.press("tab", "down")  # the steps table: step 1 (skipped) is the second frame
        assert viewer.frame == 1 and calls == [3]  # the same trial: the timeline is kept
        viewer.show_frame(2)  # the open trial's final state is the cell as the console sees it now
        np.testing.assert_array_equal(viewer.state.cloud.points, app.observed.cloud.points)
        assert "Final state" in viewer.panel.review.content
        await pilot.press("v")
        assert app.screen is not review and calls == [3, 0]
        assert not viewer.panel.review_folder.visible and viewer.state.after is None
        assert viewer.state.mode == "guided" and viewer.state.n == 4


class Dragged:  # what viser passes when the operator drags the Step slider (a client, not the program)
    client = object()


def drag(viewer, position: int) -> None:
    viewer.panel.timeline.value = position
    viewer._on_timeline(Dragged())


@pytest.mark.asyncio
async def test_an_ended_trials_review_ends_on_its_recorded_final_cloud(setup, store, viewer):  # noqa: F811
    """Issue 17: a trial ended after a step that moved the object keeps the cloud after that step."""
    app = ConsoleApp(setup.loop, viewer=viewer)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        await pilot.press("a")  # step 0 moves the rope
        await wait_until(pilot, lambda: len(setup.loop.history) == 1 and ready(app)())
        after = app.observed.cloud  # the cell after step 0, observed for step 1
        sid = app.loop.session_id
        await pilot.press("j", "y")  # discard trial 0 before deciding step 1
        await wait_until(pilot, lambda: app.loop.trial == 1 and ready(app)())
        trial = store.trials(sid)[0]
        assert trial.outcome.value == "discarded" and trial.final is not None
        np.testing.assert_array_equal(store.load_final(trial).cloud.points, after.points)  # no new capture
        await pilot.press("v")
        assert isinstance(app.screen, ReviewScreen)
        viewer.show_frame(1)  # trial 0's final state: it is not the open trial, its final is recorded
        assert viewer.state.cloud is not None and "Final state" in viewer.panel.review.content
        np.testing.assert_array_equal(viewer.state.cloud.points, after.points)
        assert viewer.state.message == "final state (recorded when the trial ended)"
        viewer.show_frame(0)  # step 0 shows the recorded final over it, in orange
        np.testing.assert_array_equal(viewer.state.after.points, after.points)


@pytest.mark.asyncio
async def test_a_trial_ended_by_its_step_limit_gets_its_final_in_the_worker(setup, store, viewer):  # noqa: F811
    import dataclasses

    setup.loop.task = dataclasses.replace(setup.loop.task, max_steps=1)
    app = ConsoleApp(setup.loop, viewer=viewer)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        sid = app.loop.session_id
        await pilot.press("a")  # the one step: the trial ends at its step limit, then the next one starts
        await wait_until(pilot, lambda: app.loop.trial == 1 and ready(app)())
        trial = store.trials(sid)[0]
        assert trial.outcome.value == "max_steps" and trial.final is not None
        assert "trial 0 ended: max_steps" in app.messages
        before = store.load_observation(next(store.steps(sid))).cloud.points
        assert not np.array_equal(store.load_final(trial).cloud.points, before)  # after the step, not before


@pytest.mark.asyncio
async def test_dragging_the_step_slider_selects_that_step_in_the_review(setup, store, viewer):  # noqa: F811
    app = ConsoleApp(setup.loop, viewer=viewer)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        for n, key in ((1, "a"), (2, "s"), (3, "s")):
            await pilot.press(key)
            await wait_until(pilot, lambda n=n: len(setup.loop.history) == n and ready(app)())
        await pilot.press("v")
        review = app.screen
        assert isinstance(review, ReviewScreen)
        table = review.query_one("#review-steps")

        def shown() -> tuple[int, int]:
            return table.cursor_row, review.shown.key.index

        assert shown() == (0, 0) and viewer.frame == 0
        drag(viewer, 2)  # the operator drags the slider to step 3's state
        await wait_until(pilot, lambda: shown() == (2, 2))
        assert viewer.frame == 2  # the table followed; the viewer stays where it was dragged
        assert "trial 0 step 2" in str(review.query_one("#review-detail").render())
        drag(viewer, 3)  # the final state: the last step stays selected, the viewer stays on the final state
        await pilot.pause()
        await wait_until(pilot, lambda: "the final state" in str(review.query_one("#review-detail").render()))
        assert shown() == (2, 2) and viewer.frame == 3 and "Final state" in viewer.panel.review.content
        drag(viewer, 1)
        drag(viewer, 0)  # dragged on before the table caught up: it ends where the slider ended
        await wait_until(pilot, lambda: shown() == (0, 0))
        await pilot.pause()
        assert viewer.frame == 0 and shown() == (0, 0)
        await pilot.press("tab", "down")  # the table still leads the viewer too
        await wait_until(pilot, lambda: viewer.frame == 1)
        assert shown() == (1, 1)
