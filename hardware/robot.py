"""Robot and Camera protocols, the execution vocabulary, and the factory that builds either
from a cell file by driver name.

The fake robot (``hardware.sim.fake_robot``) and a real driver (``hardware.drivers.flexiv``)
share ``RobotBase``: ``execute`` verifies the plan (``hardware.safety.verify_plan``) and its
start before a driver method is called, and ``home`` plans its way back through the safety
checker, so nothing reaches an arm that the checker did not approve, on either path.
"""

from __future__ import annotations

import importlib
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from hardware.cell import CellConfig, load_cell
from hardware.cloud import CameraIntrinsics, RGBDFrame
from hardware.errors import (
    CellConfigError,
    InvalidJointStateError,
    MissingDriverError,
    RobotNotConnectedError,
    UnsafePlanError,
)
from hardware.safety.jointstate import joint_state_problems
from hardware.safety.types import Plan, verify_plan

if TYPE_CHECKING:
    from hardware.safety.checker import SafetyChecker

START_TOLERANCE = 0.01  # rad: a plan must start within this of the robot's joints (each joint)


@dataclass(frozen=True, eq=False)
class JointState:
    """Both arms' joints: positions float64 (14,) rad, left arm's seven then the right's
    (``names``); grippers float64 (2,) finger opening (m, 0 = closed); timestamp (s)."""

    names: tuple[str, ...]
    positions: np.ndarray
    grippers: np.ndarray
    timestamp: float = 0.0

    def __post_init__(self) -> None:
        for attr in ("positions", "grippers"):
            a = np.array(getattr(self, attr), dtype=np.float64)
            a.setflags(write=False)
            object.__setattr__(self, attr, a)

    def arm(self, index: int) -> np.ndarray:
        return self.positions[7 * index:7 * index + 7]


class ExecutionStatus(StrEnum):
    """How an execution ended. Only COMPLETED means the plan ran to its end."""

    COMPLETED = "completed"
    STOPPED = "stopped"  # stop() was called (emergency stop or operator)
    TIMEOUT = "timeout"  # the driver did not report completion in time; arms halted
    CONNECTION_LOST = "connection_lost"  # the link dropped mid-motion; reconnect before anything else
    ERROR = "error"  # the driver reported a fault (torque limit, protective stop, ...)
    REFUSED = "refused"  # nothing moved: e.g. no safe way home was found


@dataclass(frozen=True)
class ExecutionResult:
    """What an execution did. segments_done: labels of plan segments finished; duration_s:
    plan time covered (s); joint_state: where the arms are now (None if unknown);
    info: driver extras (the fake robot puts the simulator's step metrics here)."""

    status: ExecutionStatus
    message: str = ""
    segments_done: tuple[str, ...] = ()
    duration_s: float = 0.0
    joint_state: JointState | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status is ExecutionStatus.COMPLETED


@runtime_checkable
class Robot(Protocol):
    """A pair of arms that executes approved plans. ``stop`` may be called from any thread, interrupts a
    running ``execute`` and latches until ``clear_stop``."""

    cell: CellConfig

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    @property
    def is_connected(self) -> bool: ...

    def __enter__(self) -> Robot: ...

    def __exit__(self, *exc) -> None: ...

    def joint_state(self) -> JointState: ...

    def home(self, timeout_s: float | None = None) -> ExecutionResult: ...

    def execute(self, plan: Plan, timeout_s: float | None = None) -> ExecutionResult: ...

    def stop(self, reason: str = ...) -> None: ...

    @property
    def stop_latched(self) -> str | None: ...

    def clear_stop(self) -> str | None: ...


@runtime_checkable
class Camera(Protocol):
    """An RGB-D camera in the cell frame (``capture`` gives world-referenced frames)."""

    @property
    def intrinsics(self) -> CameraIntrinsics: ...

    @property
    def is_connected(self) -> bool: ...

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def capture(self) -> RGBDFrame: ...

    def __enter__(self) -> Camera: ...

    def __exit__(self, *exc) -> None: ...


