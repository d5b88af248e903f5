"""The fake robot: the real robot's path (``RobotBase``) over the simulated cell.

``execute`` runs exactly what a real driver runs (plan verification, start check, stop
flag); instead of streaming joints to arms it advances a simulated clock along the plan and,
when the arms reach the end of the primitive's contact motion, applies the action to the
``SimCell`` (``SimCell.step``). Faults can be injected for tests of what the console does
when hardware misbehaves: a timeout, a lost connection, a driver error, a stop mid-motion.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np

from hardware.cell import CellConfig
from hardware.errors import ConfigError, InvalidActionError
from hardware.robot import ExecutionResult, ExecutionStatus, RobotBase
from hardware.safety.types import Plan
from hardware.sim.base import SimCell

if TYPE_CHECKING:
    from hardware.safety.checker import SafetyChecker

OPEN, CLOSED = 0.04, 0.0  # finger openings (m)


class FaultKind(StrEnum):
    TIMEOUT = "timeout"  # the driver never reports completion; execute times out
    CONNECTION_LOST = "connection_lost"  # the link drops; reconnect before anything else
    EXECUTION_ERROR = "execution_error"  # the driver reports a fault and halts
    STOP = "stop"  # stop() is pressed mid-motion


@dataclass(frozen=True)
class Fault:
    """A fault to inject: it strikes the next execution once its plan time passes ``at``
    (a fraction of the plan's duration, 0..1). ``message`` is what the driver would say."""

    kind: FaultKind
    at: float = 0.5
    message: str = ""


class FakeRobot(RobotBase):
    """Two simulated arms acting on ``sim`` (a ``SimCell``; None = arms only, no object).

    time_scale: wall seconds per plan second (0 = as fast as possible, still interruptible);
    control_dt: plan seconds per control tick; timeout_s default for ``execute``.
    ``executed`` lists the plans that ran (completed or not), for tests.
    """

    def __init__(self, cell: CellConfig, sim: SimCell | None = None, checker: SafetyChecker | None = None,
                 time_scale: float = 0.0, control_dt: float = 0.05, default_timeout_s: float | None = None):
        super().__init__(cell, checker)
        if time_scale < 0:
            raise ConfigError(f"time_scale must be >= 0, got {time_scale}")
        self.sim = sim
        self.time_scale = float(time_scale)
        self.control_dt = float(control_dt)
        self.default_timeout_s = default_timeout_s
        self._q = np.concatenate([np.asarray(a.home, dtype=np.float64) for a in cell.arms])
        self._grippers = np.full(len(cell.arms), OPEN)
        self._faults: list[Fault] = []
        self._bad_readings: dict[int, float] = {}
        self.executed: list[Plan] = []
        self.sim_steps: list = []

    # -- fault injection ---------------------------------------------------------------------
    def inject(self, fault: Fault) -> None:
        """Arm ``fault`` for the next execution (faults strike in the order injected)."""
        if not 0.0 <= fault.at <= 1.0:
            raise ConfigError(f"fault.at must be in [0, 1], got {fault.at}")
        self._faults.append(fault)

    def corrupt_reading(self, joint: int, value: float) -> None:
        """From now on, joint ``joint`` (0..13) reads ``value`` (a broken encoder, e.g. NaN)
        while the simulated arm stays where it is; ``clear_faults`` repairs it."""
        self._bad_readings[int(joint)] = float(value)

    def clear_faults(self) -> None:
        self._faults.clear()
        self._bad_readings.clear()

    # -- driver hooks --------------------------------------------------------------------------
    def _connect(self) -> None:
        pass

    def _disconnect(self) -> None:
        pass

    def _read_joints(self) -> tuple[np.ndarray, np.ndarray]:
        self._require_connected()
        q = self._q.copy()
        for j, v in self._bad_readings.items():
            q[j] = v
        return q, self._grippers.copy()

    def _halt(self) -> None:
        pass  # the simulated arms stop on the next tick, where _follow sees the stop flag

    def _result(self, status: ExecutionStatus, message: str, done: list[str], t: float, info: dict) -> ExecutionResult:
        js = self.joint_state() if self._connected else None
        return ExecutionResult(status, message, tuple(done), float(t), js, info)

    def _follow(self, plan: Plan, timeout_s: float | None) -> ExecutionResult:
        self.executed.append(plan)
        timeout_s = timeout_s if timeout_s is not None else self.default_timeout_s
        fault = self._faults.pop(0) if self._faults else None
        apply_at = self._primitive_time(plan)
        applied = False
        info: dict = {}
        done: list[str] = []
        seg_end = {s.label: float(plan.times[s.stop]) for s in plan.segments}
        wall0 = time.monotonic()
        duration = plan.duration
        n_ticks = max(1, int(np.ceil(duration / self.control_dt)))
        for tick in range(1, n_ticks + 1):
            t = min(duration, tick * self.control_dt)
            if self.time_scale > 0:
                self._stop_event.wait(self.control_dt * self.time_scale)  # returns early on stop()
            if self._stop_event.is_set():
                return self._result(ExecutionStatus.STOPPED, f"stopped at {t:.2f} s of {duration:.2f} s",
                                    done, t, info)
            if fault is not None and t >= fault.at * duration:
                kind = fault.kind
                if kind is FaultKind.STOP:
                    self.stop()
                    return self._result(ExecutionStatus.STOPPED, fault.message or f"stop pressed at {t:.2f} s",
                                        done, t, info)
                if kind is FaultKind.CONNECTION_LOST:
                    self._connected = False
                    return ExecutionResult(ExecutionStatus.CONNECTION_LOST,
                                           fault.message or f"connection lost at {t:.2f} s: reconnect, then home",
                                           tuple(done), t, None, info)
                if kind is FaultKind.EXECUTION_ERROR:
                    return self._result(ExecutionStatus.ERROR, fault.message or
                                        f"driver fault at {t:.2f} s (injected): arms halted", done, t, info)
                if kind is FaultKind.TIMEOUT:
                    limit = timeout_s if timeout_s is not None else duration
                    if self.time_scale > 0:
                        self._stop_event.wait(max(0.0, limit - (time.monotonic() - wall0)))
                    return self._result(ExecutionStatus.TIMEOUT, fault.message or
                                        f"no completion from the arms within {limit:.2f} s: halted at {t:.2f} s",
                                        done, t, info)
            if timeout_s is not None and time.monotonic() - wall0 > timeout_s:
                return self._result(ExecutionStatus.TIMEOUT, f"execution exceeded {timeout_s:.2f} s: halted",
                                    done, t, info)
            self._q = plan.at(t)
            for s in plan.segments:
                if s.label not in done and seg_end[s.label] <= t + 1e-9:
                    done.append(s.label)
                    for arm, state in s.gripper.items():
                        self._grippers[plan.arms.index(arm)] = CLOSED if state == "closed" else OPEN
            if not applied and apply_at is not None and t >= apply_at - 1e-9:
                applied = True
                try:
                    info = self._apply(plan)
                except InvalidActionError as exc:
                    return self._result(ExecutionStatus.ERROR, f"the simulator refused the action: {exc}",
                                        done, t, info)
        self._q = plan.end.copy()
        return self._result(ExecutionStatus.COMPLETED, "", done, duration, info)

    # -- simulation ------------------------------------------------------------------------------
    @staticmethod
    def _primitive_time(plan: Plan) -> float | None:
        """When the object has been acted on: the start of the retreat (end of the contact motion)."""
        if plan.action is None:
            return None
        for s in plan.segments:
            if s.label == "retreat":
                return float(plan.times[s.start])
        return float(plan.times[plan.segments[-1].start])

    def _apply(self, plan: Plan) -> dict:
        if self.sim is None:
            return {}
        st = self.sim.step(plan.action)  # full metrics (EMD too): they are recorded with the step
        self.sim_steps.append(st)
        return {"metrics": st.metrics.to_dict(), "sim_s": st.elapsed_s, "sim_info": st.info}
