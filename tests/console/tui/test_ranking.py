"""Ranking mode in the Textual console: a0 annotation, "a0 is better", the viewer's ranking clicks,
and the preference pairs the store then yields."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from console.runtime.wiring import build_cell_loop
from console.tui.app import ConsoleApp
from console.tui.screens import ConfirmScreen
from hardware.primitives import Action
from hardware.sim.registry import make_expert
from policy.pairs import A0, preference_pairs
from sessions import Selection, build_preference_dataset
from tests.console.tui.test_app import ExpertProposer, ready, steps, wait_until


@pytest.fixture
def ranking(store):
    """A ranking session of the rope task; the expert's actions stand in for the SL policy."""
    st = build_cell_loop("rope", store, "ranking", seed=1)
    st.loop.proposer = ExpertProposer(st.sim)
    yield st
    st.close()


def expert_a0(setup) -> Action:
    return make_expert("rope").annotate(setup.sim, k=0, rng=np.random.default_rng(99)).a0


def pair_set(pairs) -> set[tuple[int, int]]:
    return {(p.winner, p.loser) for p in pairs}


@pytest.mark.asyncio
async def test_ranking_with_a0_better_stores_exactly_the_pairs_of_the_judgement(ranking, store):
    app = ConsoleApp(ranking.loop, mode="ranking")
    a0 = expert_a0(ranking)
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        await pilot.press("down", "down", "r", "up", "r", "up", "r")  # 2, 1, 0; 3 is left over
        assert app.ranking == (2, 1, 0)
        app.annotate_a0(a0)
        await pilot.press("b")
        assert app.a0 is a0 and app.a0_better
        assert "a0 set (better than all)" in str(app.status_bar.render())
        await pilot.press("u", "y")
        await wait_until(pilot, lambda: len(ranking.loop.history) == 1 and ready(app)())
        assert app.a0 is None and not app.a0_better  # the next state starts unjudged

    rec = steps(store, app)[0]
    assert rec.ranking.ranking == (2, 1, 0) and rec.ranking.unrankable == (3,) and rec.ranking.a0_better
    np.testing.assert_array_equal(rec.ranking.a0.points, a0.points)
    # a0 beats every candidate, so a0 is what ran.
    assert rec.decision.kind.value == "overridden" and rec.execution.ok
    np.testing.assert_allclose(ranking.loop.history[0].action.points, a0.points)

    data = build_preference_dataset(store, Selection(task="rope", sessions=(app.loop.session_id,)))
    assert len(data.states) == 1
    state = data.states[0]
    np.testing.assert_array_equal(state.candidates, np.stack([a.points for a in rec.candidates]))
    pairs = preference_pairs(state.annotation, len(state.candidates))
    ranked = {(2, 1), (2, 0), (1, 0)}
    over_unrankable = {(2, 3), (1, 3), (0, 3)}
    a0_pairs = {(A0, c) for c in range(4)}
    assert len(pairs) == len(pair_set(pairs))
    assert pair_set(pairs) == ranked | over_unrankable | a0_pairs


@pytest.mark.asyncio
async def test_without_a0_better_no_a0_pairs_are_made_and_the_best_ranked_runs(ranking, store):
    app = ConsoleApp(ranking.loop, mode="ranking")
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        app.annotate_a0(expert_a0(ranking))
        await pilot.press("down", "r", "down", "r", "u", "y")  # 1, 2; 0 and 3 unrankable
        await wait_until(pilot, lambda: len(ranking.loop.history) == 1 and ready(app)())
    rec = steps(store, app)[0]
    assert rec.ranking.a0 is not None and not rec.ranking.a0_better
    assert rec.decision.kind.value == "selected" and rec.decision.candidate == 1
    state = build_preference_dataset(store, Selection(task="rope")).states[0]
    assert pair_set(preference_pairs(state.annotation, 4)) == {(1, 2), (1, 0), (1, 3), (2, 0), (2, 3)}


