"""``FlexivRobot`` against a recorded spec of the flexivrdk 2.1 API (tests/hardware/drivers/flexivrdk_2_1.py).

flexivrdk 2.1 has no wheel for CPython 3.11, so the adapter runs here on a fake ``flexivrdk`` built
from the spec: only the recorded names exist, every call is bound to the recorded signature, and the
robots answer as the 2.1 docstrings say. The tests pin which calls the adapter makes, and check the
spec against the real module where it is importable (a cell computer on Python 3.12: docs/HARDWARE.md).
None of this has run on an arm.
"""

from __future__ import annotations

import importlib.util
import sys
import threading
import types

import numpy as np
import pytest

from hardware.cell import cell_from_dict, load_cell
from hardware.errors import RobotNotConnectedError
from hardware.primitives import Action
from hardware.robot import ExecutionStatus, Robot, make_robot
from hardware.safety import SafetyChecker
from hardware.tasks import ROPE
from tests.hardware.drivers import flexivrdk_2_1 as spec
from tests.waiting import deadline, wait_for

SERIALS = ("arm-0", "arm-1")
PICK = [[0.15, -0.05, 0.01], [0.25, 0.15, 0.01]]
# Every flexivrdk 2.1 name the adapter calls: a change here is a change of what runs on the arms.
USED = {"Robot", "Robot.fault", "Robot.ClearFault", "Robot.ServoOn", "Robot.operational", "Robot.SwitchMode",
        "Robot.states", "Robot.connected", "Robot.SendJointPosition", "Robot.Stop", "NrtJointPositionCmd"}


@pytest.fixture(scope="module")
def cell():
    d = load_cell().to_dict()
    for a, serial in zip(d["arms"], SERIALS, strict=True):
        a["serial"] = serial
    return cell_from_dict(d)


@pytest.fixture(scope="module")
def checker(cell):
    c = SafetyChecker(cell, task="rope")
    yield c
    c.close()


def rig(monkeypatch, cell, checker, **arm_options):
    """A FlexivRobot on the fake flexivrdk: both arms at home, ``arm_options`` per serial."""
    calls: list[spec.Call] = []
    arms = {a.serial: spec.Arm(q=[float(v) for v in a.home], **arm_options.get(a.serial, {})) for a in cell.arms}
    monkeypatch.setitem(sys.modules, "flexivrdk", spec.fake_module(arms, calls))
    robot = make_robot(cell, driver="flexiv", checker=checker)
    assert isinstance(robot, Robot)
    return robot, arms, calls


def spec_names() -> set[str]:
    names = {"Robot", "NrtJointPositionCmd"}
    return names | {f"Robot.{m}" for m in spec.methods(spec.Robot) if m != "__init__"}


def test_the_adapter_calls_only_the_recorded_flexivrdk_2_1_api(monkeypatch, cell, checker):
    robot, arms, calls = rig(monkeypatch, cell, checker, **{"arm-0": {"fault": True}})  # a fault ClearFault clears
    arms["arm-1"].q[3] += 0.05  # a little off home, so home() plans and streams a short way back
    with robot:
        start = robot.joint_state().positions
        result = robot.home()
        assert result.ok, result.message
    assert np.isclose(start[7 + 3], cell.arms[1].home[3] + 0.05)
    assert np.allclose(arms["arm-1"].q, cell.arms[1].home, atol=1e-6)  # streamed all the way home

    used = {c.what for c in calls}
    assert used <= spec_names(), f"not in the 2.1 spec: {used - spec_names()}"
    assert used == USED, f"the adapter's flexivrdk calls changed: +{used - USED} -{USED - used}"
    assert [c.arguments["robot_sn"] for c in calls if c.what == "Robot"] == list(SERIALS)
    assert {c.arguments["mode"] for c in calls if c.what == "Robot.SwitchMode"} == {spec.Mode.NRT_JOINT_POSITION}
    sends = [c for c in calls if c.what == "Robot.SendJointPosition"]
    assert sends and all(set(c.arguments["cmds"]) == {spec.JointGroup.ARM_1} for c in sends)
    for c in (c for c in calls if c.what == "NrtJointPositionCmd"):
        a = c.arguments
        assert all(len(a[k]) == 7 for k in ("q_d", "dq_d", "dq_max", "ddq_max"))
        assert min(a["dq_max"]) > 0 and min(a["ddq_max"]) > 0 and not any(a["dq_d"])
    assert {c.serial for c in calls if c.what == "Robot.Stop"} == set(SERIALS)  # the disconnect stopped both
    assert all(arm.mode is spec.Mode.IDLE for arm in arms.values())


