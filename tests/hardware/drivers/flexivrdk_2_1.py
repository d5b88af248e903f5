"""A recorded spec of the flexivrdk 2.1 Python API (the part ``hardware/drivers/flexiv.py`` may use),
a checker of an installed ``flexivrdk`` against it, and a fake ``flexivrdk`` built from it.

Where the spec comes from: flexivrdk 2.1.0 has wheels for CPython 3.10 and 3.12 (and 3.14, Flexiv
says), none for 3.11, so it cannot be imported on this project's Python. The names, argument names and
documented behaviour below were read from the 2.1.0 manylinux wheel itself (the pybind11 module's embedded docstrings and
argument names, with ``strings``; never imported), and cross-checked with flexiv_rdk v2.0's
``include/flexiv/rdk/robot.hpp``, ``data.hpp``, ``mode.hpp`` and ``example_py/``. Default values the
2.1 docstrings do not state are the v2.0 headers'. What changed from 2.0 and matters here:
``Robot.Enable()`` is ``Robot.ServoOn()``; the constructor has no ``network_interface_whitelist``; a
single-arm robot's arm is the joint group ``ARM_1`` (2.0: ``ARMS``), and ``SendJointPosition`` accepts
single-arm groups only.

On a computer with the real wheel (Python 3.12, ``pip install flexivrdk==2.1.0``), this file checks the
installed module against the spec with nothing else installed::

    python3.12 tests/hardware/drivers/flexivrdk_2_1.py

(exit status 0 and "matches" when every class, member, method and argument below exists as recorded).
It imports only the standard library.
"""

from __future__ import annotations

import enum
import inspect
import re
import sys
import types
from collections.abc import Callable
from dataclasses import dataclass, field

VERSION = "2.1"


# ----------------------------------------------------------------------------------------- the spec
class Mode(enum.Enum):
    """``flexivrdk.Mode``: control modes (member names as in 2.1; values are not part of the spec)."""

    UNKNOWN = 0
    IDLE = 1
    RT_JOINT_TORQUE = 2
    RT_JOINT_IMPEDANCE = 3
    NRT_JOINT_IMPEDANCE = 4
    RT_JOINT_POSITION = 5
    NRT_JOINT_POSITION = 6
    NRT_PLAN_EXECUTION = 7
    NRT_PRIMITIVE_EXECUTION = 8
    RT_CARTESIAN_MOTION_FORCE = 9
    NRT_CARTESIAN_MOTION_FORCE = 10
    NRT_SUPER_PRIMITIVE = 11


class JointGroup(enum.Enum):
    """``flexivrdk.JointGroup``. ALL: the full system; ARMS: the dual arms as a whole (dual-arm robots
    only); ARM_1: the first arm of a dual-arm robot, or the only arm of a single-arm robot; ARM_2: the
    second arm; EXT_AXIS: external axes."""

    UNKNOWN = 0
    ALL = 1
    ARMS = 2
    ARM_1 = 3
    ARM_2 = 4
    EXT_AXIS = 5


class RobotStates:
    """``flexivrdk.RobotStates``: one joint group's states (the attributes recorded here)."""

    q: list[float]  # measured joint positions, link-side encoder (rad)
    theta: list[float]
    dq: list[float]
    dtheta: list[float]
    tau: list[float]
    tau_ext: list[float]
    tcp_pose: list[float]


class NrtJointPositionCmd:
    """``flexivrdk.NrtJointPositionCmd``: one group's non-real-time joint position command."""

    q_d: list[float]  # target positions (rad)
    dq_d: list[float]  # velocities at the target (rad/s)
    dq_max: list[float]  # > 0 (rad/s)
    ddq_max: list[float]  # > 0 (rad/s^2)

    def __init__(self, q_d: list[float], dq_d: list[float], dq_max: list[float], ddq_max: list[float]) -> None:
        self.q_d, self.dq_d, self.dq_max, self.ddq_max = list(q_d), list(dq_d), list(dq_max), list(ddq_max)


