"""The Textual console's mode switching, target capture, sorting, metric plot, greying after the
safety check and review screen, on the simulated cell and the fake robot."""

from __future__ import annotations

import numpy as np
import pytest

from console.runtime.wiring import build_cell_loop
from console.tui.app import ConsoleApp
from console.tui.screens import ConfirmScreen, ReviewScreen
from console.tui.widgets import metric_plot
from hardware.safety.types import CheckFailure, Verdict
from tests.console.tui.test_app import ExpertProposer, ready, steps, wait_until

REASON = "arm-table clearance 3.1 cm < 6 cm (test)"


class ByX:
    """Rewards by the first point's x (lower x = better): distinct, known rewards."""

    identity = "test:x"

    def score(self, cloud, candidates):
        return -np.asarray(candidates)[:, 0, 0]


class Refusing:
    """The real checker, except that it refuses the actions listed in ``bad``."""

    def __init__(self, inner):
        self.inner, self.bad = inner, []

    def check(self, action, start=None):
        if any(np.array_equal(action.points, b) for b in self.bad):
            return Verdict(ok=False, action=action, reasons=(CheckFailure("arm_table", REASON),))
        return self.inner.check(action, start=start)


@pytest.fixture
def setup(store):
    st = build_cell_loop("rope", store, "guided", seed=1, scorer=ByX())
    st.loop.proposer = ExpertProposer(st.sim)
    st.loop.start_trial(seed=1, initial_metrics=st.sim.metrics())
    yield st
    st.close()


def cell(app, index: int, column: str):
    return app.table.get_cell(str(index), column)


def row_order(app) -> list[int]:
    return [int(app.table.coordinate_to_cell_key((r, 0)).row_key.value) for r in range(app.table.row_count)]


def test_metric_plot_draws_one_column_per_step_and_marks_the_success_level():
    rows = metric_plot([0.0, 0.25, 0.5, 1.0, 1.5], lo=0.0, hi=1.0, height=2, threshold=0.7)
    assert rows == ["   ██ ◀", " ▄███"]
    with pytest.raises(ValueError, match="hi > lo"):
        metric_plot([0.1], lo=1.0, hi=1.0)


@pytest.mark.asyncio
async def test_the_plot_and_the_status_bar_show_the_trial_metrics(setup, store):
    app = ConsoleApp(setup.loop)
    init = setup.sim.metrics()
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        plot = str(app.plot.render())
        assert "iou over trial 0" in plot and f"latest {init.iou:.3f}" in plot
        await pilot.press("a")
        await wait_until(pilot, lambda: len(setup.loop.history) == 1 and ready(app)())
        after = setup.loop.history[0].metrics
        plot = str(app.plot.render())
        assert f"latest {after.iou:.3f} ({after.iou - init.iou:+.3f})" in plot
        status = str(app.status_bar.render())
        assert f"IoU {after.iou:.3f}" in status and "success: iou ≥ 0.7" in status


@pytest.mark.asyncio
async def test_sorting_keeps_the_selection_on_the_same_candidate(setup, store):
    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        rewards = np.asarray(app.proposal.rewards)
        await pilot.press("down", "down")
        assert app.selected == 2 and row_order(app) == [0, 1, 2, 3]
        await pilot.press("c")  # index → reward
        by_reward = [int(i) for i in np.argsort(-rewards, kind="stable")]
        assert app.sort_key == "reward" and row_order(app) == by_reward
        assert app.selected == 2 and app.table.cursor_row == by_reward.index(2)
        await pilot.click("#candidates", offset=(1, 0))  # the "#" header: back to index order
        assert app.sort_key == "index" and row_order(app) == [0, 1, 2, 3] and app.selected == 2
        await pilot.click("#candidates", offset=(5, 0))  # the "reward" header
        assert app.sort_key == "reward" and app.selected == 2
        await pilot.press("a")  # approves the candidate, not the row
        await wait_until(pilot, lambda: len(setup.loop.history) == 1)
        assert steps(store, app)[0].decision.candidate == 2