def test_the_fake_refuses_what_flexivrdk_2_1_does_not_have():
    """The fake has teeth: the 1.x / 2.0 calls the adapter used to make fail on it."""
    rdk = spec.fake_module({"arm-0": spec.Arm(q=[0.0] * 7)}, calls := [])
    robot = rdk.Robot("arm-0")
    with pytest.raises(spec.SpecError, match=r"flexivrdk 2\.1 has no Robot\.Enable"):
        robot.Enable()  # 2.0's name for ServoOn
    with pytest.raises(TypeError, match=r"Robot\.SendJointPosition\(self, cmds"):
        robot.SendJointPosition([0.0] * 7, [0.0] * 7, [0.0] * 7, [1.0] * 7, [1.0] * 7)  # the 1.x signature
    with pytest.raises(TypeError, match="Robot"):
        rdk.Robot("arm-0", ["10.42.0.1"], True, False, "extra")  # 2.0's network_interface_whitelist, and more
    with pytest.raises(spec.SpecError, match="has no Scheduler"):
        _ = rdk.Scheduler
    with pytest.raises(AttributeError):
        _ = rdk.JointGroup.ARMS_AND_MORE
    robot.ServoOn()
    while not robot.operational():
        pass
    robot.SwitchMode(rdk.Mode.NRT_JOINT_POSITION)
    with pytest.raises(ValueError, match="not an existing single-arm"):  # 2.0's group for a single arm
        robot.SendJointPosition({rdk.JointGroup.ARMS: rdk.NrtJointPositionCmd([0.0] * 7, [0.0] * 7, [1.0] * 7,
                                                                              [1.0] * 7)})
    assert [c.what for c in calls][:2] == ["Robot", "Robot.ServoOn"]


def test_a_fault_that_will_not_clear_and_an_arm_that_never_becomes_operational_are_named(monkeypatch, cell,
                                                                                         checker):
    robot, arms, _ = rig(monkeypatch, cell, checker, **{"arm-0": {"fault": True, "clearable": False}})
    with pytest.raises(RuntimeError, match=r"arm 'left' \(arm-0\) has a fault that cannot be cleared"):
        robot.connect()
    assert not robot.is_connected

    robot, arms, _ = rig(monkeypatch, cell, checker, **{"arm-1": {"operational_after": None}})
    robot.enable_timeout_s = 0.3
    with pytest.raises(TimeoutError, match=r"arm 'right' \(arm-1\) did not become operational within 0\.3 s of "
                                           r"ServoOn: check its E-stop"):
        robot.connect()
    assert not robot.is_connected
    assert arms["arm-0"].mode is spec.Mode.IDLE  # the arm that was ready is stopped again


def plan_pick(checker):
    v = checker.check(Action(ROPE.primitive, np.array(PICK), ROPE.params))
    assert v.ok, v.summary()
    return v.plan


def test_a_lost_link_mid_plan_stops_both_arms_and_needs_a_reconnect(monkeypatch, cell, checker):
    robot, arms, _ = rig(monkeypatch, cell, checker, **{"arm-1": {"lose_link_after": 3}})
    robot.connect()
    result = robot.execute(plan_pick(checker))
    assert result.status is ExecutionStatus.CONNECTION_LOST
    assert "arm 'right' (arm-1) lost its connection" in result.message and result.duration_s > 0
    assert not robot.is_connected and all(arm.mode is spec.Mode.IDLE for arm in arms.values())
    with pytest.raises(RobotNotConnectedError):
        robot.joint_state()
    arms["arm-1"].connected, arms["arm-1"].lose_link_after = True, None
    robot.connect()
    assert robot.joint_state().positions.shape == (14,)
    robot.disconnect()


