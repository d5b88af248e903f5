"""The Textual console driven with Pilot on the simulated cell and the fake robot."""

import time

import numpy as np
import pytest

from console.runtime.wiring import build_cell_loop
from console.tui.app import ConsoleApp
from hardware.primitives import Action
from hardware.sim.registry import make_expert
from tests.waiting import deadline


class ExpertProposer:
    """Proposes the simulated cell's expert actions: safe, fast candidates for the UI tests (the raw
    expert: the vetted one simulates about 20 primitives a state, seconds on a loaded machine)."""

    def __init__(self, sim, n: int = 4):
        self.sim, self.n = sim, n

    def propose(self, cloud, n=8, seed=None):
        ann = make_expert(self.sim.task.name, vetted=False).annotate(self.sim, k=self.n - 1,
                                                                    rng=np.random.default_rng(seed))
        return [ann.a0, *ann.auxiliary][: self.n]


async def wait_until(pilot, cond, timeout: float | None = None):
    """Let the app run until ``cond()`` holds; the deadline (default 120 s, scaled) only catches a hang."""
    end = time.monotonic() + (deadline(120) if timeout is None else timeout)
    while not cond():
        if time.monotonic() > end:
            raise AssertionError("timed out waiting for the app; last messages: " + repr(getattr(pilot.app, "messages", [])[-5:]))
        await pilot.pause(0.02)


def ready(app):
    return lambda: app.busy is None and app.proposal is not None


def steps(store, app):
    return [s.record for s in store.steps(app.loop.session_id)]


@pytest.mark.asyncio
async def test_approve_records_an_executed_step(setup, store):
    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        assert app.query_one("#candidates").row_count == 4
        await pilot.press("k", "down")  # candidate 0 marked auxiliary
        assert app.selected == 1
        await pilot.press("a")
        await wait_until(pilot, lambda: len(setup.loop.history) == 1 and ready(app)())
        rec = steps(store, app)
        assert len(rec) == 1 and rec[0].decision.kind.value == "approved" and rec[0].decision.candidate == 1
        assert rec[0].execution is not None and rec[0].execution.ok and rec[0].metrics_after is not None
        assert np.allclose(rec[0].stage1.a0.points, app.loop.history[0].action.points)
        assert len(rec[0].stage1.auxiliary) == 1
        assert "step 1/" in str(app.query_one("#status").render())


@pytest.mark.asyncio
async def test_skip_and_done_are_recorded(setup, store):
    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        await pilot.press("s")
        await wait_until(pilot, lambda: len(setup.loop.history) == 1 and ready(app)())
        await pilot.press("d")
        await wait_until(pilot, lambda: len(steps(store, app)) == 2 and ready(app)())
        kinds = [r.decision.kind.value for r in steps(store, app)]
        assert kinds == ["skipped", "done"]
        assert all(r.execution is None for r in steps(store, app))
        assert setup.loop.robot.executed == []
        assert [t.outcome for t in store.trials(app.loop.session_id)][0] == "done"


@pytest.mark.asyncio
async def test_override_off_the_table_is_refused_and_changes_nothing(setup, store):
    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        off = Action(setup.loop.task.primitive, [[0.0, 0.0, 0.01], [0.7, 0.0, 0.01]], setup.loop.task.params)
        app.override(off)
        await pilot.pause()
        assert any(m.startswith("refused: override") for m in app.messages)
        assert app.busy is None and app.proposal is not None
        assert steps(store, app) == [] and setup.loop.robot.executed == []
        good = app.proposal.candidates[0]
        app.override(good)
        await wait_until(pilot, lambda: len(setup.loop.history) == 1 and ready(app)())
        rec = steps(store, app)[0]
        assert rec.decision.kind.value == "overridden" and rec.execution.ok


