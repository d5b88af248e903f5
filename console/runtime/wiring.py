"""The cell wiring: devices from the cell file, segmenter, safety checker, proposer/scorer or method and a
new session, assembled into a ``CellLoop``. The composition root of every front end (the Textual
console, headless runs, the pipeline, the benchmarks); on the simulated cell the devices are the fake
robot and camera, built by the same factory as real drivers."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from console.runtime.loop import CellLoop, session_mode
from hardware.cell import CellConfig, load_cell
from hardware.robot import make_devices
from hardware.safety.checker import SafetyChecker
from hardware.segmentation import Open3DSegmenter
from hardware.sim.base import SimCell
from hardware.sim.registry import make_cell
from hardware.tasks import TaskSpec, get_task
from sessions import SessionMode, SessionRecorder

if TYPE_CHECKING:
    from hardware.metrics import Metrics


@dataclass
class SimSetup:
    """A simulated cell wired like a real one: the loop, and the SimCell behind the fake devices."""

    loop: CellLoop
    sim: SimCell

    def close(self) -> None:
        for dev in (self.loop.robot, self.loop.camera):
            if dev.is_connected:
                dev.disconnect()


def build_cell_loop(task: TaskSpec | str, store: SessionRecorder, mode: SessionMode | str, *, seed: int = 0,
                    proposer=None, scorer=None, method=None, n_candidates: int = 8, operator: str = "scripted",
                    cell: CellConfig | None = None, policy_ids: dict[str, str] | None = None,
                    record_frames: bool = False) -> SimSetup:
    """Devices from the cell file (fake drivers on ``sim``), segmenter, checker and a new session.
    ``method`` (a ``policy.methods.Method``) replaces ``proposer`` + ``scorer`` when given; its
    checkpoint identities are recorded as the session's policy. ``record_frames``: store each step's
    RGB-D frame too (``CellLoop.record_frames``)."""
    task = get_task(task) if isinstance(task, str) else task
    cell = cell or load_cell()
    sim = make_cell(task.name, seed)
    checker = SafetyChecker(cell, task)
    robot, camera = make_devices(cell, sim=sim, robot={"checker": checker}, camera={"seed": seed})
    robot.connect()
    camera.connect()
    policy = dict(policy_ids or {})
    if method is not None:
        policy = {"method": method.name} | dict(getattr(method, "identities", {})) | policy
    info = store.create_session(task, session_mode(str(mode)), operator, policy=policy)

    def reset_cell(trial_seed: int) -> Metrics:  # the simulated cell's reset phase: a new seeded object
        sim.reset(trial_seed)
        return sim.metrics()

    loop = CellLoop(task, store, info.id, robot, camera, Open3DSegmenter(task, cell), checker,
                    proposer=proposer, scorer=scorer, method=method, n_candidates=n_candidates, seed=seed,
                    reset_cell=reset_cell, record_frames=record_frames)
    return SimSetup(loop, sim)
