"""The trial lifecycle in the app (issue 17): reset, steps, an end with its outcome; re-record and
discard, asked once, recorded as such and never deleted; the phase in the status line."""

from __future__ import annotations

import pytest

from console.tui.app import ConsoleApp
from console.tui.screens import ConfirmScreen
from hardware.sim.registry import make_cell
from tests.console.tui.test_app import ready, steps, wait_until


def trials(store, app):
    return [(t.index, t.seed, t.outcome) for t in store.trials(app.loop.session_id)]


@pytest.mark.asyncio
async def test_rerecord_asks_once_keeps_the_trial_marked_and_records_the_same_initial_state_again(setup, store):
    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        assert "phase stepping" in app.status_line()
        await pilot.press("a")
        await wait_until(pilot, lambda: len(steps(store, app)) == 1 and ready(app)())
        await pilot.press("w")
        assert isinstance(app.screen, ConfirmScreen)
        q = app.screen.question
        assert "Trial 0 (seed 1, 1 recorded step) ends as 'rerecorded'" in q and "seed 1" in q.splitlines()[-1]
        await pilot.press("escape")  # cancel: nothing changes
        assert trials(store, app) == [(0, 1, None)] and app.loop.trial == 0
        await pilot.press("w", "y")
        await wait_until(pilot, lambda: app.loop.trial == 1 and ready(app)())
        assert "phase stepping" in app.status_line() and "trial 1  step 0" in app.status_line()
    assert trials(store, app) == [(0, 1, "rerecorded"), (1, 1, None)]  # the same seed again
    infos = store.trials(app.loop.session_id)
    assert infos[1].initial_metrics == make_cell("rope", seed=1).metrics()  # seed 1's initial state, re-drawn
    assert [(r.trial, r.index) for r in steps(store, app)] == [(0, 0)]  # kept, not deleted
    assert any(e.kind == "trial_ended" and e.payload == {"outcome": "rerecorded"}
               for e in store.events(app.loop.session_id))


@pytest.mark.asyncio
async def test_discard_marks_the_trial_and_the_next_one_takes_the_next_seed(setup, store):
    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        await pilot.press("j")
        assert isinstance(app.screen, ConfirmScreen) and "ends as 'discarded'" in app.screen.question
        await pilot.press("n")  # n answers no in a question
        assert trials(store, app) == [(0, 1, None)]
        await pilot.press("delete", "y")
        await wait_until(pilot, lambda: app.loop.trial == 1 and ready(app)())
    assert trials(store, app) == [(0, 1, "discarded"), (1, 2, None)]
    assert "trial 0 ended: discarded (kept in the store, left out of training data)" in app.messages


@pytest.mark.asyncio
async def test_a_real_cell_shows_the_reset_phase_until_the_operator_presses_n(setup, store):
    setup.loop.reset_cell = None  # a person resets the object
    app = ConsoleApp(setup.loop)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        await pilot.press("w", "y")
        await wait_until(pilot, lambda: "phase reset" in app.status_line())
        line = app.status_line()
        assert "phase reset (trial 0: rerecorded): reset the object to trial 0's initial state, then press n" in line
        assert app.messages[-1] == "reset the object back to trial 0's initial state, then press n to start the next trial"
        await pilot.press("j")  # nothing open to discard: it says why
        assert not isinstance(app.screen, ConfirmScreen)
        assert app.messages[-1] == "refused: discard: no trial is open (the last one ended; n starts the next)"
        await pilot.press("n")
        await wait_until(pilot, lambda: app.loop.trial == 1 and ready(app)())
        assert "phase stepping" in app.status_line()
        await pilot.press("d")
        await wait_until(pilot, lambda: app.loop.trial is None and app.busy is None)
        assert "phase reset (trial 1: done): reset the object, then press n" in app.status_line()
    assert trials(store, app) == [(0, 1, "rerecorded"), (1, 1, "done")]
