"""Flexiv Rizon arms through ``flexivrdk`` (install with ``pip install 'deformpam[flexiv]'``).

A thin adapter: ``RobotBase`` has already verified the plan and its start; this streams the
plan's joint samples to each arm in non-real-time joint-position mode, with the plan's own
timing, polling the stop flag between samples. Written against flexivrdk 1.x names
(``Robot``, ``Enable``, ``SwitchMode``, ``SendJointPosition``, ``states().q``, ``Stop``).
The cell file must describe these arms (their URDF and serials), not the default Pandas.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from hardware.cell import CellConfig
from hardware.errors import CellConfigError, MissingDriverError
from hardware.robot import ExecutionResult, ExecutionStatus, RobotBase
from hardware.safety.types import Plan

if TYPE_CHECKING:
    from hardware.safety.checker import SafetyChecker


def _rdk():
    try:
        import flexivrdk
    except ImportError as exc:
        raise MissingDriverError(
            "the 'flexiv' robot driver needs the Flexiv RDK Python package 'flexivrdk': "
            "pip install 'deformpam[flexiv]' (or use driver 'fake')") from exc
    return flexivrdk


class FlexivRobot(RobotBase):
    """Two Flexiv arms, one ``flexivrdk.Robot`` per cell arm (serial from the cell file)."""

    def __init__(self, cell: CellConfig, checker: SafetyChecker | None = None, enable_timeout_s: float = 10.0):
        self._rdk = _rdk()
        super().__init__(cell, checker)
        missing = [a.name for a in cell.arms if not a.serial]
        if missing:
            raise CellConfigError(f"cell file: the flexiv driver needs 'serial' for arms {missing}")
        self.enable_timeout_s = enable_timeout_s
        self._arms: list = []

    def _connect(self) -> None:
        rdk = self._rdk
        self._arms = []
        for a in self.cell.arms:
            robot = rdk.Robot(a.serial)
            if robot.fault() and not robot.ClearFault():
                raise RuntimeError(f"arm '{a.name}' ({a.serial}) has a fault that cannot be cleared")
            robot.Enable()
            t0 = time.monotonic()
            while not robot.operational():
                if time.monotonic() - t0 > self.enable_timeout_s:
                    raise TimeoutError(f"arm '{a.name}' did not become operational in {self.enable_timeout_s} s")
                time.sleep(0.1)
            robot.SwitchMode(rdk.Mode.NRT_JOINT_POSITION)
            self._arms.append(robot)

    def _disconnect(self) -> None:
        for robot in self._arms:
            robot.Stop()
        self._arms = []

    def _read_joints(self) -> tuple[np.ndarray, np.ndarray]:
        q = np.concatenate([np.asarray(r.states().q, dtype=np.float64)[:7] for r in self._arms])
        return q, np.full(len(self._arms), np.nan)  # gripper opening: not read by this adapter

    def _halt(self) -> None:
        for robot in self._arms:
            robot.Stop()

    def _follow(self, plan: Plan, timeout_s: float | None) -> ExecutionResult:
        vmax = [float(v) for v in self.checker.world.vmax[:7] * self.cell.limits.velocity_scale]
        amax = [float(self.cell.limits.acceleration)] * 7
        t0 = time.monotonic()
        done: list[str] = []
        for k in range(1, len(plan.times)):
            if self._stop_event.is_set():
                return ExecutionResult(ExecutionStatus.STOPPED, "stopped", tuple(done), float(plan.times[k - 1]))
            if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                self._halt()
                return ExecutionResult(ExecutionStatus.TIMEOUT, f"exceeded {timeout_s} s", tuple(done),
                                       float(plan.times[k - 1]))
            for i, robot in enumerate(self._arms):
                if robot.fault():
                    self._halt()
                    return ExecutionResult(ExecutionStatus.ERROR, f"arm '{self.cell.arms[i].name}' reported a fault",
                                           tuple(done), float(plan.times[k - 1]))
                q = [float(v) for v in plan.positions[k, 7 * i:7 * i + 7]]
                robot.SendJointPosition(q, [0.0] * 7, [0.0] * 7, vmax, amax)
            wait = t0 + float(plan.times[k]) - time.monotonic()
            if wait > 0 and self._stop_event.wait(wait):
                continue
            done += [s.label for s in plan.segments if s.stop == k]
        return ExecutionResult(ExecutionStatus.COMPLETED, "", tuple(done), plan.duration, self.joint_state())