class RobotBase(ABC):
    """What every robot driver shares: connection bookkeeping, the plan gate, homing through
    the checker, one execution at a time, and a thread-safe stop flag.

    A driver implements ``_connect``, ``_disconnect``, ``_read_joints``, ``_follow`` (run a
    verified plan, watching ``self._stop_event``) and ``_halt`` (stop the arms now).

    The stop latches: after ``stop()`` nothing moves (``execute`` and ``home`` refuse) until a person
    releases it with ``clear_stop()``. A stop pressed between a check and its execution is therefore
    never lost, as it was when ``execute`` cleared the flag on its way in."""

    def __init__(self, cell: CellConfig, checker: SafetyChecker | None = None):
        self.cell = cell
        self._checker = checker
        self._connected = False
        self._stop_event = threading.Event()  # interrupts a running _follow
        self._stop_lock = threading.Lock()  # orders stop() against execute's check of the latch
        self._latched: str | None = None  # why the arms are stopped until clear_stop()
        self._busy = threading.Lock()
        self._tool: str | None = None
        self.joint_names = tuple(f"{a.name}/{j}" for a in cell.arms for j in a.joints)

    # -- connection --------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self._connect()
        self._connected = True

    def disconnect(self) -> None:
        if self._connected:  # halt whatever runs; a disconnect is not an emergency stop: nothing latches
            self._stop_event.set()
            self._halt()
            self._disconnect()
        self._connected = False

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()

    def _require_connected(self) -> None:
        if not self._connected:
            raise RobotNotConnectedError(
                f"{type(self).__name__} is not connected: call connect() (or use 'with robot:') first")

    @property
    def checker(self) -> SafetyChecker:
        if self._checker is None:
            from hardware.safety.checker import SafetyChecker

            self._checker = SafetyChecker(self.cell)
        return self._checker

    # -- motion --------------------------------------------------------------------------------
    def joint_state(self) -> JointState:
        """Both arms now. Raises ``InvalidJointStateError`` for a reading that is not a
        configuration (wrong length, NaN/inf, beyond a joint limit by more than a tolerance)."""
        self._require_connected()
        q, grippers = self._read_valid()
        return JointState(self.joint_names, q, grippers, time.time())

    def _read_valid(self) -> tuple[np.ndarray, np.ndarray]:
        """``_read_joints``, validated: every reading a driver takes goes through here."""
        q, grippers = self._read_joints()
        w = self.checker.world
        problems = joint_state_problems(q, self.joint_names, w.lower, w.upper, what=f"{type(self).__name__}'s reading")
        if problems:
            raise InvalidJointStateError("; ".join(p.message for p in problems))
        return np.asarray(q, dtype=np.float64).reshape(len(self.joint_names)), grippers

    def execute(self, plan: Plan, timeout_s: float | None = None) -> ExecutionResult:
        """Run an approved plan. Raises ``UnsafePlanError`` for anything the safety checker
        did not issue (or that was altered), or a plan that does not start where the arms are,
        and ``InvalidJointStateError`` when the arms' reading is not a configuration."""
        self._require_connected()
        plan = verify_plan(plan)
        if plan.joint_names != self.joint_names:
            raise UnsafePlanError(f"the plan is for joints {plan.joint_names[:2]}..., this robot has "
                                  f"{self.joint_names[:2]}...: it was checked against another cell")
        q_now, _ = self._read_valid()
        if not np.all(np.isfinite(plan.positions)):
            raise UnsafePlanError("the plan holds a non-finite value (NaN or inf): nothing is executed")
        off = np.abs(plan.start - q_now)
        if not off.max() <= START_TOLERANCE:  # NaN fails
            j = int(np.argmax(off))
            raise UnsafePlanError(f"the plan starts {off[j]:.3f} rad away from the robot at {self.joint_names[j]} "
                                  f"(tolerance {START_TOLERANCE} rad): check again from the current state")
        if not self._busy.acquire(blocking=False):
            raise RuntimeError("the robot is already executing a plan")
        try:
            with self._stop_lock:  # a stop() from now on interrupts this plan; one before it refuses it
                if self._latched is not None:
                    return ExecutionResult(ExecutionStatus.REFUSED, f"the stop is latched ({self._latched}): "
                                           "nothing moves until it is released (clear_stop)",
                                           joint_state=self.joint_state())
                self._stop_event.clear()
            result = self._follow(plan, timeout_s)
        finally:
            self._busy.release()
        self._tool = plan.tool
        return result

    def home(self, timeout_s: float | None = None) -> ExecutionResult:
        """Go home from wherever the arms are, on a path the safety checker plans and approves."""
        self._require_connected()
        q_now, _ = self._read_valid()
        verdict = self.checker.plan_home(q_now, tool=self._tool)
        if not verdict.ok:
            return ExecutionResult(ExecutionStatus.REFUSED, verdict.summary(), joint_state=self.joint_state())
        return self.execute(verdict.plan, timeout_s)

    def stop(self, reason: str = "stop() was called") -> None:
        """Emergency stop: interrupts a running ``execute`` (from any thread), halts the arms and latches:
        nothing moves again until ``clear_stop``."""
        with self._stop_lock:
            if self._latched is None:
                self._latched = reason
            self._stop_event.set()
        if self._connected:
            self._halt()

    @property
    def stop_latched(self) -> str | None:
        """Why the arms are stopped (None: released)."""
        return self._latched

    def clear_stop(self) -> str | None:
        """A person's release of a latched stop; returns what it released (None: nothing was latched)."""
        with self._stop_lock:
            reason, self._latched = self._latched, None
        return reason

    # -- driver hooks ----------------------------------------------------------------------------
    @abstractmethod
    def _connect(self) -> None: ...

    @abstractmethod
    def _disconnect(self) -> None: ...

    @abstractmethod
    def _read_joints(self) -> tuple[np.ndarray, np.ndarray]:
        """(positions (14,), grippers (2,)) now."""

    @abstractmethod
    def _follow(self, plan: Plan, timeout_s: float | None) -> ExecutionResult:
        """Stream a verified plan to the arms; return early on ``self._stop_event``."""

    @abstractmethod
    def _halt(self) -> None:
        """Stop the arms where they are (called by ``stop``, possibly from another thread)."""