@pytest.mark.asyncio
async def test_mode_switches_start_a_new_session_and_are_recorded(setup, store):
    app = ConsoleApp(setup.loop)
    first = setup.loop.session_id
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        await pilot.press("a")
        await wait_until(pilot, lambda: len(setup.loop.history) == 1 and ready(app)())
        last = setup.loop.history[0].metrics
        await pilot.press("m")  # guided → ranking
        second = setup.loop.session_id
        assert app.mode == "ranking" and second != first
        assert "mode ranking" in str(app.status_bar.render())
        assert store.get_session(second).mode.value == "ranking"
        assert [t.outcome.value for t in store.trials(first)] == ["done"]
        assert store.trials(second)[0].initial_metrics == last  # the new trial goes on from here
        ev = [e.payload for e in store.events(first) if e.kind == "mode_switched"]
        assert ev == [{"to_mode": "ranking", "to_session": second}]
        assert [e.payload for e in store.events(second) if e.kind == "mode_switched"] == [
            {"from_mode": "guided", "from_session": first}]
        assert app.proposal is not None and app.table.row_count == 4  # the same state, now to rank

        await pilot.press("m")  # ranking → autonomous asks first
        assert isinstance(app.screen, ConfirmScreen)
        await pilot.press("escape")  # escape only cancels: no stop
        assert not isinstance(app.screen, ConfirmScreen) and not any("EMERGENCY STOP" in m for m in app.messages)
        assert app.mode == "ranking" and setup.loop.session_id == second and not app.auto_running
        await pilot.press("m", "y")
        third = setup.loop.session_id
        # RAS began (its first step may be over already, so not "is running")
        assert app.mode == "autonomous" and third != second and app.ras_started
        await wait_until(pilot, lambda: len(steps(store, app)) >= 1)
        await pilot.press("space")  # the E-STOP stops RAS whatever it is doing
        await wait_until(pilot, lambda: app.busy is None and not app.auto_running)
    assert [s.mode.value for s in store.list_sessions()] == ["guided", "ranking", "autonomous"]
    assert steps(store, app)[0].decision.kind.value == "approved"


@pytest.mark.asyncio
async def test_mode_switches_are_refused_without_a_proposer_and_during_execution(store):
    st = build_cell_loop("rope", store, "guided", seed=1)
    try:
        app = ConsoleApp(st.loop)
        sid = st.loop.session_id
        async with app.run_test() as pilot:
            await wait_until(pilot, ready(app))
            await pilot.press("m")
            assert app.mode == "guided" and st.loop.session_id == sid
            assert ("refused: mode: ranking mode needs a policy that proposes candidates (start with --policy CKPT)"
                    in app.messages)
            app.request_mode("autonomous")
            assert not isinstance(app.screen, ConfirmScreen) and app.mode == "guided"
            app.request_mode("review")
            assert any("unknown mode 'review'" in m for m in app.messages)

            st.loop.proposer = ExpertProposer(st.sim)
            await pilot.press("n")
            await wait_until(pilot, lambda: ready(app)() and app.proposal.candidates)
            st.loop.robot.time_scale = 2.0
            await pilot.press("a")
            await wait_until(pilot, lambda: app.busy == "executing")
            await pilot.press("m")
            assert "refused: mode: busy (executing); switch between steps" in app.messages
            assert app.mode == "guided" and st.loop.session_id == sid
            await pilot.press("space")
            await wait_until(pilot, lambda: app.busy is None)
        assert [s.id for s in store.list_sessions()] == [sid]
    finally:
        st.close()


@pytest.mark.asyncio
async def test_t_captures_the_segmented_cloud_as_the_tasks_target(setup, store):
    app = ConsoleApp(setup.loop, auto_first_step=False)
    async with app.run_test() as pilot:
        await pilot.press("t")
        assert "refused: target: no segmented cloud yet (press n)" in app.messages
        assert store.targets("rope") == []
        await pilot.press("n")
        await wait_until(pilot, ready(app))
        await pilot.press("t", "y")  # it asks first
        got = store.latest_target("rope", "rope")
        np.testing.assert_array_equal(got.cloud.points, app.observed.cloud.points)
        np.testing.assert_array_equal(got.cloud.colors, app.observed.cloud.colors)
        assert got.session_id == app.loop.session_id
        assert f"target rope #{got.id} ({len(app.observed.cloud)} points)" in str(app.status_bar.render())
        assert [e.kind for e in store.events(app.loop.session_id)].count("target_captured") == 1
    # A new console finds the capture.
    app2 = ConsoleApp(setup.loop, auto_first_step=False)
    async with app2.run_test():
        assert app2.target.id == got.id


