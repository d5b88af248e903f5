"""Keys that follow the state (issue 17): the footer, the key list, escape that only cancels, the
E-STOP on every screen, questions before what moves the robot or writes over data, the status line."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from textual.command import CommandPalette

from console.runtime.loop import Choice
from console.runtime.wiring import build_cell_loop
from console.tui.app import ConsoleApp
from console.tui.keys import KEYS, availability
from console.tui.screens import ConfirmScreen, KeysScreen, ReviewScreen
from sessions import Decision
from tests.console.tui.test_app import ExpertProposer, ready, steps, wait_until


class ByX:
    """Rewards by the first point's x: distinct, known rewards (RAS needs some)."""

    identity = "test:x"

    def score(self, cloud, candidates):
        return -np.asarray(candidates)[:, 0, 0]


@pytest.fixture
def setup(store):
    st = build_cell_loop("rope", store, "guided", seed=1, scorer=ByX())
    st.loop.proposer = ExpertProposer(st.sim)
    yield st
    st.close()


def footer(app) -> dict[str, bool]:
    """The footer's keys now: action → enabled (False: shown greyed)."""
    return {b.binding.action: b.enabled for b in app.screen.active_bindings.values() if b.binding.show}


def events(store, app, kind: str):
    return [e for e in store.events(app.loop.session_id) if e.kind == kind]


def footer_labels(app) -> list[str]:
    """The footer's key labels as drawn now."""
    return [k.description for k in app.screen.query("FooterKey")]


def status(app) -> str:
    return str(app.status_bar.render())


@pytest.mark.asyncio
async def test_the_footer_shows_what_applies_now_and_the_key_list_shows_every_key(setup, store):
    app = ConsoleApp(setup.loop)
    async with app.run_test(size=(200, 50)) as pilot:
        await wait_until(pilot, ready(app))
        guided = footer(app)
        assert {"estop", "approve", "skip", "done", "toggle_aux", "check_all", "new_step", "keys", "quit"} <= set(guided)
        assert not {"rank", "unrankable", "undo_rank", "ras_start", "clear_estop", "cancel", "next_trial"} & set(guided)
        assert all(guided.values())
        # the footer recomposes on a later frame (several under load): wait for it, never one pause
        await wait_until(pilot, lambda: "approve" in footer_labels(app))
        labels = footer_labels(app)
        assert labels[0] == "E-STOP" and "approve" in labels and "rank" not in labels

        await pilot.press("question_mark")  # the full list, one key away
        assert isinstance(app.screen, KeysScreen)
        rows = {(key, does.split(":")[0]): now for key, does, now in app.screen.rows}
        assert len(rows) >= len(KEYS)
        assert rows[("r", "rank")] == "not now: rank: only in ranking mode"
        assert rows[("a", "approve")] == "yes" and rows[("space / ctrl+e", "E-STOP")] == "yes, on every screen"
        await pilot.press("escape")
        assert not isinstance(app.screen, KeysScreen)

        await pilot.press("m")  # guided → ranking: other keys
        ranking = footer(app)
        assert {"rank", "unrankable", "estop"} <= set(ranking) and "toggle_aux" not in ranking
        assert "undo_rank" not in ranking and "toggle_a0_better" not in ranking  # nothing ranked, no a0
        await pilot.press("r")
        ranking = footer(app)
        assert ranking["undo_rank"] and ranking["rank"] is False  # this candidate is ranked: greyed
        await wait_until(pilot, lambda: "undo" in footer_labels(app))  # undo appears once something is ranked
        assert sum(k.region.width for k in app.screen.query("FooterKey")) <= 120  # nothing cut off
        await pilot.press("r")  # a greyed key says why instead of doing nothing
        assert app.messages[-1] == "refused: rank: candidate 0 is already ranked #1"
        await pilot.press("down")
        assert footer(app)["rank"]  # the next candidate can be ranked

        setup.loop.robot.time_scale = 10.0  # long enough to look at the footer while it moves
        await pilot.press("u", "y")
        await wait_until(pilot, lambda: app.busy == "executing" and setup.loop.robot.executed)
        assert set(footer(app)) == {"estop", "keys", "quit"} and footer(app)["quit"] is False
        await pilot.press("space")
        await wait_until(pilot, lambda: app.busy is None and len(steps(store, app)) == 1)
        stopped = footer(app)
        assert stopped["clear_estop"] and stopped["next_trial"] and "new_step" not in stopped


