"""The checked plan of the selected candidate: its forward kinematics and what the viewer draws."""

from __future__ import annotations

import numpy as np
import pytest

from console.viewer import PlanSketch, PlanSketcher, ViewerState
from console.viewer._plan import JOINT_STEP, densify
from console.viewer._viewer import PLAN_COLORS
from hardware.cell import load_cell
from hardware.primitives import Action
from hardware.tasks import ROPE

PICK_OK = [[0.15, -0.05, 0.01], [0.25, 0.15, 0.01]]  # reachable by the right arm (tests/hardware/safety)


@pytest.fixture(scope="module")
def checked():
    """One checker and one sketcher for the module (each loads PyBullet once), and a safe verdict."""
    from hardware.safety import SafetyChecker

    cell = load_cell()
    checker = SafetyChecker(cell, task="rope")
    sketcher = PlanSketcher(cell)
    verdict = checker.check(Action(ROPE.primitive, np.array(PICK_OK), ROPE.params))
    assert verdict.ok, verdict.summary()
    try:
        yield checker, sketcher, verdict
    finally:
        sketcher.close()
        checker.close()


def test_densify_keeps_every_row_and_bounds_the_joint_step():
    rows = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.02]])
    d = densify(rows)
    assert np.abs(np.diff(d, axis=0)).max() <= JOINT_STEP + 1e-12
    assert all((np.abs(d - r).max(axis=1) < 1e-12).any() for r in rows)
    assert len(densify(rows, max_samples=10)) <= 10
    assert np.array_equal(densify(rows[:1]), rows[:1])


def test_the_sketch_follows_the_tool_from_home_through_the_pick_and_the_place(checked):
    checker, sketcher, verdict = checked
    sk = sketcher.sketch(verdict)
    assert sk.arms == verdict.arms == ("right",)
    path = sk.tool_paths[0]
    home_tcp = checker.world.tcp_pose(1, checker.world.home)[0]
    assert np.allclose(path[0], home_tcp, atol=1e-4) and np.allclose(path[-1], home_tcp, atol=1e-4)
    for p in PICK_OK:  # the grasp is 1 cm below the point, never below contact height
        assert np.linalg.norm(path - np.asarray(p), axis=1).min() < 0.02
    base = load_cell().arms[1].base_xyz
    chain = sk.start_links[0]
    assert np.allclose(chain[0], base, atol=1e-6) and np.allclose(chain[-1], home_tcp, atol=1e-4)
    assert sk.segments[0] == "approach" and sk.duration == pytest.approx(verdict.plan.duration)
    assert sketcher.world is not checker.world  # drawing never moves the checker's own world
    with pytest.raises(ValueError, match="no plan"):
        sketcher.sketch(None)


def test_the_selected_candidates_plan_is_drawn_per_arm_and_goes_with_the_selection(viewer, rope_state, checked):
    _, sketcher, verdict = checked
    sk = sketcher.sketch(verdict)
    plans = (None, sk) + (None,) * (rope_state.n - 2)
    viewer.update(rope_state.replace(plans=plans))
    h = viewer.handles
    assert h.plan_path is None and h.plan_arms is None  # nothing selected: no plan drawn
    viewer.set_selected(1)
    assert np.allclose(h.plan_path.points, sk.path_segments(0))
    assert (h.plan_path.colors == PLAN_COLORS[1]).all()  # the right arm's colour
    assert np.allclose(h.plan_arms.points, sk.link_segments(0))
    assert "**Plan**" in viewer.panel.selected.content and "approach" in viewer.panel.selected.content
    drawn = h.plan_path
    viewer.set_state(message="re-render")  # same plan: the handle is kept
    assert viewer.handles.plan_path is drawn
    viewer.set_selected(0)  # a candidate without a plan
    assert viewer.handles.plan_path is None and viewer.handles.plan_arms is None
    assert "**Plan**" not in viewer.panel.selected.content


def test_plans_are_checked_against_the_candidates(rope_state):
    with pytest.raises(ValueError, match="plans must have"):
        rope_state.replace(plans=(None,))
    with pytest.raises(ValueError, match="PlanSketch"):
        rope_state.replace(plans=("plan",) * rope_state.n)
    with pytest.raises(ValueError, match="one entry per arm"):
        PlanSketch(arms=("left",), tool_paths=(), start_links=(np.zeros((2, 3)),))
    assert ViewerState().selected_plan is None
