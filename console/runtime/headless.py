"""Headless runs of the step loop on the simulated cell: for scripts, tests, data collection.

The same ``CellLoop`` as the Textual app (wired by ``console.runtime.wiring.build_cell_loop``), with the
decisions made by scripted stand-ins for the operator (``console.runtime.operators``): the simulated
cell's expert (guided mode: a0 and K auxiliary actions), its lookahead oracle (ranking mode: a0 and a
ranking of the policy's candidates), or reward-guided action selection (autonomous mode).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from console.runtime.loop import StepOutcome, session_mode
from console.runtime.operators import ChooseFn, stand_in
from console.runtime.wiring import build_cell_loop
from hardware.errors import SegmentationError
from hardware.tasks import get_task
from sessions import SessionRecorder, TrialOutcome

MAX_BLIND_TRIALS = 5  # trials in a row failing to see the object at their first step before a run gives up


@dataclass
class RunReport:
    """What a headless run did: the session and every step, per trial."""

    session: str
    task: str
    mode: str
    trials: list[list[StepOutcome]] = field(default_factory=list)
    outcomes: list[str] = field(default_factory=list)
    final_points: list[np.ndarray] = field(default_factory=list, repr=False)  # ground-truth object, per trial
    errors: list[str] = field(default_factory=list)  # perception failures that ended a trial

    def to_json(self) -> dict:
        steps = [s.to_json() | {"trial": t} for t, trial in enumerate(self.trials) for s in trial]
        return {"session": self.session, "task": self.task, "mode": self.mode, "outcomes": self.outcomes,
                "errors": self.errors, "steps": steps}


def run_headless(task: str, mode: str, store: SessionRecorder, *, steps: int | None = None, trials: int = 1,
                 seed: int = 0, proposer=None, scorer=None, method=None, n_candidates: int = 8,
                 choose: ChooseFn | None = None,
                 stop_on_success: bool = True, policy_ids: dict[str, str] | None = None,
                 on_step: Callable[[int, StepOutcome], None] | None = None, states: int | None = None,
                 record_frames: bool = False) -> RunReport:
    """Run ``trials`` trials of at most ``steps`` steps (default: the task's max) and record them.

    With ``states``, trials go on (new seeds) until that many steps are recorded, the last trial
    cut short if needed (outcome ``cut_short``, as for any trial that ``steps`` ends before the task's
    step limit): data collection is sized in states, as in the paper. A segmentation failure
    (the object cannot be found in the frame) ends its trial as ``failed``, logged as a
    ``perception_failed`` event with the segmenter's message; the run goes on with the next trial. An
    emergency stop (e.g. an invalid joint reading) ends its trial as ``stopped`` and the run."""
    spec = get_task(task)
    choose = choose or stand_in(session_mode(mode))
    setup = build_cell_loop(spec, store, mode, seed=seed, proposer=proposer, scorer=scorer, method=method,
                            n_candidates=n_candidates, policy_ids=policy_ids, record_frames=record_frames)
    loop = setup.loop
    report = RunReport(loop.session_id, spec.name, str(mode))
    rng = np.random.default_rng(seed + 7919)
    try:
        t, recorded, blind = 0, 0, 0
        while (t < trials) if states is None else (recorded < states):
            trial_seed = seed + t
            if t:
                loop.reset_trial(trial_seed)
            else:
                loop.start_trial(seed=trial_seed, initial_metrics=setup.sim.metrics())
            outcome = None
            for _ in range(spec.max_steps if steps is None else steps):
                if states is not None and recorded >= states:
                    break
                try:
                    observed = loop.observe()
                except SegmentationError as exc:  # the object cannot be seen: end this trial, keep the rest
                    loop.store.log_event(loop.session_id, "perception_failed", {"error": str(exc)}, trial=loop.trial)
                    report.errors.append(f"trial {t} step {loop.step_index}: {exc}")
                    blind = blind + 1 if loop.step_index == 0 else 0
                    if blind >= MAX_BLIND_TRIALS:
                        raise SegmentationError(f"{blind} trials in a row could not see the object at their first "
                                                f"step; the last: {exc}") from exc
                    outcome = TrialOutcome.FAILED
                    break
                proposal = loop.propose(observed.cloud, seed=int(rng.integers(2**31)))
                choice = choose(setup, observed, proposal, rng)
                result = loop.finish_step(observed, proposal, choice)
                recorded += 1
                if on_step:
                    on_step(t, result)
                if result.stopped:
                    outcome = TrialOutcome.STOPPED
                    break
                if choice.decision.kind.value == "done":
                    outcome = TrialOutcome.DONE
                    break
                if stop_on_success and loop.is_success(result.metrics):
                    outcome = TrialOutcome.SUCCESS
                    break
            if outcome is None:  # out of steps: the task's limit, or the run's own budget before it
                outcome = TrialOutcome.MAX_STEPS if loop.step_index >= spec.max_steps else TrialOutcome.CUT_SHORT
            loop.end_trial(outcome)
            report.final_points.append(np.array(setup.sim.obj.object_points(), dtype=np.float32, copy=True))
            report.trials.append(list(loop.history))
            report.outcomes.append(str(outcome))
            t += 1
            if loop.halted is not None:  # an emergency stop: no further trial without a person
                report.errors.append(f"trial {t - 1}: emergency stop: {loop.halted}")
                break
    finally:
        setup.close()
    return report


def default_out(path: Path | None, name: str) -> Path:
    return path if path is not None else Path("runs") / name
