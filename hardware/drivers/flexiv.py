"""Flexiv arms through ``flexivrdk`` 2.1 (install with ``pip install 'deformpam[flexiv]'`` on Python 3.10
or 3.12: flexivrdk has no wheel for 3.11; docs/HARDWARE.md).

A thin adapter: ``RobotBase`` has already verified the plan and its start; this streams the
plan's joint samples to each arm in non-real-time joint-position mode, with the plan's own
timing, polling the stop flag between samples. Each cell arm is one single-arm robot (its serial
in the cell file), whose arm is the joint group ``ARM_1``. The flexivrdk 2.1 calls it makes, and
only those: ``Robot(serial)``, ``fault()``, ``ClearFault()``, ``ServoOn()``, ``operational()``,
``SwitchMode(Mode.NRT_JOINT_POSITION)``, ``states()[JointGroup.ARM_1].q``, ``connected()``,
``SendJointPosition({JointGroup.ARM_1: NrtJointPositionCmd(q, dq, dq_max, ddq_max)})``, ``Stop()``
(pinned by tests/hardware/drivers/test_flexiv.py against a recorded spec of the 2.1 API; never run on
an arm from this repository). The cell file must describe these arms (their URDF and serials), not the
default Pandas.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING

import numpy as np

from hardware.cell import CellConfig
from hardware.errors import CellConfigError, MissingDriverError
from hardware.robot import ExecutionResult, ExecutionStatus, RobotBase
from hardware.safety.types import Plan

if TYPE_CHECKING:
    from hardware.safety.checker import SafetyChecker

log = logging.getLogger(__name__)


def _rdk():
    try:
        import flexivrdk
    except ImportError as exc:
        raise MissingDriverError(
            "the 'flexiv' robot driver needs the Flexiv RDK Python package 'flexivrdk': "
            "pip install 'deformpam[flexiv]' (or use driver 'fake')") from exc
    return flexivrdk


class FlexivRobot(RobotBase):
    """Two Flexiv arms, one ``flexivrdk.Robot`` per cell arm (serial from the cell file).
    ``enable_timeout_s``: how long an arm may take to become operational after ``ServoOn``."""

    def __init__(self, cell: CellConfig, checker: SafetyChecker | None = None, enable_timeout_s: float = 10.0):
        self._rdk = _rdk()
        super().__init__(cell, checker)
        missing = [a.name for a in cell.arms if not a.serial]
        if missing:
            raise CellConfigError(f"cell file: the flexiv driver needs 'serial' for arms {missing}")
        self.enable_timeout_s = enable_timeout_s
        self._arms: list = []

    def _connect(self) -> None:
        self._arms = []
        try:
            for a in self.cell.arms:
                self._arms.append(self._connect_arm(a))
        except BaseException:
            self._halt_quietly()  # the arms already servoed on are stopped again
            self._arms = []
            raise

    def _connect_arm(self, a):
        rdk = self._rdk
        robot = rdk.Robot(a.serial)
        if robot.fault() and not robot.ClearFault():
            raise RuntimeError(f"arm '{a.name}' ({a.serial}) has a fault that cannot be cleared")
        robot.ServoOn()  # flexivrdk 2.1's name for 2.0's Enable()
        t0 = time.monotonic()
        while not robot.operational():
            if time.monotonic() - t0 > self.enable_timeout_s:
                raise TimeoutError(f"arm '{a.name}' ({a.serial}) did not become operational within "
                                   f"{self.enable_timeout_s} s of ServoOn: check its E-stop, the enabling "
                                   "device and that the controller is in Auto (Remote) mode")
            time.sleep(0.1)
        robot.SwitchMode(rdk.Mode.NRT_JOINT_POSITION)
        return robot

    def _disconnect(self) -> None:
        self._arms = []  # RobotBase.disconnect has stopped them; the RDK disconnects as each Robot is dropped

    def _read_joints(self) -> tuple[np.ndarray, np.ndarray]:
        group = self._rdk.JointGroup.ARM_1  # the only arm of a single-arm robot
        qs = []
        for a, robot in zip(self.cell.arms, self._arms, strict=False):
            states = robot.states()
            if group not in states:
                raise RuntimeError(f"arm '{a.name}' ({a.serial}) reports no joint group ARM_1 (it has "
                                   f"{sorted(str(g) for g in states)}): is it a single-arm robot?")
            qs.append(np.asarray(states[group].q, dtype=np.float64))
        return np.concatenate(qs), np.full(len(self._arms), np.nan)  # gripper opening: not read by this adapter

    def _halt(self) -> None:
        problems = []
        for a, robot in zip(self.cell.arms, self._arms, strict=False):
            try:  # every arm is told, whatever one of them answers
                robot.Stop()
            except RuntimeError as exc:
                problems.append(f"arm '{a.name}' ({a.serial}): {exc}")
        if problems:
            raise RuntimeError("Stop() failed: " + "; ".join(problems))

    def _halt_quietly(self) -> None:
        """Halt from inside ``_follow``: a failed Stop() is logged, the result still says what happened."""
        try:
            self._halt()
        except RuntimeError as exc:
            log.error("%s", exc)

    def _follow(self, plan: Plan, timeout_s: float | None) -> ExecutionResult:
        rdk, group = self._rdk, self._rdk.JointGroup.ARM_1
        vmax = [float(v) for v in self.checker.world.vmax[:7] * self.cell.limits.velocity_scale]
        amax = [float(self.cell.limits.acceleration)] * 7
        t0 = time.monotonic()
        done: list[str] = []
        for k in range(1, len(plan.times)):
            if self._stop_event.is_set():
                return ExecutionResult(ExecutionStatus.STOPPED, "stopped", tuple(done), float(plan.times[k - 1]))
            if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                self._halt_quietly()
                return ExecutionResult(ExecutionStatus.TIMEOUT, f"exceeded {timeout_s} s", tuple(done),
                                       float(plan.times[k - 1]))
            for i, robot in enumerate(self._arms):
                arm = self.cell.arms[i]
                if not robot.connected():
                    self._halt_quietly()
                    self._connected = False
                    return ExecutionResult(ExecutionStatus.CONNECTION_LOST,
                                           f"arm '{arm.name}' ({arm.serial}) lost its connection: connect again, "
                                           "then home", tuple(done), float(plan.times[k - 1]))
                if robot.fault():
                    self._halt_quietly()
                    return ExecutionResult(ExecutionStatus.ERROR, f"arm '{arm.name}' ({arm.serial}) reported a fault",
                                           tuple(done), float(plan.times[k - 1]))
                q = [float(v) for v in plan.positions[k, 7 * i:7 * i + 7]]
                cmd = rdk.NrtJointPositionCmd(q, [0.0] * 7, vmax, amax)
                robot.SendJointPosition({group: cmd})
            wait = t0 + float(plan.times[k]) - time.monotonic()
            if wait > 0 and self._stop_event.wait(wait):
                continue
            done += [s.label for s in plan.segments if s.stop == k]
        return ExecutionResult(ExecutionStatus.COMPLETED, "", tuple(done), plan.duration, self.joint_state())
