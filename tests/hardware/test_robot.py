"""Robot and Camera protocols, the factory, and the fake robot acting on the simulated cell."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from hardware.cell import load_cell
from hardware.errors import CellConfigError, MissingDriverError, RobotNotConnectedError
from hardware.primitives import Action
from hardware.robot import Camera, ExecutionStatus, Robot, make_camera, make_devices, make_robot
from hardware.safety import SafetyChecker
from hardware.sim.camera import FakeCamera
from hardware.sim.fake_robot import FakeRobot, Fault, FaultKind
from hardware.sim.registry import make_cell
from hardware.tasks import ROPE
from tests.waiting import deadline, wait_for

PICK = [[0.15, -0.05, 0.01], [0.25, 0.15, 0.01]]


@pytest.fixture(scope="module")
def checker():
    c = SafetyChecker(load_cell(), task="rope")
    yield c
    c.close()


@pytest.fixture()
def rope_rig(checker):
    sim = make_cell("rope", 0)
    robot, camera = make_devices(sim=sim, robot={"checker": checker})
    with robot, camera:
        yield robot, camera, sim


def plan(checker):
    v = checker.check(Action(ROPE.primitive, np.array(PICK), ROPE.params))
    assert v.ok, v.summary()
    return v.plan


def test_the_factory_builds_the_fake_robot_and_camera_from_one_cell_file(tmp_path):
    cell = load_cell()
    sim = make_cell("rope", 1)
    robot, camera = make_devices(cell, sim=sim)
    assert isinstance(robot, FakeRobot) and isinstance(robot, Robot)
    assert isinstance(camera, FakeCamera) and isinstance(camera, Camera)
    assert robot.sim is sim and camera.spec == cell.camera.spec
    p = tmp_path / "cell.toml"
    p.write_text(cell.to_toml())
    assert isinstance(make_robot(p), FakeRobot) and isinstance(make_camera(p, sim=sim), FakeCamera)
    with pytest.raises(CellConfigError, match="unknown robot driver 'kuka'"):
        make_robot(cell, driver="kuka")


@pytest.mark.parametrize(("maker", "driver", "package"), [(make_robot, "flexiv", "flexivrdk"),
                                                         (make_camera, "realsense", "pyrealsense2")])
def test_real_drivers_say_which_extra_is_missing(monkeypatch, maker, driver, package):
    import sys

    monkeypatch.setitem(sys.modules, package, None)  # `import package` raises ImportError, installed or not
    with pytest.raises(MissingDriverError, match=rf"{package}.*deformpam\[{driver}\]"):
        maker(load_cell(), driver=driver)


def test_a_robot_must_be_connected(checker):
    robot = make_robot(load_cell(), checker=checker)
    assert not robot.is_connected
    with pytest.raises(RobotNotConnectedError):
        robot.joint_state()
    with pytest.raises(RobotNotConnectedError):
        robot.execute(plan(checker))
    with robot:
        assert robot.is_connected and robot.joint_state().positions.shape == (14,)
    assert not robot.is_connected


def test_executing_a_plan_runs_the_primitive_in_the_simulated_cell(rope_rig, checker):
    robot, camera, sim = rope_rig
    before = sim.obj.state_arrays()["positions"].copy()
    frame0 = camera.capture()
    result = robot.execute(plan(checker))
    assert result.status is ExecutionStatus.COMPLETED and result.ok
    assert result.segments_done == ("approach", "grasp", "lift", "transfer", "place", "retreat", "home")
    assert sim.steps_taken == 1 and not np.array_equal(before, sim.obj.state_arrays()["positions"])
    assert set(result.info["metrics"]) >= {"iou", "coverage"}
    assert np.allclose(robot.joint_state().positions, checker.world.home)
    assert not np.array_equal(camera.capture().depth, frame0.depth)  # the camera sees the same cell


@pytest.mark.parametrize(("kind", "status"), [
    (FaultKind.TIMEOUT, ExecutionStatus.TIMEOUT),
    (FaultKind.EXECUTION_ERROR, ExecutionStatus.ERROR),
    (FaultKind.STOP, ExecutionStatus.STOPPED),
])
def test_injected_faults_halt_mid_motion_and_the_arms_can_go_home(rope_rig, checker, kind, status):
    robot, _, sim = rope_rig
    robot.inject(Fault(kind, at=0.2))
    result = robot.execute(plan(checker))
    assert result.status is status and not result.ok and result.message
    assert "home" not in result.segments_done
    assert sim.steps_taken == 0  # halted before the rope was touched
    q = robot.joint_state().positions
    assert not np.allclose(q, checker.world.home)
    if kind is FaultKind.STOP:  # a stop latches: nothing moves, not even home, until it is released
        refused = robot.home()
        assert refused.status is ExecutionStatus.REFUSED and "latched" in refused.message
        assert np.allclose(robot.joint_state().positions, q)
        assert robot.clear_stop() is not None and robot.stop_latched is None
    back = robot.home()
    assert back.ok, back.message
    assert np.allclose(robot.joint_state().positions, checker.world.home)


def test_a_stop_before_execute_is_never_lost_and_only_clear_stop_releases_it(rope_rig, checker):
    """execute() used to clear the stop flag on its way in, so a stop pressed between the check and
    the execution was forgotten and the plan ran."""
    robot, _, sim = rope_rig
    p = plan(checker)
    robot.stop("operator pressed E-STOP")
    assert robot.stop_latched == "operator pressed E-STOP"
    n0 = len(robot.executed)
    for _ in range(2):  # refused every time, not just once
        result = robot.execute(p)
        assert result.status is ExecutionStatus.REFUSED and "operator pressed E-STOP" in result.message
    assert len(robot.executed) == n0 and sim.steps_taken == 0
    robot.stop("pressed again")  # the first reason stays: it is why the arms stopped
    assert robot.clear_stop() == "operator pressed E-STOP" and robot.clear_stop() is None
    assert robot.execute(p).ok and sim.steps_taken == 1


def test_a_disconnect_halts_without_latching(rope_rig, checker):
    robot, _, _ = rope_rig
    robot.disconnect()
    robot.connect()
    assert robot.stop_latched is None and robot.execute(plan(checker)).ok


def test_a_lost_connection_needs_a_reconnect_before_anything_moves(rope_rig, checker):
    robot, _, sim = rope_rig
    robot.inject(Fault(FaultKind.CONNECTION_LOST, at=0.5))
    result = robot.execute(plan(checker))
    assert result.status is ExecutionStatus.CONNECTION_LOST and result.joint_state is None
    assert not robot.is_connected
    with pytest.raises(RobotNotConnectedError):
        robot.home()
    robot.connect()
    assert robot.home().ok


def test_timeout_applies_to_a_slow_execution(rope_rig, checker):
    robot, _, _ = rope_rig
    robot.time_scale = 0.05  # ~0.5 s for a 10 s plan
    result = robot.execute(plan(checker), timeout_s=0.1)
    assert result.status is ExecutionStatus.TIMEOUT and "exceeded" in result.message


def test_stop_from_another_thread_interrupts_a_running_execute(rope_rig, checker):
    robot, _, sim = rope_rig
    robot.time_scale = 5.0  # a ~10 s plan would take ~50 s: only the stop can end it early
    p = plan(checker)
    n0 = len(robot.executed)

    def stop_once_moving() -> None:  # the event, not a timer: a stop before execute starts is not this test
        wait_for(lambda: len(robot.executed) > n0, deadline(120), interval=0.01)
        robot.stop()

    stopper = threading.Thread(target=stop_once_moving)
    stopper.start()
    result = robot.execute(p)
    stopper.join()
    assert result.status is ExecutionStatus.STOPPED
    assert 0.0 < result.duration_s < p.duration  # halted part-way through the plan
    assert sim.steps_taken == 0
    robot.time_scale = 0.0
    assert robot.clear_stop() == "stop() was called"
    assert robot.home().ok


@pytest.mark.parametrize(("joint", "value", "words"), [(3, np.nan, "not a finite angle"),
                                                     (9, -np.inf, "not a finite angle"),
                                                     (1, 2.5, "beyond its limits")])
def test_a_robot_reporting_an_invalid_joint_executes_nothing(rope_rig, checker, joint, value, words):
    from hardware.errors import InvalidJointStateError

    robot, _, sim = rope_rig
    p = plan(checker)
    before = sim.obj.state_arrays()
    robot.corrupt_reading(joint, value)  # a broken encoder reading
    name = robot.joint_names[joint]
    for call in (robot.joint_state, lambda: robot.execute(p), robot.home):
        with pytest.raises(InvalidJointStateError, match=words) as err:
            call()
        assert name in str(err.value)
    assert robot.executed == []
    after = sim.obj.state_arrays()
    assert all(np.array_equal(before[k], after[k]) for k in before)
    robot.clear_faults()
    assert robot.home().ok


@pytest.mark.parametrize(("bad", "words"), [([0.0, np.nan, 0.0, -2.0, 0.0, 2.0, 0.7], "not a finite angle"),
                                            ([0.0, 0.3, 0.0, -2.0, 0.0, 2.0], "has 13 values")])
def test_the_flexiv_driver_validates_every_reading(monkeypatch, checker, bad, words):
    import sys

    from hardware.cell import cell_from_dict
    from hardware.errors import InvalidJointStateError

    d = load_cell().to_dict()
    for i, a in enumerate(d["arms"]):
        a["serial"] = f"arm-{i}"
    cell = cell_from_dict(d)
    good = [float(v) for v in cell.arms[1].home]
    from tests.hardware.drivers.flexivrdk_2_1 import Arm, fake_module

    monkeypatch.setitem(sys.modules, "flexivrdk", fake_module({"arm-0": Arm(q=bad), "arm-1": Arm(q=good)}, []))
    robot = make_robot(cell, driver="flexiv", checker=checker)
    with robot:
        with pytest.raises(InvalidJointStateError, match=words):
            robot.joint_state()
        with pytest.raises(InvalidJointStateError):
            robot.execute(plan(checker))