class Robot:
    """``flexivrdk.Robot`` (the methods recorded here; the 2.1 class has more). Bodies are empty: the
    fake below gives them behaviour."""

    def __init__(self, robot_sn: str, verbose: bool = True, lite: bool = False) -> None:
        """[Blocking] Connect to the robot with serial ``robot_sn``; RuntimeError if that fails."""

    def connected(self) -> bool:
        """[Non-blocking] Whether the connection with the robot is established."""

    def operational(self) -> bool:
        """[Non-blocking] Servoed on, brakes released, auto mode, no fault, not reduced."""

    def fault(self) -> bool:
        """[Non-blocking] Whether the robot is in fault state."""

    def busy(self) -> bool:
        """[Non-blocking] Whether the robot executes a commanded operation."""

    def estop_released(self) -> bool:
        """[Non-blocking] Whether all connected E-stops are released."""

    def mode(self) -> Mode:
        """[Non-blocking] The current control mode."""

    def states(self) -> dict[JointGroup, RobotStates]:
        """[Non-blocking] States of every existing joint group, by group."""

    def ServoOn(self) -> None:
        """[Blocking] Servo on (2.0: Enable): with the E-stop released and no fault, the robot releases
        its brakes and becomes operational a few seconds later. RuntimeError if not connected or the
        E-stop is pressed."""

    def ClearFault(self, timeout_sec: int = 30) -> bool:
        """[Blocking] Try to clear a fault without a power cycle; True when cleared."""

    def SwitchMode(self, mode: Mode) -> None:
        """[Blocking] Switch the control mode. ValueError for an invalid mode; RuntimeError when not
        operational."""

    def SendJointPosition(self, cmds: dict[JointGroup, NrtJointPositionCmd]) -> None:
        """[Non-blocking] Joint position commands by group; single-arm groups (and EXT_AXIS) only.
        ValueError for another group, a vector of the wrong size or a non-positive dq_max or ddq_max;
        RuntimeError when not in NRT_JOINT_POSITION / NRT_JOINT_IMPEDANCE or not operational."""

    def Stop(self) -> None:
        """[Blocking] Stop the robot and switch it to IDLE."""


ENUMS: dict[str, type[enum.Enum]] = {"Mode": Mode, "JointGroup": JointGroup}
STRUCTS: dict[str, type] = {"RobotStates": RobotStates, "NrtJointPositionCmd": NrtJointPositionCmd}
CLASSES: dict[str, type] = {"Robot": Robot}


def methods(cls: type) -> dict[str, inspect.Signature]:
    """The recorded methods of a spec class and their signatures (``self`` included)."""
    return {name: inspect.signature(fn) for name, fn in vars(cls).items()
            if callable(fn) and (not name.startswith("_") or name == "__init__")}


def parameters(sig: inspect.Signature) -> list[tuple[str, bool]]:
    """(name, has a default) of each parameter after ``self``."""
    return [(p.name, p.default is not inspect.Parameter.empty) for p in list(sig.parameters.values())[1:]]