def test_a_fault_mid_plan_halts_and_a_stop_interrupts(monkeypatch, cell, checker):
    robot, arms, _ = rig(monkeypatch, cell, checker, **{"arm-0": {"fault_after": 2}})
    with robot:
        result = robot.execute(plan_pick(checker))
        assert result.status is ExecutionStatus.ERROR and "arm 'left' (arm-0) reported a fault" in result.message
        assert all(arm.mode is spec.Mode.IDLE for arm in arms.values())

    robot, arms, _ = rig(monkeypatch, cell, checker)
    with robot:
        def stop_once_moving() -> None:  # on the event (rows sent), not a timer
            wait_for(lambda: len(arms["arm-1"].sent) >= 2, deadline(60), interval=0.01)
            robot.stop("operator")

        stopper = threading.Thread(target=stop_once_moving)
        stopper.start()
        p = plan_pick(checker)
        result = robot.execute(p)
        stopper.join()
        assert result.status is ExecutionStatus.STOPPED and 0 < result.duration_s < p.duration
        assert all(arm.mode is spec.Mode.IDLE for arm in arms.values())  # Stop() reached both arms


def test_the_recorded_spec_matches_the_installed_flexivrdk():
    if importlib.util.find_spec("flexivrdk") is None:
        pytest.skip(f"flexivrdk is not installed (no wheel for CPython {sys.version_info.major}."
                    f"{sys.version_info.minor}; it has 3.10 and 3.12): run this on the cell computer, "
                    "docs/HARDWARE.md")
    import flexivrdk  # pragma: no cover - only where the wheel is installed

    assert spec.installed_problems(flexivrdk) == []  # pragma: no cover


class _Bound:
    """A stand-in for a pybind11 function: no Python signature, its signature line in ``__doc__``."""

    __signature__ = "pybind11 gives none"  # inspect.signature raises TypeError, as it does for a builtin

    def __init__(self, doc: str):
        self.__doc__ = doc


def pybind11_like(drop: str | None = None, rename: tuple[str, str] | None = None,
                  no_default: str | None = None) -> types.ModuleType:
    """A module shaped as pybind11 shows the spec (``Name(self: flexivrdk.Robot, a: int = 30) -> bool`` lines,
    overloads numbered), with one method dropped, renamed, or an argument's default taken away."""
    module = types.ModuleType("flexivrdk")
    module.__version__ = "2.1.0"
    for name, enum in spec.ENUMS.items():
        setattr(module, name, type(name, (), dict.fromkeys(enum.__members__, 0)))
    for name, cls in {**spec.STRUCTS, **spec.CLASSES}.items():
        attrs = dict.fromkeys(getattr(cls, "__annotations__", {}), None)
        for meth, sig in spec.methods(cls).items():
            params = [f"self: flexivrdk.{name}"]
            for p in list(sig.parameters.values())[1:]:
                text = f"{p.name}: dict[flexivrdk.JointGroup, flexivrdk.{name}]"  # commas inside brackets
                if p.default is not p.empty and p.name != no_default:
                    text += f" = {p.default!r}"
                params.append(text)
            line = f"{meth}({', '.join(params)}) -> None"
            if meth == "__init__" and name == "NrtJointPositionCmd":  # a default constructor too
                line = (f"Overloaded function.\n\n1. __init__(self: flexivrdk.{name}) -> None\n\n2. {line}\n\n"
                        "Custom constructor")
            if meth == drop:
                continue
            attrs[rename[1] if rename and meth == rename[0] else meth] = _Bound(line + "\n\n[Blocking] ...")
        setattr(module, name, type(name, (), attrs))
    return module


def test_the_spec_check_reads_pybind11_signatures():
    """The check that runs on the cell computer, on stand-ins shaped like the real binding."""
    assert spec.installed_problems(pybind11_like()) == []
    assert spec.installed_problems(pybind11_like(rename=("ServoOn", "Enable"))) == [
        "flexivrdk.Robot.ServoOn is missing"]
    (problem,) = spec.installed_problems(pybind11_like(no_default="lite"))
    assert problem.startswith("flexivrdk.Robot.__init__: the spec has [('robot_sn', False), ('verbose', True), "
                              "('lite', True)]")
    old = pybind11_like(drop="SendJointPosition")
    old.__version__ = "1.5"
    assert spec.installed_problems(old) == ["flexivrdk 1.5 is installed; the spec is of 2.1.x",
                                            "flexivrdk.Robot.SendJointPosition is missing"]