@pytest.mark.asyncio
async def test_ranking_keys_are_stored_and_a_repeat_is_refused(setup, store):
    app = ConsoleApp(setup.loop, mode="ranking")
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        await pilot.press("down", "down", "r")  # 2
        await pilot.press("up", "r")  # 1
        await pilot.press("r")  # 1 again: refused
        assert app.ranking == (2, 1) and any("already ranked" in m for m in app.messages)
        await pilot.press("down", "down", "r", "backspace")  # 3, undone
        assert app.ranking == (2, 1)
        await pilot.press("up", "up", "up", "r")  # 0
        await pilot.press("u", "y")  # finishing a ranking executes: it asks first
        await wait_until(pilot, lambda: len(setup.loop.history) == 1 and ready(app)())
        rec = steps(store, app)[0]
        assert rec.ranking.ranking == (2, 1, 0) and rec.ranking.unrankable == (3,)
        assert rec.decision.kind.value == "selected" and rec.decision.candidate == 2


@pytest.mark.asyncio
async def test_emergency_stop_during_execution_is_recorded_and_the_app_stays_up(setup, store):
    robot = setup.loop.robot
    robot.time_scale = 10.0  # the plan would take minutes: only the stop can end it within the test
    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        await pilot.press("a")
        await wait_until(pilot, lambda: len(robot.executed) == 1 and app.busy == "executing")
        await pilot.press("space")
        await wait_until(pilot, lambda: len(setup.loop.history) == 1 and app.busy is None)
        out = setup.loop.history[0]
        assert out.stopped  # interrupted, not run to its end
        rec = steps(store, app)[0]
        assert rec.execution is not None and not rec.execution.ok
        assert app.is_running and any("EMERGENCY STOP" in m for m in app.messages)
        robot.time_scale = 0.0
        await pilot.press("n")
        await wait_until(pilot, ready(app))
        assert app.is_running


@pytest.mark.asyncio
async def test_autonomous_mode_runs_ras_on_a_tiny_policy(store):
    from hardware.tasks import get_task
    from policy import DiffusionPolicy
    from policy.config import ModelConfig

    class ByX:
        identity = "test:x"

        def score(self, cloud, candidates):
            return -np.asarray(candidates)[:, 0, 0]

    st = build_cell_loop("rope", store, "autonomous", seed=2,
                        proposer=DiffusionPolicy(get_task("rope"), ModelConfig.tiny(n_points=256), seed=0),
                        scorer=ByX(), n_candidates=4)
    try:
        app = ConsoleApp(st.loop, mode="autonomous")
        async with app.run_test() as pilot:
            await wait_until(pilot, ready(app))
            assert st.loop.history == []  # nothing runs before the operator confirms
            await pilot.press("g", "y")  # the first start asks
            await wait_until(pilot, lambda: len(st.loop.history) >= 1)
            await pilot.press("space")
            await wait_until(pilot, lambda: app.busy is None)
            assert not app.auto_running
            rec = steps(store, app)[0]
            assert rec.rewards is not None and len(rec.rewards) == 4
    finally:
        st.close()


def test_bad_mode_is_refused(setup):
    with pytest.raises(ValueError, match="unknown mode"):
        ConsoleApp(setup.loop, mode="nope")



@pytest.mark.asyncio
async def test_selection_is_shared_with_the_viewer(setup):
    import asyncio

    from console.viewer import Viewer

    viewer = Viewer(port=0)
    try:
        app = ConsoleApp(setup.loop, viewer=viewer)
        async with app.run_test() as pilot:
            await wait_until(pilot, ready(app))
            assert viewer.state.n == 4
            await pilot.press("down", "down")
            assert viewer.state.selected == 2
            await asyncio.to_thread(viewer.click_candidate, 3)  # viser's thread in real use
            await wait_until(pilot, lambda: app.selected == 3)
            assert viewer.state.selected == 3
    finally:
        viewer.close()


def test_run_without_headless_needs_a_terminal(tmp_path, capsys):
    from console.cli import main

    assert main(["run", "--task", "rope", "--mode", "guided", "--sessions", str(tmp_path / "s")]) == 2
    assert "--headless" in capsys.readouterr().err


