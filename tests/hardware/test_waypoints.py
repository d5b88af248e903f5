"""Primitive → waypoints: phases, heights, orientations, arm assignment."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.cell import load_cell
from hardware.primitives import Action, PrimitiveKind
from hardware.tasks import GRANULAR, ROPE, TSHIRT
from hardware.transforms import matrix_from_quat
from hardware.waypoints import Move, Phase, assign_arms, primitive_waypoints

CELL = load_cell()


def plan_for(task, points, assignment=None):
    a = task.make_action(np.array(points, dtype=float))
    return primitive_waypoints(a, CELL, assignment or assign_arms(a, CELL)[0])


def rot(pose):
    return matrix_from_quat(pose.quaternion)


def test_sweep_holds_the_board_perpendicular_to_the_motion_at_contact_height():
    wp = plan_for(GRANULAR, [[-0.2, -0.1, 0.0], [0.1, 0.2, 0.0]])
    assert wp.tool.kind == "board" and len(wp.arms) == 1
    assert [w.phase for w in wp.waypoints] == [Phase.APPROACH, Phase.CONTACT, Phase.MOTION, Phase.RETREAT]
    assert [w.move for w in wp.waypoints] == [Move.FREE, Move.LINEAR, Move.LINEAR, Move.LINEAR]
    arm = wp.arms[0]
    d = np.array([0.3, 0.3]) / np.hypot(0.3, 0.3)
    prm = GRANULAR.params
    for w in wp.waypoints:
        r = rot(w.poses[arm])
        assert np.allclose(r[:, 2], [0, 0, -1], atol=1e-9)  # pointing down
        assert abs(r[:2, 0] @ d) < 1e-9  # board width across the sweep
    z = [w.poses[arm].position[2] for w in wp.waypoints]
    assert z[1] == pytest.approx(prm.contact_height) and z[2] == pytest.approx(prm.contact_height)
    assert z[0] == pytest.approx(prm.contact_height + prm.approach_height) == z[3]


def test_pick_place_grasps_below_the_point_but_never_below_contact_height():
    wp = plan_for(ROPE, [[-0.1, 0.0, 0.04], [0.1, 0.1, 0.0]])
    arm = wp.arms[0]
    labels = [w.label for w in wp.waypoints]
    assert labels == ["approach", "grasp", "lift", "transfer", "place", "retreat"]
    by = {w.label: w for w in wp.waypoints}
    depth = CELL.tool_for(PrimitiveKind.PICK_PLACE).grasp_depth
    assert by["grasp"].poses[arm].position[2] == pytest.approx(0.04 - depth)
    assert by["place"].poses[arm].position[2] == pytest.approx(ROPE.params.contact_height)
    assert by["grasp"].gripper[arm] == "closed" and by["place"].gripper[arm] == "open"
    assert by["transfer"].move is Move.FREE and by["lift"].move is Move.LINEAR


def test_fling_uses_both_arms_left_point_to_left_arm_whatever_the_order():
    pts = [[0.25, 0.1, 0.0], [-0.2, 0.0, 0.0]]
    wp = plan_for(TSHIRT, pts)
    assert set(wp.arms) == {"left", "right"}
    grasp = next(w for w in wp.waypoints if w.label == "grasp")
    assert grasp.poses["left"].position[0] == pytest.approx(-0.2)
    assert grasp.poses["right"].position[0] == pytest.approx(0.25)
    assert wp.roles == {"left": "right", "right": "left"}  # the policy's labels, swapped
    labels = [w.label for w in wp.waypoints]
    assert labels == ["approach", "grasp", "lift", "stretch", "throw", "lay", "retreat"]
    by = {w.label: w for w in wp.waypoints}
    width = by["stretch"].poses["right"].position[0] - by["stretch"].poses["left"].position[0]
    assert width == pytest.approx(TSHIRT.params.max_grasp_distance)
    throw = by["throw"].poses["left"]
    assert throw.position[1] - by["stretch"].poses["left"].position[1] == pytest.approx(TSHIRT.params.fling_distance)
    assert rot(throw)[1, 2] > 0.2  # the tool tips forward (+y) at the end of the throw
    assert by["lay"].gripper == {"left": "open", "right": "open"}


def test_one_arm_primitives_go_to_the_nearer_arm_first():
    left_side = Action(PrimitiveKind.SWEEP, [[-0.3, 0.0, 0.0], [-0.2, 0.1, 0.0]], GRANULAR.params)
    right_side = Action(PrimitiveKind.SWEEP, [[0.3, 0.0, 0.0], [0.2, 0.1, 0.0]], GRANULAR.params)
    assert assign_arms(left_side, CELL)[0] == {0: "left", 1: "left"}
    assert assign_arms(right_side, CELL)[0] == {0: "right", 1: "right"}
    assert len(assign_arms(left_side, CELL)) == 2  # the other arm is the fallback