# --------------------------------------------------------------- checking an installed flexivrdk
def _split_top_level(text: str) -> list[str]:
    """Split pybind11's parameter list on the commas outside brackets (types hold commas too)."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        if ch in "[(":
            depth += 1
        elif ch in "])":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    if cur.strip():
        parts.append(cur.strip())
    return parts


def documented_overloads(obj, name: str) -> list[list[tuple[str, bool]]]:
    """Each overload's (name, has a default) parameters after ``self``, from ``inspect.signature`` where the
    binding gives one, else from the signature lines pybind11 writes at the top of ``__doc__``
    (``Name(self: flexivrdk.Robot, a: int = 30) -> bool``, numbered under "Overloaded function.")."""
    try:
        return [parameters(inspect.signature(obj))]
    except (TypeError, ValueError):
        pass
    found = []
    for m in re.finditer(rf"^(?:\d+\. )?{re.escape(name)}\((.*)\)\s*->", obj.__doc__ or "", re.MULTILINE):
        params = []
        for part in _split_top_level(m.group(1)):
            pname = part.split(":", 1)[0].split("=", 1)[0].strip()
            if pname and pname != "self" and not pname.startswith("*"):
                params.append((pname, "=" in part))
        found.append(params)
    return found


def installed_problems(module) -> list[str]:
    """Where an installed ``flexivrdk`` differs from the spec (empty: it matches)."""
    problems = []
    version = str(getattr(module, "__version__", "unknown"))
    if not version.startswith(VERSION + "."):
        problems.append(f"flexivrdk {version} is installed; the spec is of {VERSION}.x")
    for name, spec in ENUMS.items():
        real = getattr(module, name, None)
        if real is None:
            problems.append(f"flexivrdk.{name} is missing")
            continue
        problems += [f"flexivrdk.{name}.{m} is missing" for m in spec.__members__ if not hasattr(real, m)]
    for name, spec in {**STRUCTS, **CLASSES}.items():
        real = getattr(module, name, None)
        if real is None:
            problems.append(f"flexivrdk.{name} is missing")
            continue
        problems += [f"flexivrdk.{name}.{a} is missing" for a in getattr(spec, "__annotations__", {})
                     if not hasattr(real, a)]
        for meth, sig in methods(spec).items():
            fn = getattr(real, meth, None)
            if fn is None:
                problems.append(f"flexivrdk.{name}.{meth} is missing")
                continue
            want = parameters(sig)
            have = documented_overloads(fn, meth)
            if not have:
                problems.append(f"flexivrdk.{name}.{meth}: no signature to compare (no __text_signature__, no "
                                "pybind11 signature line in __doc__)")
            elif want not in have:
                problems.append(f"flexivrdk.{name}.{meth}: the spec has {want}, the module {have} "
                                "((name, has a default) after self)")
    return problems


# ---------------------------------------------------------------------- a fake flexivrdk from the spec
@dataclass
class Arm:
    """One simulated single-arm robot behind a serial. ``operational_after``: how many ``operational()``
    polls after ``ServoOn`` it takes (None: never); ``lose_link_after``: the connection drops after
    that many ``SendJointPosition`` calls; ``fault_after``: a fault appears after that many."""

    q: list[float]
    fault: bool = False
    clearable: bool = True
    operational_after: int | None = 2
    lose_link_after: int | None = None
    fault_after: int | None = None
    connected: bool = True
    servo_on: bool = False
    ready: bool = False  # operational() has said True
    mode: Mode = Mode.IDLE
    polls: int = 0
    sent: list[list[float]] = field(default_factory=list)


@dataclass(frozen=True)
class Call:
    """One call the adapter made: ``what`` ("Robot", "Robot.SwitchMode", "NrtJointPositionCmd"), the
    robot's serial (None for a struct), and the arguments bound to the spec's parameter names."""

    what: str
    serial: str | None
    arguments: dict


class SpecError(AttributeError):
    """The adapter used a name the flexivrdk 2.1 spec does not have."""


def _bind(sig: inspect.Signature, what: str, args, kwargs) -> dict:
    try:
        bound = sig.bind(None, *args, **kwargs)
    except TypeError as exc:
        raise TypeError(f"{what}{sig}: {exc} (flexivrdk {VERSION} spec)") from None
    bound.apply_defaults()
    return {k: v for k, v in bound.arguments.items() if k != "self"}


def _simulated(arm: Arm, serial: str) -> dict[str, Callable]:
    """What each recorded Robot method does, after the 2.1 docstrings."""

    def operational() -> bool:
        if arm.servo_on and not arm.fault and arm.operational_after is not None:
            arm.polls += 1
            arm.ready = arm.ready or arm.polls > arm.operational_after
        return arm.ready and not arm.fault

    def clear_fault(timeout_sec: int) -> bool:
        if arm.clearable:
            arm.fault = False
        return not arm.fault

    def servo_on() -> None:
        if not arm.connected:
            raise RuntimeError(f"[flexiv::rdk::Robot::ServoOn] {serial} is not connected")
        arm.servo_on = True

    def switch_mode(mode) -> None:
        if not isinstance(mode, Mode):
            raise TypeError(f"SwitchMode(): incompatible function arguments: {mode!r} is not a flexivrdk.Mode")
        if not arm.ready or arm.fault:
            raise RuntimeError("[flexiv::rdk::Robot::SwitchMode] Robot is not operational")
        arm.mode = mode

    def states() -> dict:
        s = RobotStates()
        s.q = list(arm.q)
        return {JointGroup.ARM_1: s}

    def send_joint_position(cmds) -> None:
        if not isinstance(cmds, dict) or not all(isinstance(k, JointGroup) for k in cmds):
            raise TypeError("SendJointPosition(): incompatible function arguments: cmds is a dict of "
                            "flexivrdk.JointGroup to flexivrdk.NrtJointPositionCmd")
        if set(cmds) - {JointGroup.ARM_1, JointGroup.EXT_AXIS}:
            raise ValueError(f"[flexiv::rdk::Robot::SendJointPosition] {sorted(g.name for g in cmds)} is not an "
                             "existing single-arm or external axis joint group in the connected robot")
        if arm.mode not in (Mode.NRT_JOINT_POSITION, Mode.NRT_JOINT_IMPEDANCE):
            raise RuntimeError("[flexiv::rdk::Robot::SendJointPosition] Robot is not in an applicable control mode")
        if arm.fault or not arm.connected:
            raise RuntimeError("[flexiv::rdk::Robot::SendJointPosition] Robot is not operational")
        cmd = cmds[JointGroup.ARM_1]
        if not isinstance(cmd, NrtJointPositionCmd):
            raise TypeError("SendJointPosition(): the command is not a flexivrdk.NrtJointPositionCmd")
        for vec in ("q_d", "dq_d", "dq_max", "ddq_max"):
            if len(getattr(cmd, vec)) != len(arm.q):
                raise ValueError(f"[flexiv::rdk::Robot::SendJointPosition] Size of input vector [{vec}] does not "
                                 "match joint group DoF")
        if min(cmd.dq_max) <= 0 or min(cmd.ddq_max) <= 0:
            raise ValueError("[flexiv::rdk::Robot::SendJointPosition] dq_max and ddq_max must be positive")
        arm.sent.append(list(cmd.q_d))
        arm.q = list(cmd.q_d)  # the fake tracks at once
        if arm.lose_link_after is not None and len(arm.sent) >= arm.lose_link_after:
            arm.connected = False
        if arm.fault_after is not None and len(arm.sent) >= arm.fault_after:
            arm.fault = True

    def stop() -> None:
        arm.mode = Mode.IDLE

    return {"connected": lambda: arm.connected, "operational": operational, "fault": lambda: arm.fault,
            "busy": lambda: False, "estop_released": lambda: True, "mode": lambda: arm.mode, "states": states,
            "ServoOn": servo_on, "ClearFault": clear_fault, "SwitchMode": switch_mode,
            "SendJointPosition": send_joint_position, "Stop": stop}


def fake_module(arms: dict[str, Arm], calls: list[Call]) -> types.ModuleType:
    """A ``flexivrdk`` module made of the spec: only its names exist, every call is bound to the spec's
    signature (a TypeError otherwise) and recorded in ``calls``, and the robots behave as ``arms`` say."""
    module = types.ModuleType("flexivrdk", "a fake flexivrdk 2.1, built from tests/hardware/drivers/flexivrdk_2_1.py")
    module.__version__ = f"{VERSION}.0"
    module.Mode, module.JointGroup, module.RobotStates = Mode, JointGroup, RobotStates
    robot_methods = methods(Robot)
    cmd_signature = inspect.signature(NrtJointPositionCmd.__init__)

    class FakeCmd(NrtJointPositionCmd):
        def __init__(self, *args, **kwargs):
            arguments = _bind(cmd_signature, "NrtJointPositionCmd", args, kwargs)
            calls.append(Call("NrtJointPositionCmd", None, arguments))
            super().__init__(**arguments)

    class FakeRobot:
        def __init__(self, *args, **kwargs):
            arguments = _bind(robot_methods["__init__"], "Robot", args, kwargs)
            calls.append(Call("Robot", arguments["robot_sn"], arguments))
            serial = arguments["robot_sn"]
            if serial not in arms:
                raise RuntimeError(f"[flexiv::rdk::Robot] initialization failed: no robot {serial!r} found")
            object.__setattr__(self, "_serial", serial)
            object.__setattr__(self, "_do", _simulated(arms[serial], serial))

        def __getattribute__(self, name):
            if name.startswith("__"):
                return object.__getattribute__(self, name)
            if name not in robot_methods or name == "__init__":
                raise SpecError(f"flexivrdk {VERSION} has no Robot.{name} (the recorded spec: "
                                "tests/hardware/drivers/flexivrdk_2_1.py)")
            serial, do = object.__getattribute__(self, "_serial"), object.__getattribute__(self, "_do")

            def call(*args, **kwargs):
                arguments = _bind(robot_methods[name], f"Robot.{name}", args, kwargs)
                calls.append(Call(f"Robot.{name}", serial, arguments))
                return do[name](**arguments)

            return call

    module.Robot, module.NrtJointPositionCmd = FakeRobot, FakeCmd

    def missing(name):
        raise SpecError(f"flexivrdk {VERSION} has no {name} (the recorded spec: tests/hardware/drivers/flexivrdk_2_1.py)")

    module.__getattr__ = missing
    return module


def main() -> int:
    try:
        import flexivrdk
    except ImportError as exc:
        print(f"flexivrdk is not importable on Python {sys.version.split()[0]}: {exc}\n"
              "it has wheels for CPython 3.10 and 3.12: python3.12 -m pip install flexivrdk==2.1.0")
        return 2
    problems = installed_problems(flexivrdk)
    for p in problems:
        print("differs:", p)
    print(f"flexivrdk {getattr(flexivrdk, '__version__', '?')} at {flexivrdk.__file__}: "
          + ("matches the recorded 2.1 spec" if not problems else f"{len(problems)} difference(s) from the spec"))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