def test_run_without_headless_starts_the_viewer_and_the_app(tmp_path, monkeypatch):
    import io
    import sys

    from console.cli import main

    class TTY(io.StringIO):
        def isatty(self):
            return True

    started = []
    monkeypatch.setattr(ConsoleApp, "run", lambda self: started.append((self.mode, self.viewer.url)))
    out = TTY()
    monkeypatch.setattr(sys, "stdin", TTY())
    monkeypatch.setattr(sys, "stdout", out)
    assert main(["run", "--task", "rope", "--mode", "guided", "--sessions", str(tmp_path / "s")]) == 0
    assert len(started) == 1 and started[0][0] == "guided"
    assert started[0][1].startswith("http://127.0.0.1:") and started[0][1] in out.getvalue()


@pytest.mark.asyncio
async def test_an_ended_trial_is_followed_by_a_reset_and_a_new_trial(setup, store):
    """Issue 17: after ``d`` the next step ran on the same, already handled object, counted as "step 1"
    and then recorded as step 0 of a trial the header called "trial -"."""
    from hardware.sim.registry import make_cell

    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        assert setup.loop.trial == 0 and "trial 0" in str(app.status_bar.render())
        await pilot.press("a")
        await wait_until(pilot, lambda: len(steps(store, app)) == 1 and ready(app)())
        handled = setup.sim.obj.state_arrays()
        await pilot.press("d")
        await wait_until(pilot, lambda: len(steps(store, app)) == 2 and setup.loop.trial == 1 and ready(app)())
        status = str(app.status_bar.render())
        assert "trial 1" in status and f"step 0/{setup.loop.task.max_steps}" in status
        assert setup.loop.step_index == 0 and app.messages[-1].startswith("step 0:")
        fresh = setup.sim.obj.state_arrays()
        assert any(not np.array_equal(handled[k], fresh[k]) for k in handled)  # not the handled rope
        await pilot.press("s")
        await wait_until(pilot, lambda: len(steps(store, app)) == 3 and ready(app)())
    trials = store.trials(app.loop.session_id)
    assert [(t.index, t.seed, t.outcome) for t in trials] == [(0, 1, "done"), (1, 2, None)]
    assert trials[1].initial_metrics == make_cell("rope", seed=2).metrics()  # seed 2's initial state
    assert [(r.trial, r.index) for r in steps(store, app)] == [(0, 0), (0, 1), (1, 0)]


@pytest.mark.asyncio
async def test_a_moved_viewer_port_is_said_and_the_url_stays_in_the_app(setup):
    """Issue 17: with the port taken the viewer moved on without a word, and its URL showed only
    before the app took the screen."""
    import socket

    from console.viewer import Viewer

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        viewer = Viewer(port=port)
    try:
        assert viewer.get_port() != port
        assert viewer.port_note == f"port {port} was taken: the viewer is on port {viewer.get_port()}"
        app = ConsoleApp(setup.loop, viewer=viewer, auto_first_step=False)
        async with app.run_test():
            status = str(app.status_bar.render())
            assert f"viewer {viewer.url} (port {port} was taken)" in status
            assert app.sub_title == f"viewer {viewer.url}"
            assert f"viewer: {viewer.url} (NOTE {viewer.port_note})" in app.messages
    finally:
        viewer.close()
    with Viewer(port=0) as anywhere:
        assert anywhere.port_note == ""


def test_run_says_when_the_viewer_port_moved(tmp_path, monkeypatch):
    import io
    import socket
    import sys

    from console.cli import main

    class TTY(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setattr(ConsoleApp, "run", lambda self: None)
    out = TTY()
    monkeypatch.setattr(sys, "stdin", TTY())
    monkeypatch.setattr(sys, "stdout", out)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["run", "--task", "rope", "--mode", "guided", "--sessions", str(tmp_path / "s"),
                     "--port", str(port)]) == 0
    assert f"viewer: NOTE port {port} was taken: the viewer is on port " in out.getvalue()


@pytest.mark.asyncio
async def test_a_row_highlight_after_the_app_closed_is_ignored(setup):
    """CI saw a row highlight dispatched while the app was closing, with no screen left: the footer
    refresh must then do nothing, not raise ScreenStackError out of the app."""
    from textual.widgets import DataTable

    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        table = app.table
    assert not app.screen_stack  # closed: every screen popped
    row_key = next(iter(table.rows))
    app.on_data_table_row_highlighted(DataTable.RowHighlighted(table, 0, row_key))