@pytest.mark.asyncio
async def test_escape_closes_a_dialog_and_never_stops(setup, store):
    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        await pilot.press("escape")  # nothing to cancel: a hint, no stop
        assert "the emergency stop is space or ctrl+e" in app.messages[-1]
        for key in ("question_mark", "t"):
            await pilot.press(key)
            assert isinstance(app.screen, (KeysScreen, ConfirmScreen))
            await pilot.press("escape")
            assert app.screen is app.screen_stack[0]
        await pilot.press("v")
        assert isinstance(app.screen, ReviewScreen)
        await pilot.press("escape")
        assert app.screen is app.screen_stack[0] and app._review is None
        await pilot.press("ctrl+p")  # the command palette: escape closes it, space types in its search
        assert isinstance(app.screen, CommandPalette)
        await pilot.press("space")
        await pilot.press("escape")
        await wait_until(pilot, lambda: not isinstance(app.screen, CommandPalette))
        assert setup.loop.halted is None and events(store, app, "emergency_stop") == []
        assert "E-STOP clear" in status(app) and store.targets("rope") == []


@pytest.mark.asyncio
async def test_the_estop_key_stops_from_the_main_screen_is_recorded_and_blocks_execution_until_cleared(setup, store):
    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        await pilot.press("space")
        (ev,) = events(store, app, "emergency_stop")
        assert ev.payload["cause"] == "operator" and ev.trial == app.loop.trial
        assert setup.loop.halted is not None and "E-STOP ENGAGED" in status(app)
        assert app.status_bar.has_class("estop")
        assert "approve" not in footer(app) and footer(app)["clear_estop"]
        await pilot.press("a")  # blocked, with the reason
        assert app.messages[-1] == "refused: approve: the E-STOP is engaged; clear it first (e)"
        app._decide(Choice(Decision.approved(0), app.proposal.candidates[0]))  # any other path is blocked too
        assert app.busy is None and setup.loop.robot.executed == [] and steps(store, app) == []

        await pilot.press("e")  # clearing asks; escape keeps it engaged
        assert isinstance(app.screen, ConfirmScreen) and "operator pressed E-STOP" in app.screen.question
        await pilot.press("escape")
        assert setup.loop.halted is not None
        await pilot.press("e", "y")
        assert setup.loop.halted is None and "E-STOP clear" in status(app)
        (cleared,) = events(store, app, "emergency_stop_cleared")
        assert cleared.payload["reason"].startswith("operator pressed E-STOP")
        await pilot.press("a")
        await wait_until(pilot, lambda: len(steps(store, app)) == 1 and ready(app)())
        assert steps(store, app)[0].execution.ok


@pytest.mark.asyncio
async def test_the_estop_key_works_inside_every_modal(setup, store):
    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        for open_key, screen, stop_key in (("t", ConfirmScreen, "space"), ("question_mark", KeysScreen, "space"),
                                           ("v", ReviewScreen, "ctrl+e")):
            await pilot.press(open_key)
            assert isinstance(app.screen, screen)
            before = len(events(store, app, "emergency_stop"))
            await pilot.press(stop_key)
            assert len(events(store, app, "emergency_stop")) == before + 1
            assert isinstance(app.screen, screen)  # the stop leaves the screen as it is
            await pilot.press("escape")
        assert store.targets("rope") == []  # the question was cancelled, not answered
        await pilot.press("ctrl+p")  # in the palette's search field ctrl+e still stops
        assert isinstance(app.screen, CommandPalette)
        await pilot.press("ctrl+e")
        assert len(events(store, app, "emergency_stop")) == 4 and setup.loop.halted is not None


@pytest.mark.asyncio
async def test_a_stop_while_the_step_is_being_checked_means_nothing_runs(setup, store):
    """The E-STOP pressed between the decision and the motion (the safety check) must not be lost."""
    entered, release = threading.Event(), threading.Event()
    inner = setup.loop.checker.check

    def slow_check(action, start=None):
        entered.set()
        release.wait(60)
        return inner(action, start=start)

    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        setup.loop.checker.check = slow_check
        await pilot.press("a")
        await wait_until(pilot, entered.is_set)
        await pilot.press("space")
        release.set()
        await wait_until(pilot, lambda: len(steps(store, app)) == 1 and app.busy is None)
        rec = steps(store, app)[0]
        assert rec.execution is not None and not rec.execution.ok
        assert "not executed" in setup.loop.history[0].execution.message
        assert setup.loop.robot.executed == []
        assert [t.outcome.value for t in store.trials(app.loop.session_id)][0] == "stopped"


@pytest.mark.asyncio
async def test_u_and_t_say_what_they_will_do_and_do_nothing_on_cancel(setup, store):
    app = ConsoleApp(setup.loop, mode="ranking")
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        await pilot.press("down", "down", "r", "up", "r")  # 2, 1
        await pilot.press("u")
        q = app.screen
        assert isinstance(q, ConfirmScreen)
        assert "Record the ranking (best first): 2, 1; unrankable: 0, 3" in q.question
        assert "executes candidate 2" in q.question and "refuses it, candidate 1." in q.question
        await pilot.press("escape")
        await pilot.press("u", "n")  # n cancels too
        assert app.ranking == (2, 1) and steps(store, app) == [] and setup.loop.robot.executed == []

        await pilot.press("t")
        assert isinstance(app.screen, ConfirmScreen) and "There is no target yet" in app.screen.question
        await pilot.press("escape")
        assert store.targets("rope") == []
        await pilot.press("t", "y")
        first = store.latest_target("rope", "rope", load=False)
        await pilot.press("t")
        assert f"It replaces target #{first.id}" in app.screen.question
        await pilot.press("escape")
        assert [t.id for t in store.targets("rope")] == [first.id]
        assert [e.kind for e in store.events(app.loop.session_id)].count("target_captured") == 1


