"""The only way to move a robot is an ok verdict's plan: everything else is refused before
any motion, on the fake robot exactly as on a real driver (they share RobotBase)."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from hardware.errors import UnsafePlanError
from hardware.primitives import Action
from hardware.robot import RobotBase, make_robot
from hardware.safety import Plan, verify_plan
from hardware.safety.types import PlanSegment
from hardware.sim.fake_robot import FakeRobot
from hardware.sim.registry import make_cell
from hardware.tasks import GRANULAR

SWEEP = [[-0.2, -0.1, 0.0], [0.0, 0.2, 0.0]]


@pytest.fixture()
def rig(cell, checkers):
    ch = checkers("granular")
    sim = make_cell("granular", 0)
    robot = make_robot(cell, sim=sim, checker=ch)
    robot.connect()
    v = ch.check(Action(GRANULAR.primitive, np.array(SWEEP), GRANULAR.params))
    assert v.ok
    steps = []
    real_step = sim.step
    sim.step = lambda *a, **k: steps.append(1) or real_step(*a, **k)
    yield robot, sim, v, steps
    robot.disconnect()


def unmoved(robot: FakeRobot, sim, steps, before: dict, q0: np.ndarray) -> bool:
    after = sim.obj.state_arrays()
    same = all(np.array_equal(before[k], after[k]) for k in before)
    return same and not steps and np.array_equal(robot.joint_state().positions, q0) and not robot.executed


def test_a_plan_cannot_be_constructed_outside_the_checker():
    with pytest.raises(UnsafePlanError, match="only be made by the safety checker"):
        Plan(action=None, arms=("left", "right"), joint_names=(), positions=np.zeros((2, 14)),
             times=np.array([0.0, 1.0]), segments=(PlanSegment("x", "free", 0, 1, ("left",)),), tool="gripper")


def test_nothing_but_an_approved_plan_moves_the_robot(rig):
    robot, sim, v, steps = rig
    before, q0 = sim.obj.state_arrays(), robot.joint_state().positions.copy()
    forged = object.__new__(Plan)
    for name in Plan.__slots__:
        if name != "_digest":
            object.__setattr__(forged, name, getattr(v.plan, name))
    object.__setattr__(forged, "_digest", b"\0" * 32)
    attempts = [None, v, {"positions": v.plan.positions}, v.plan.positions, object.__new__(Plan), forged]
    for bad in attempts:
        with pytest.raises(UnsafePlanError):
            robot.execute(bad)
    assert unmoved(robot, sim, steps, before, q0)


def test_an_approved_plan_altered_afterwards_is_refused(rig):
    robot, sim, v, steps = rig
    before, q0 = sim.obj.state_arrays(), robot.joint_state().positions.copy()
    plan = v.plan
    with pytest.raises(ValueError):
        plan.positions[5, 0] = 0.0  # read-only
    with pytest.raises(AttributeError):
        plan.tool = "board"
    with pytest.raises(TypeError):
        copy.copy(plan)  # no copies to edit either
    arr = plan.positions
    arr.setflags(write=True)  # allowed on an owning array: the digest catches it
    original = float(arr[5, 1])
    arr[5, 1] = original + 0.5
    with pytest.raises(UnsafePlanError, match="changed after"):
        robot.execute(plan)
    arr[5, 1] = original
    arr.setflags(write=False)
    assert unmoved(robot, sim, steps, before, q0)
    assert verify_plan(plan) is plan


def test_a_plan_from_another_start_is_refused(rig, checkers):
    robot, sim, v, steps = rig
    before, q0 = sim.obj.state_arrays(), robot.joint_state().positions.copy()
    start = q0.copy()
    start[0] += 0.3
    other = checkers("granular").plan_home(start)
    assert other.ok
    with pytest.raises(UnsafePlanError, match="starts"):
        robot.execute(other.plan)
    assert unmoved(robot, sim, steps, before, q0)


def test_plans_do_not_leave_the_process():
    with pytest.raises(TypeError, match="cannot be pickled"):
        pickle.dumps(make_fake_plan())


def make_fake_plan():
    from hardware.safety.types import _issue

    return _issue(action=None, arms=("left", "right"), joint_names=(), positions=np.zeros((2, 14)),
                  times=np.array([0.0, 1.0]), segments=(), tool="gripper")


def test_only_execute_and_home_can_move_the_arms(rig):
    """The public surface of a robot: the motion entry points are execute() and home(), both
    gated; everything else only reads state or stops."""
    robot, sim, v, steps = rig
    public = {n for n in dir(robot) if not n.startswith("_") and callable(getattr(robot, n))}
    assert public == {"connect", "disconnect", "execute", "home", "stop", "clear_stop", "joint_state", "inject",
                      "clear_faults", "corrupt_reading"}
    assert RobotBase.execute is type(robot).execute and RobotBase.home is type(robot).home
    before, q0 = sim.obj.state_arrays(), robot.joint_state().positions.copy()
    robot.stop()
    robot.joint_state()
    robot.corrupt_reading(3, float("nan"))  # changes what the arm reports, not where it is
    robot.clear_faults()
    assert unmoved(robot, sim, steps, before, q0)
    assert robot.clear_stop() is not None  # the stop above latched; released, the gated plan runs
    result = robot.execute(v.plan)
    assert result.ok and steps == [1] and robot.executed == [v.plan]
