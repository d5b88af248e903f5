"""The step loop: capture → segment → propose → score → decide → check → execute → record.

One implementation for every front end. The Textual app calls the phases from workers and
lets a person decide; ``run_headless`` calls the same phases and lets a scripted operator
(the simulated cell's expert or lookahead oracle) or the autonomous selector decide. The
only way an action reaches the robot is ``CellLoop.execute(verdict)`` with an ok verdict from
``CellLoop.check`` (and the robot re-verifies the sealed plan itself).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from hardware.annotation import RankingAnnotation
from hardware.cloud import PointCloud, RGBDFrame
from hardware.errors import InvalidJointStateError, UsageError
from hardware.metrics import Metrics
from hardware.primitives import Action
from hardware.robot import ExecutionResult, ExecutionStatus, Robot
from hardware.safety.types import Verdict
from hardware.segmentation import Segmenter
from hardware.tasks import TaskSpec
from sessions import (
    Decision,
    ExecutionRecord,
    Observation,
    SafetyRecord,
    SessionMode,
    Stage1Annotation,
    StepRecord,
    TargetSource,
    TrialOutcome,
    TrialRecorder,
)

log = logging.getLogger(__name__)


class Proposer(Protocol):
    """Proposes N candidate actions for a cloud (the SL policy's ``propose``)."""

    def propose(self, cloud: PointCloud, n: int = 8, seed: int | None = None) -> Any: ...


class Scorer(Protocol):
    """Scores candidates for a cloud; ``identity`` names the scorer in records."""

    identity: str

    def score(self, cloud: PointCloud, candidates: np.ndarray) -> np.ndarray: ...


class MethodLike(Protocol):
    """A method of the paper by name (``policy.methods.Method``): proposes, scores and orders in one call,
    reusing the proposer's encoding of the cloud for the scorer."""

    name: str
    scorer: Any

    def propose_and_score(self, cloud: PointCloud, n: int = 8, seed: int | None = None) -> Any: ...


@dataclass(frozen=True)
class Observed:
    """One capture and its segmentation. cloud: the object's points (world frame)."""

    frame: RGBDFrame
    cloud: PointCloud
    timings: dict[str, float]


@dataclass(frozen=True)
class Proposal:
    """The N candidates of a step and their rewards (None without a scorer), best first in ``order``."""

    candidates: tuple[Action, ...]
    rewards: tuple[float, ...] | None
    scorer: str | None
    order: tuple[int, ...]
    timings: dict[str, float]
    method: str | None = None
    seed: int | None = None


@dataclass(frozen=True)
class Choice:
    """What the operator (or the selector) decided for a step.

    decision: approved / selected i / overridden / skipped / done.
    action: the action to execute (None for skip and done).
    stage1: a0 and auxiliary actions (guided mode); ranking: the stage-2 judgement (ranking mode).
    fallbacks: candidate indices to try in order if ``action`` fails the safety check (RAS).
    checks: safety checks already made at this state while deciding (the console's check of every
        candidate), recorded with the step ahead of the decision's own checks.
    """

    decision: Decision
    action: Action | None = None
    stage1: Stage1Annotation | None = None
    ranking: RankingAnnotation | None = None
    fallbacks: tuple[int, ...] = ()
    checks: tuple[SafetyRecord, ...] = ()


@dataclass(frozen=True)
class StepOutcome:
    """What one step did, as recorded. verdicts: the decision's own checks (the record adds the
    ``Choice.checks`` made before it)."""

    index: int
    decision: Decision
    chosen: int | None
    action: Action | None
    verdicts: tuple[SafetyRecord, ...]
    execution: ExecutionResult | None
    metrics: Metrics | None
    timings: dict[str, float]
    rewards: tuple[float, ...] | None = None

    @property
    def executed(self) -> bool:
        return self.execution is not None and self.execution.ok

    @property
    def stopped(self) -> bool:
        return self.execution is not None and self.execution.status is ExecutionStatus.STOPPED

    def to_json(self) -> dict:
        verdict = None
        if self.verdicts:
            v = self.verdicts[-1]
            verdict = {"ok": v.ok, "reasons": list(v.reasons), "candidate": v.candidate}
        return {
            "index": self.index,
            "decision": self.decision.kind.value,
            "chosen": self.chosen,
            "action": self.action.to_dict() if self.action is not None else None,
            "rewards": list(self.rewards) if self.rewards is not None else None,
            "verdict": verdict,
            "execution": self.execution.status.value if self.execution is not None else None,
            "metrics": self.metrics.to_dict() if self.metrics is not None else None,
            "timings": self.timings,
        }


@dataclass
class CellLoop:
    """One session at the cell: devices, perception, policy, safety and the store.

    metrics_fn: computes the state's metrics after an execution when the robot does not report
    them (a real cell scores the new segmented cloud against its captured target).
    record_frames: also store the raw RGB-D frame with each step (about 1 MB a step at 640 x 480;
    the segmented cloud, which training reads, is always stored).
    halted: why the robot was last emergency-stopped (None: it was not); scripted front ends end
    their run on it, since going on after an emergency stop is a person's decision.
    reset_cell: the reset phase between trials: re-draws the cell's seeded initial state and returns
    its metrics (the simulated cell); None where a person resets the object (a real cell).

    A trial that ends after a step ran the robot gets a final observation (``end_trial``): each step's
    record holds the cloud before it, so the state after the last one would otherwise be lost. It is the
    newest observation since the robot last moved when there is one (``metrics_fn``'s, or the next step's
    on a trial that the operator then ends), else one more capture.
    """

    task: TaskSpec
    store: TrialRecorder  # all the loop writes: trials, steps, events
    session_id: str
    robot: Robot
    camera: Any
    segmenter: Segmenter
    checker: Any
    proposer: Proposer | None = None
    scorer: Scorer | None = None
    method: MethodLike | None = None
    n_candidates: int = 8
    seed: int = 0
    metrics_fn: Callable[[PointCloud], Metrics] | None = None
    record_frames: bool = False
    reset_cell: Callable[[int], Metrics | None] | None = None
    trial: int | None = None
    trial_seed: int | None = None  # the seed the open (or last) trial was started with
    step_index: int = 0
    history: list[StepOutcome] = field(default_factory=list)
    halted: str | None = None
    moved: bool = False  # a step of the open trial ran the robot: its end needs a final observation
    latest: Observed | None = None  # the newest observation since the robot last moved (None: none yet)

    @property
    def proposes(self) -> bool:
        """Whether this loop has a policy that proposes candidates (a method or a bare proposer)."""
        return self.method is not None or self.proposer is not None

    # -- trial bookkeeping -------------------------------------------------------------------
    def start_trial(self, seed: int | None = None, initial_metrics: Metrics | None = None) -> int:
        info = self.store.start_trial(self.session_id, seed=seed, initial_metrics=initial_metrics)
        self.trial, self.trial_seed, self.step_index, self.history = info.index, seed, 0, []
        self.moved, self.latest = False, None
        return info.index

    def next_trial_seed(self) -> int:
        """The seed after the last trial's (trials count up from ``seed``, as in headless runs)."""
        return (self.seed if self.trial_seed is None else self.trial_seed) + 1

    def reset_trial(self, seed: int) -> int:
        """Reset the cell to the initial state of ``seed`` (``reset_cell``) and open a trial on it."""
        metrics = self.reset_cell(seed) if self.reset_cell is not None else None
        return self.start_trial(seed=seed, initial_metrics=metrics)

    def end_trial(self, outcome: TrialOutcome | str) -> None:
        """End the open trial with ``outcome``, stored with its final observation when a step ran the robot
        (``final_observation``): one capture at most, none when the newest observation is still current."""
        if self.trial is None:
            return
        final = self.final_observation()
        self.store.end_trial(self.session_id, self.trial, outcome, final=final)
        self.moved, self.latest = False, None

    def final_observation(self) -> Observation | None:
        """The cell after the open trial's last step: None when no step of it ran the robot (its last
        step's record already holds the state); the newest observation since the robot moved, else a new
        one. A capture or segmentation failure is logged as a ``final_observation_failed`` event and the
        trial ends without one: ending it must not depend on the camera."""
        if not self.moved:
            return None
        try:
            observed = self.latest if self.latest is not None else self.observe()
            return Observation(observed.cloud, observed.frame if self.record_frames else None)
        except Exception as exc:
            log.warning("trial %s: no final observation: %s", self.trial, exc)
            self.store.log_event(self.session_id, "final_observation_failed",
                                 {"error": f"{type(exc).__name__}: {exc}"}, trial=self.trial)
            return None

    # -- phases --------------------------------------------------------------------------------
    def observe(self) -> Observed:
        """Capture and segment; a segmentation error propagates with its own clear message."""
        t0 = time.perf_counter()
        frame = self.camera.capture()
        t1 = time.perf_counter()
        seg = self.segmenter.segment(frame)
        t2 = time.perf_counter()
        self.latest = Observed(frame, seg.cloud, {"capture": t1 - t0, "segment": t2 - t1})
        return self.latest

    def propose(self, cloud: PointCloud, seed: int | None = None) -> Proposal:
        """N candidates from the method (or the proposer, scored when a scorer is set), with the order in
        which they would be tried (the method's rule; best reward first with a bare scorer)."""
        if self.method is not None:
            return self._propose_method(cloud, seed)
        if self.proposer is None:
            return Proposal((), None, None, (), {})
        t0 = time.perf_counter()
        cands = self.proposer.propose(cloud, self.n_candidates, seed=seed)
        actions = tuple(cands.actions()) if hasattr(cands, "actions") else tuple(cands)
        t1 = time.perf_counter()
        timings = {"propose": t1 - t0}
        if self.scorer is None:
            return Proposal(actions, None, None, tuple(range(len(actions))), timings)
        pts = np.stack([a.points for a in actions])
        rewards = tuple(float(r) for r in np.asarray(self.scorer.score(cloud, pts), dtype=float))
        timings["score"] = time.perf_counter() - t1
        order = tuple(int(i) for i in np.argsort(-np.asarray(rewards), kind="stable"))
        return Proposal(actions, rewards, self.scorer.identity, order, timings)

    def _propose_method(self, cloud: PointCloud, seed: int | None) -> Proposal:
        scored = self.method.propose_and_score(cloud, self.n_candidates, seed=seed)
        actions = tuple(scored.candidates.actions())
        rewards = None if scored.rewards is None else tuple(float(r) for r in np.asarray(scored.rewards, dtype=float))
        scorer = None if self.method.scorer is None else self.method.scorer.identity
        timings = {k: v / 1e3 for k, v in scored.timings_ms.items()}
        return Proposal(actions, rewards, scorer, tuple(scored.order), timings, self.method.name, scored.seed)

    def check(self, action: Action, start: np.ndarray | None = None) -> Verdict:
        """The safety verdict for ``action`` from ``start`` (default: where the arms are now,
        read through ``robot_state``, which stops the robot on an invalid reading)."""
        self.task.validate_action(action)
        return self.checker.check(action, start=self.robot_state() if start is None else start)

    def robot_state(self) -> np.ndarray:
        """The arms' joint positions (14,), validated before anything is planned from them. A
        reading that is not a configuration (the driver's own check, or the checker's: wrong
        length, NaN/inf, beyond a joint limit) stops the robot through ``emergency_stop`` and
        raises ``InvalidJointStateError``: a broken sensor must halt the cell, not be planned from."""
        try:
            q = self.robot.joint_state().positions
            problems = self.checker.joint_state_problems(q) if hasattr(self.checker, "joint_state_problems") else ()
            if problems:
                raise InvalidJointStateError("; ".join(p.message for p in problems))
        except InvalidJointStateError as exc:
            self.emergency_stop(str(exc), cause="invalid_joint_state")
            raise
        return q

    def emergency_stop(self, reason: str, cause: str = "operator") -> dict:
        """Stop the robot now (``Robot.stop``) and record it as an ``emergency_stop`` event with
        its cause and reason (and the stop's own error, if it raised one); returns that payload.
        Nothing executes again until ``clear_emergency_stop``."""
        payload = {"cause": cause, "reason": reason}
        self.halted = reason
        try:
            self.robot.stop(reason)  # latches in the robot too: nothing moves until clear_emergency_stop
        except Exception as exc:  # the event must be recorded whatever the driver does
            payload["stop_error"] = f"{type(exc).__name__}: {exc}"
        self.store.log_event(self.session_id, "emergency_stop", payload, trial=self.trial, step=self.step_index)
        return payload

    def clear_emergency_stop(self, by: str = "operator") -> str | None:
        """A person's explicit release of the emergency stop, recorded as ``emergency_stop_cleared``
        with the reason it cleared; returns that reason (None: nothing was engaged, nothing recorded)."""
        reason, self.halted = self.halted, None
        released = self.robot.clear_stop()  # the robot's own latch (a stop it reported, or ours)
        reason = reason if reason is not None else released
        if reason is not None:
            self.store.log_event(self.session_id, "emergency_stop_cleared", {"by": by, "reason": reason},
                                 trial=self.trial, step=self.step_index)
        return reason

    def execute(self, verdict: Verdict, timeout_s: float | None = None) -> ExecutionResult:
        """Run an approved plan. Refuses anything but an ok verdict, or while an emergency stop is
        engaged, before the robot is touched."""
        if not isinstance(verdict, Verdict) or not verdict.ok or verdict.plan is None:
            raise ValueError("only an ok safety verdict can be executed")
        if self.halted is not None:
            raise ValueError(f"the emergency stop is engaged ({self.halted}): clear it before executing")
        return self.robot.execute(verdict.plan, timeout_s=timeout_s)

    # -- one whole step ------------------------------------------------------------------------
    def checked_choice(self, choice: Choice, proposal: Proposal, start: np.ndarray | None = None
                       ) -> tuple[int | None, Action | None, Verdict | None, tuple[SafetyRecord, ...]]:
        """Check the chosen action, then each fallback candidate in order, until one is safe
        (all from ``start``, default: the arms' state read once, validated)."""
        start = self.robot_state() if start is None else start
        records: list[SafetyRecord] = []
        tries: list[tuple[int | None, Action]] = []
        if choice.action is not None:
            tries.append((choice.decision.candidate, choice.action))
        tries += [(i, proposal.candidates[i]) for i in choice.fallbacks if i != choice.decision.candidate]
        for idx, action in tries:
            try:
                verdict = self.check(action, start=start)
            except ValueError as exc:  # off the table / wrong primitive: refused before any planning
                records.append(SafetyRecord(ok=False, reasons=(str(exc),), candidate=idx))
                continue
            records.append(SafetyRecord.from_verdict(verdict, candidate=idx))
            if verdict.ok:
                return idx, action, verdict, tuple(records)
        return None, None, None, tuple(records)

    def finish_step(self, observed: Observed, proposal: Proposal, choice: Choice,
                    timeout_s: float | None = None,
                    on_safe: Callable[[int | None, Verdict], None] | None = None) -> StepOutcome:
        """Check (with fallbacks), execute, score and record one decided step. An invalid joint
        reading stops the robot instead (``robot_state``): the step is recorded as stopped, with
        the reading's problem as its safety refusal, and nothing is planned.

        on_safe: called with (candidate index or None, ok verdict) before that plan executes, so a
        front end can show the plan while it runs; what it raises is logged, never blocks the step."""
        if self.trial is None:
            self.start_trial(seed=self.seed)
        timings = dict(observed.timings) | dict(proposal.timings)
        chosen, action, verdict, records = None, None, None, ()
        execution: ExecutionResult | None = None
        metrics: Metrics | None = None
        decision = choice.decision
        if choice.action is not None:
            t0 = time.perf_counter()
            try:
                start = self.robot_state()
            except InvalidJointStateError as exc:
                start = None
                records = (SafetyRecord(ok=False, reasons=(str(exc),), candidate=decision.candidate),)
                execution = ExecutionResult(ExecutionStatus.STOPPED, f"emergency stop, nothing planned: {exc}")
            if start is not None:
                chosen, action, verdict, records = self.checked_choice(choice, proposal, start)
            timings["check"] = time.perf_counter() - t0
            if verdict is not None:
                if on_safe is not None:
                    try:
                        on_safe(chosen, verdict)
                    except Exception:
                        log.exception("on_safe failed; the step goes on")
                if chosen is not None and chosen != decision.candidate:
                    decision = Decision(decision.kind, candidate=chosen)  # RAS fell back to the next one
                if self.halted is not None:  # stopped while this step was being checked: nothing runs
                    execution = ExecutionResult(ExecutionStatus.STOPPED,
                                                f"emergency stop engaged ({self.halted}): not executed")
                else:
                    t1 = time.perf_counter()
                    self.moved, self.latest = True, None  # whatever the result, the object may have moved
                    execution = self.execute(verdict, timeout_s=timeout_s)
                    timings["execute"] = time.perf_counter() - t1
                    metrics = self._metrics_after(execution)
                    if execution.status is ExecutionStatus.STOPPED and self.halted is None:
                        # The robot stopped itself (its own stop button, a driver's stop): it has latched,
                        # so the loop says so too, and the same release (e) clears both.
                        self.halted = f"the robot stopped: {execution.message}"
                        self.store.log_event(self.session_id, "emergency_stop",
                                             {"cause": "robot", "reason": execution.message},
                                             trial=self.trial, step=self.step_index)
        frame = observed.frame if self.record_frames else None
        step = StepRecord(
            trial=self.trial, index=self.step_index, observation=Observation(observed.cloud, frame),
            decision=decision, candidates=proposal.candidates, rewards=proposal.rewards, scorer=proposal.scorer,
            stage1=choice.stage1, ranking=choice.ranking, safety=tuple(choice.checks) + tuple(records),
            execution=ExecutionRecord.from_result(execution) if execution is not None else None,
            metrics_after=metrics, timings=timings,
        )
        self.store.record_step(self.session_id, step)
        outcome = StepOutcome(self.step_index, decision, chosen, action, records, execution, metrics, timings,
                              proposal.rewards)
        self.history.append(outcome)
        self.step_index += 1
        return outcome

    def _metrics_after(self, result: ExecutionResult) -> Metrics | None:
        m = result.info.get("metrics") if result.info else None
        if m is not None:
            return Metrics(**m)
        if self.metrics_fn is not None and result.ok:
            return self.metrics_fn(self.observe().cloud)
        return None

    def is_success(self, metrics: Metrics | None) -> bool:
        if metrics is None:
            return False
        v = metrics.get(self.task.success_metric)
        t = self.task.success_threshold
        return v <= t if self.task.success_metric == "emd" else v >= t


def captured_target_metrics(store: TargetSource, task: TaskSpec, object_name: str | None = None
                            ) -> Callable[[PointCloud], Metrics]:
    """A ``metrics_fn`` for a real cell: score a segmented cloud against the latest target captured for
    ``object_name`` (default: the task's name) in ``store``, looked up at every call so a capture made
    during the session counts from the next step on."""
    from hardware.metrics import evaluate

    name = object_name or task.name

    def metrics(cloud: PointCloud) -> Metrics:
        target = store.latest_target(task, name)
        if target is None or target.cloud is None:
            raise UsageError(f"no target captured for object {name!r} of task {task.name!r}: capture one (key t in "
                             "the console) before metrics can be computed on a real cell")
        return evaluate(cloud.points, task, target=target.cloud.points)
    return metrics


def ras_choice(proposal: Proposal) -> Choice:
    """Autonomous RAS: the best-rewarded candidate, the others as fallbacks in reward order."""
    if not proposal.candidates:
        raise UsageError("autonomous mode needs a policy that proposes candidates")
    best, *rest = proposal.order
    return Choice(Decision.approved(best), proposal.candidates[best], fallbacks=tuple(rest))


def session_mode(name: str) -> SessionMode:
    try:
        return SessionMode(name)
    except ValueError:
        raise UsageError(f"unknown mode {name!r}; known: {', '.join(m.value for m in SessionMode)}") from None


def ranked_choice(candidates: Sequence[Action], annotation: RankingAnnotation) -> Choice:
    """Ranking mode: execute the best-ranked candidate, or a0 when a0 beats them all (or none is rankable)."""
    if annotation.ranking and not annotation.a0_better:
        i = annotation.ranking[0]
        return Choice(Decision.selected(i), candidates[i], ranking=annotation, fallbacks=annotation.ranking[1:])
    if annotation.a0 is None:
        return Choice(Decision.skipped(), ranking=annotation)
    return Choice(Decision.overridden(annotation.a0), annotation.a0, ranking=annotation)