@pytest.mark.asyncio
async def test_ras_asks_once_then_g_pauses_and_resumes_without_asking(store):
    st = build_cell_loop("rope", store, "autonomous", seed=1, scorer=ByX())
    st.loop.proposer = ExpertProposer(st.sim)
    try:
        app = ConsoleApp(st.loop, mode="autonomous")
        async with app.run_test() as pilot:
            await wait_until(pilot, ready(app))
            assert footer(app).keys() >= {"ras_start"} and "mode autonomous, RAS not started (g)" in status(app)
            await pilot.press("g")
            assert isinstance(app.screen, ConfirmScreen) and "best-rewarded safe candidate" in app.screen.question
            await pilot.press("escape")
            assert not app.auto_running and st.loop.history == []
            await pilot.press("g", "y")
            await wait_until(pilot, lambda: len(steps(store, app)) >= 1)
            await pilot.press("g")  # pause: no question
            assert not app.auto_running and app.screen is app.screen_stack[0]
            await wait_until(pilot, lambda: app.busy is None)
            assert "ras_resume" in footer(app) and "RAS paused (g)" in status(app)
            paused = len(steps(store, app))  # nothing runs while paused
            await pilot.press("g")  # resume: no question either, and RAS steps on
            assert app.screen is app.screen_stack[0] and app.ras_started
            # On a busy machine the resumed step may already have finished (and, say, ended the trial,
            # which empties the loop's per-trial history) before the key press returns, so wait for
            # the session's recorded steps, which only grow, rather than for a flag or the history.
            await wait_until(pilot, lambda: len(steps(store, app)) > paused)
            assert app.messages.count("autonomous RAS started") == 2 and not any(
                m.startswith("refused: resume") for m in app.messages)
            await pilot.press("space")
            await wait_until(pilot, lambda: app.busy is None)
            assert not app.auto_running and "ras_resume" not in footer(app)  # blocked until cleared
    finally:
        st.close()


@pytest.mark.asyncio
async def test_the_status_line_shows_mode_trial_step_estop_viewer_and_phase_timings(setup, store):
    from console.viewer import Viewer

    viewer = Viewer(port=0)
    try:
        app = ConsoleApp(setup.loop, viewer=viewer)
        async with app.run_test() as pilot:
            await wait_until(pilot, ready(app))
            line = app.status_line()
            assert line.startswith("mode guided") and "trial 0  step 0/20" in line and "E-STOP clear" in line
            assert f"viewer {viewer.url}" in line and "step 0: capture" in line and "propose" in line
            await pilot.press("a")
            await wait_until(pilot, lambda: len(steps(store, app)) == 1 and ready(app)())
            line = app.status_line()
            assert "trial 0  step 1/20" in line and "step 1: capture" in line
            assert "last step 0: check" in line and "execute" in line
            await wait_until(pilot, lambda: any(k == "Last step" for k, _ in viewer.state.notes))
            notes = dict(viewer.state.notes)  # the viewer's panel shows the same timings
            assert notes["Timings"].startswith("step 1: capture") and notes["Last step"].startswith("0: check")
            assert line in status(app)  # the main screen shows it first
            await pilot.press("v")  # and a screen that covers the main one shows it too
            shown = str(app.screen.query_one("#review-status").render())
            assert "mode guided" in shown and f"viewer {viewer.url}" in shown
            await pilot.press("ctrl+e")
            assert "E-STOP ENGAGED" in str(app.screen.query_one("#review-status").render())
            assert app.screen.query_one("#review-status").has_class("estop")
    finally:
        viewer.close()


@pytest.mark.asyncio
async def test_escape_cancels_a_pick_in_the_viewer(setup, store):
    from console.viewer import Viewer

    viewer = Viewer(port=0)
    try:
        app = ConsoleApp(setup.loop, viewer=viewer)
        async with app.run_test() as pilot:
            await wait_until(pilot, ready(app))
            await pilot.press("o")
            assert viewer.state.picking == "override" and footer(app)["cancel"]
            assert availability(app, "override").state is False  # one pick at a time
            await pilot.press("escape")
            assert viewer.state.picking is None and "cancel" not in footer(app)
            assert setup.loop.halted is None and setup.loop.robot.executed == []
    finally:
        viewer.close()