@pytest.mark.asyncio
async def test_a_candidate_refused_by_the_safety_check_is_greyed_and_the_state_kept(setup, store):
    from console.viewer import Viewer
    from console.viewer._glyphs import GREY

    checker = Refusing(setup.loop.checker)
    setup.loop.checker = checker
    viewer = Viewer(port=0)
    try:
        app = ConsoleApp(setup.loop, viewer=viewer)
        async with app.run_test() as pilot:
            await wait_until(pilot, ready(app))
            proposal = app.proposal
            checker.bad = [proposal.candidates[1].points]
            await pilot.press("down", "a")
            await wait_until(pilot, lambda: len(setup.loop.history) == 1 and ready(app)())
            rec = steps(store, app)[0]
            assert rec.execution is None and not rec.safety[0].ok and rec.safety[0].reasons == (REASON,)
            assert app.proposal is proposal and setup.loop.robot.executed == []  # nothing moved
            assert app.selected == 1  # still on the refused one, its reason in the viewer's panel
            safety = cell(app, 1, "safety")
            assert REASON in safety.plain and safety.style == "grey50"
            assert cell(app, 0, "safety").style == ""
            assert viewer.state.safety_ok[1] is False and viewer.state.reason(1) == REASON
            np.testing.assert_array_equal(viewer.handles.candidate_colors[1], GREY)
            assert f"**unsafe**: {REASON}" in viewer.panel.selected.content and REASON in viewer.panel.safety.content

            await pilot.press("a")  # the refused one again: refused before any check
            assert any(m.startswith("refused: approve: candidate 1 failed the safety check") for m in app.messages)
            assert len(steps(store, app)) == 1
            await pilot.press("up", "a")
            await wait_until(pilot, lambda: len(setup.loop.history) == 2 and ready(app)())
            assert steps(store, app)[1].execution.ok and app.proposal is not proposal
            assert viewer.state.safety_ok is None  # a new state, unchecked
    finally:
        viewer.close()


@pytest.mark.asyncio
async def test_check_all_greys_the_failures_before_deciding(setup, store):
    checker = Refusing(setup.loop.checker)
    setup.loop.checker = checker
    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        checker.bad = [app.proposal.candidates[2].points]
        await pilot.press("h")
        await wait_until(pilot, lambda: app.busy is None and len(app.safety) == 4)
        assert not app.safety[2].ok and app.safety[2].reasons == (REASON,)
        assert cell(app, 2, "safety").style == "grey50"
        ok = [i for i in range(4) if app.safety[i].ok]
        assert all(cell(app, i, "safety").plain == "ok" for i in ok)
        app.sort_by("safety")
        assert row_order(app)[-1] == 2
        assert steps(store, app) == []  # a check is not a decision


@pytest.mark.asyncio
async def test_the_step_keeps_every_verdict_of_check_all(setup, store):
    """Issue 17: after h showed 3 passed and 1 failed, the stored step held only the executed one's verdict."""
    checker = Refusing(setup.loop.checker)
    setup.loop.checker = checker
    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        checker.bad = [app.proposal.candidates[2].points]
        await pilot.press("h")
        await wait_until(pilot, lambda: app.busy is None and len(app.safety) == 4)
        await pilot.press("down", "a")  # candidate 1, which passed
        await wait_until(pilot, lambda: len(setup.loop.history) == 1 and ready(app)())
        rec = steps(store, app)[0]
        await pilot.press("a")  # the next state was not checked with h: only the decision's check is kept
        await wait_until(pilot, lambda: len(setup.loop.history) == 2 and ready(app)())
        second = steps(store, app)[1]
    surveyed = [s for s in rec.safety if s.source == "check_all"]
    assert [(s.candidate, s.ok) for s in surveyed] == [(0, True), (1, True), (2, False), (3, True)]
    assert surveyed[2].reasons == (REASON,)
    assert rec.safety[-1].source == "decision" and rec.safety[-1].candidate == 1 and rec.safety[-1].ok
    assert rec.execution.ok and [s.source for s in second.safety] == ["decision"]


@pytest.mark.asyncio
async def test_review_browses_past_steps_read_only(setup, store):
    from console.viewer import Viewer

    viewer = Viewer(port=0)
    try:
        app = ConsoleApp(setup.loop, viewer=viewer)
        async with app.run_test() as pilot:
            await wait_until(pilot, ready(app))
            await pilot.press("a")
            await wait_until(pilot, lambda: len(setup.loop.history) == 1 and ready(app)())
            await pilot.press("s")
            await wait_until(pilot, lambda: len(setup.loop.history) == 2 and ready(app)())
            recorded = steps(store, app)
            await pilot.press("v")
            review = app.screen
            assert isinstance(review, ReviewScreen)
            sessions = review.query_one("#review-sessions")
            assert sessions.row_count == 1 and review.session_id == app.loop.session_id
            assert review.query_one("#review-steps").row_count == 2
            assert review.query_one("#review-cands").row_count == 4
            assert viewer.state.mode == "review" and viewer.state.n == 4
            assert viewer.state.selected == recorded[0].decision.candidate
            assert len(viewer.state.cloud) == next(store.steps(app.loop.session_id)).n_points
            await pilot.press("a", "s", "d")  # decision keys do nothing here
            assert len(steps(store, app)) == 2 and len(setup.loop.robot.executed) == 1
            await pilot.press("tab", "down")  # the steps table: step 1 (skipped)
            assert "skipped" in str(review.query_one("#review-detail").render())
            await pilot.press("tab", "down")
            assert review.selected_candidate == 1 and viewer.state.selected == 1
            await pilot.press("v")
            assert app.screen is not review and app._review is None
            assert viewer.state.mode == "guided" and viewer.state.n == 4
    finally:
        viewer.close()