@pytest.mark.asyncio
async def test_a0_is_picked_in_the_viewer_and_drawn_there(ranking, store):
    from console.viewer import Viewer, nearest_point_to_ray

    viewer = Viewer(port=0)
    try:
        app = ConsoleApp(ranking.loop, viewer=viewer, mode="ranking")
        async with app.run_test() as pilot:
            await wait_until(pilot, ready(app))
            assert viewer.state.ranking_active and viewer.state.mode == "ranking"
            await pilot.press("z")
            assert viewer.state.picking == "a0"
            pts = app.observed.cloud.points
            rays = [(p + np.array([0, 0, 0.5]), (0.0, 0.0, -1.0))  # straight down, as a click from above
                    for p in (pts[np.argmin(pts[:, 0])], pts[np.argmax(pts[:, 0])])]
            # The pick: the visible surface point under the click; the place: the table top under it.
            top = [pts[nearest_point_to_ray(pts, *rays[0])], rays[1][0] * np.array([1.0, 1.0, 0.0])]
            for ray in rays:
                await asyncio.to_thread(viewer.click_ray, *ray)
            await asyncio.to_thread(viewer.confirm_pick)
            await wait_until(pilot, lambda: app.a0 is not None)
            np.testing.assert_allclose(app.a0.points, np.stack(top), atol=1e-6)
            np.testing.assert_allclose(viewer.state.a0, np.stack(top), atol=1e-6)
            assert viewer.handles.a0_line is not None and viewer.handles.a0_label.text == "a0"
            await pilot.press("b")
            assert viewer.state.a0_better and viewer.handles.a0_label.text == "a0 (better than all)"
            assert "judged better than every candidate" in viewer.panel.ranking.content
            await pilot.press("u", "y")
            await wait_until(pilot, lambda: len(ranking.loop.history) == 1 and ready(app)())
            assert viewer.state.a0 is None and viewer.handles.a0_line is None  # a new state
        rec = steps(store, app)[0]
        np.testing.assert_allclose(rec.ranking.a0.points, np.stack(top), atol=1e-6)
        assert rec.ranking.unrankable == (0, 1, 2, 3) and rec.ranking.a0_better
    finally:
        viewer.close()


@pytest.mark.asyncio
async def test_ranking_clicks_in_the_viewer_rank_in_the_app(ranking, store):
    from console.viewer import Viewer

    viewer = Viewer(port=0)
    try:
        app = ConsoleApp(ranking.loop, viewer=viewer, mode="ranking")
        async with app.run_test() as pilot:
            await wait_until(pilot, ready(app))
            await asyncio.to_thread(viewer.click_candidate, 3)  # viser's thread in real use
            await wait_until(pilot, lambda: app.ranking == (3,))
            await pilot.press("r")  # the key ranks the selected one (0) after it
            assert app.ranking == (3, 0) and viewer.state.ranking == (3, 0)
            await asyncio.to_thread(viewer.click_candidate, 3)  # a repeat: the viewer refuses it
            await pilot.pause(0.1)
            assert app.ranking == (3, 0) and "already ranked" in viewer.state.message
            await asyncio.to_thread(viewer.rest_unrankable)  # the panel button finishes like u: it asks
            await wait_until(pilot, lambda: isinstance(app.screen, ConfirmScreen))
            await pilot.press("y")
            await wait_until(pilot, lambda: len(ranking.loop.history) == 1)
        rec = steps(store, app)[0]
        assert rec.ranking.ranking == (3, 0) and rec.ranking.unrankable == (1, 2)
        assert rec.decision.candidate == 3
    finally:
        viewer.close()


@pytest.mark.asyncio
async def test_bad_ranking_input_is_refused_and_changes_nothing(ranking, store):
    app = ConsoleApp(ranking.loop, mode="ranking")
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        task = ranking.loop.task
        off = Action(task.primitive, [[0.0, 0.0, 0.01], [0.9, 0.0, 0.01]], task.params)
        app.annotate_a0(off)
        assert app.a0 is None and any(m.startswith("refused: a0: action point") for m in app.messages)
        await pilot.press("b")
        assert not app.a0_better and "refused: a0 better: annotate a0 first (z)" in app.messages
        await pilot.press("z")  # no viewer to pick in
        assert "refused: a0: no viewer attached to pick points in" in app.messages
        app.rank(7)
        assert "refused: rank: there is no candidate 7: candidates are 0..3" in app.messages
        await pilot.press("r", "r")
        assert app.ranking == (0,) and "refused: rank: candidate 0 is already ranked #1" in app.messages
        await pilot.press("x", "x")
        assert app.ranking == () and "refused: undo: nothing ranked" in app.messages
        await pilot.press("k")
        assert "refused: auxiliary: only in guided mode" in app.messages
        assert app.busy is None and steps(store, app) == [] and ranking.loop.robot.executed == []


@pytest.mark.asyncio
async def test_a0_is_a_ranking_mode_annotation(ranking, store):
    app = ConsoleApp(ranking.loop, mode="guided")
    async with app.run_test() as pilot:
        await wait_until(pilot, ready(app))
        app.annotate_a0(expert_a0(ranking))
        await pilot.press("b", "r", "u")
        assert app.a0 is None
        assert [m for m in app.messages if m.startswith("refused")] == [
            "refused: a0: annotated in ranking mode (in guided mode the executed action is a0)",
            "refused: a0 better: only in ranking mode",
            "refused: rank: only in ranking mode",
            "refused: rest unrankable: only in ranking mode",
        ]
        assert steps(store, app) == []