# ----------------------------------------------------------------------------------- factory
ROBOT_DRIVERS: dict[str, str] = {
    "fake": "hardware.sim.fake_robot:FakeRobot",
    "flexiv": "hardware.drivers.flexiv:FlexivRobot",
}
CAMERA_DRIVERS: dict[str, str] = {
    "fake": "hardware.sim.camera:FakeCamera",
    "realsense": "hardware.drivers.realsense:RealSenseCamera",
}


def _resolve_cell(cell: CellConfig | str | Path | None) -> CellConfig:
    return cell if isinstance(cell, CellConfig) else load_cell(cell)


def _load(registry: dict[str, str], kind: str, name: str):
    if name not in registry:
        raise CellConfigError(f"unknown {kind} driver {name!r}; known: {', '.join(sorted(registry))}")
    module, cls = registry[name].split(":")
    try:
        return getattr(importlib.import_module(module), cls)
    except MissingDriverError:
        raise
    except ImportError as exc:
        raise MissingDriverError(f"the {kind} driver {name!r} could not be imported: {exc}") from exc


def make_robot(cell: CellConfig | str | Path | None = None, driver: str | None = None, **options) -> Robot:
    """A robot for ``cell`` (a config, a cell file path, or None for the default cell) using
    ``driver`` (default: the cell's ``[robot] driver``). Options go to the driver: for
    ``fake``, ``sim`` (the SimCell it acts on), ``checker``, ``time_scale``."""
    cfg = _resolve_cell(cell)
    cls = _load(ROBOT_DRIVERS, "robot", driver or cfg.robot_driver)
    return cls(cfg, **options)


def make_camera(cell: CellConfig | str | Path | None = None, driver: str | None = None, **options) -> Camera:
    """A camera for ``cell`` using ``driver`` (default: the cell's ``[camera] driver``), with the
    cell's intrinsics and extrinsics. For ``fake``, ``sim`` is the SimCell it renders (or
    ``source``), plus FakeCamera's own options (seed, depth_noise_std, ...)."""
    cfg = _resolve_cell(cell)
    name = driver or cfg.camera.driver
    cls = _load(CAMERA_DRIVERS, "camera", name)
    if name == "fake":
        source = options.pop("sim", options.pop("source", None))
        return cls(source, cfg.camera.spec, **options)
    return cls(cfg.camera, **options)


def make_devices(cell: CellConfig | str | Path | None = None, sim=None, **options) -> tuple[Robot, Camera]:
    """The cell's robot and camera from one cell file; with the fake drivers both act on and
    see the same simulated cell ``sim``. ``options`` may hold ``robot={...}`` and ``camera={...}``."""
    cfg = _resolve_cell(cell)
    r_opts, c_opts = dict(options.get("robot", {})), dict(options.get("camera", {}))
    if cfg.robot_driver == "fake":
        r_opts.setdefault("sim", sim)
    if cfg.camera.driver == "fake":
        c_opts.setdefault("sim", sim)
    return make_robot(cfg, **r_opts), make_camera(cfg, **c_opts)
