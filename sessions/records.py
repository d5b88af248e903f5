"""The records of a session: what the cell saw, what was proposed, what the operator decided.

Frozen dataclasses, checked once at construction so a malformed record never reaches the
store. Times are Unix seconds (UTC); actions are ``hardware.primitives.Action`` (metres, world
frame); clouds and frames are ``hardware.cloud`` types. The safety verdict and the execution
result are stored as generic records (ok flag, reasons, JSON details) so that the hardware
layer's richer types can convert into them without this package depending on their shape.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np

from hardware.annotation import RankingAnnotation
from hardware.cloud import PointCloud, RGBDFrame
from hardware.errors import InvalidCloudError
from hardware.primitives import Action, PrimitiveKind, PrimitiveParams
from sessions.errors import InvalidRecordError

if TYPE_CHECKING:  # hardware.metrics pulls in POT and torch (~2 s): imported only where needed
    from hardware.metrics import Metrics


class SessionMode(StrEnum):
    """How a session's steps were decided; values are stable identifiers on disk."""

    GUIDED = "guided"  # stage-1 collection: the operator chooses or annotates a0 (+ K auxiliary)
    RANKING = "ranking"  # stage-2 collection: the SL model proposes N, the operator ranks
    AUTONOMOUS = "autonomous"  # reward-guided action selection, the operator only watches
    EVALUATION = "evaluation"  # scripted evaluation runs of a method
    SCRIPTED = "scripted"  # the simulated cell's expert or synthetic data


class DecisionKind(StrEnum):
    """The operator's decision at a step."""

    APPROVED = "approved"  # the proposed candidate (``candidate``) was accepted as is
    SELECTED = "selected"  # the operator picked candidate ``candidate``
    OVERRIDDEN = "overridden"  # the operator gave their own ``action``
    SKIPPED = "skipped"  # nothing executed at this state
    DONE = "done"  # the operator declared the trial finished at this state


class TrialOutcome(StrEnum):
    """Why a trial ended."""

    SUCCESS = "success"
    MAX_STEPS = "max_steps"  # the task's step limit was reached without success
    CUT_SHORT = "cut_short"  # the run's own budget (fewer steps per trial, a number of states) ended it first
    DONE = "done"
    STOPPED = "stopped"
    FAILED = "failed"
    INTERRUPTED = "interrupted"  # its writer died with the trial open; marked at the store's next open
    RERECORDED = "rerecorded"  # the operator records it again from the same seed's initial state (a new trial)
    DISCARDED = "discarded"  # the operator invalidated it; kept, marked, and left out of training data


# Outcomes whose steps training data leaves out unless asked (``Selection(include_discarded=True)``).
UNUSABLE_OUTCOMES = frozenset({TrialOutcome.RERECORDED, TrialOutcome.DISCARDED})


class AnnotationKind(StrEnum):
    """The two revisable annotations of a state."""

    STAGE1 = "stage1"  # a0 and K auxiliary actions (Stage1Annotation)
    RANKING = "ranking"  # the stage-2 judgement (hardware.annotation.RankingAnnotation)


def _enum(cls, value, what: str):
    try:
        return cls(value)
    except ValueError:
        raise InvalidRecordError(f"{what} must be one of {[m.value for m in cls]}, got {value!r}") from None


def _index(value, what: str, allow_none: bool = False) -> int | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise InvalidRecordError(f"{what} must be an integer, got {value!r}")
    if value < 0:
        raise InvalidRecordError(f"{what} must be >= 0, got {value}")
    return int(value)


def check_json_dict(value, what: str) -> dict:
    """A copy of ``value`` that is plain JSON (no NaN): details must survive export and any JSON reader."""
    if not isinstance(value, Mapping):
        raise InvalidRecordError(f"{what} must be a dict, got {type(value).__name__}")
    try:
        return json.loads(json.dumps(dict(value), allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise InvalidRecordError(f"{what} must be JSON-serialisable without NaN/inf: {exc}") from None


def is_metrics(value) -> bool:
    """Whether ``value`` is a ``hardware.metrics.Metrics``, without importing that (slow) module:
    if no one imported it, nothing can be an instance of it."""
    mod = sys.modules.get("hardware.metrics")
    return mod is not None and isinstance(value, mod.Metrics)


def _check_action(value, what: str) -> Action:
    if not isinstance(value, Action):
        raise InvalidRecordError(f"{what} must be an Action, got {type(value).__name__}")
    return value


def _same_primitive(actions: list[tuple[str, Action]]) -> PrimitiveKind | None:
    kinds = {a.primitive for _, a in actions}
    if len(kinds) > 1:
        desc = ", ".join(f"{w}={a.primitive.value}" for w, a in actions)
        raise InvalidRecordError(f"a step's actions must share one primitive, got {desc}")
    return next(iter(kinds), None)


@dataclass(frozen=True, order=True)
class StepKey:
    """Where a step lives: session, trial index (from 0), step index within the trial (from 0)."""

    session_id: str
    trial: int
    index: int

    def __str__(self) -> str:
        return f"{self.session_id} trial {self.trial} step {self.index}"


@dataclass(frozen=True, eq=False)
class SessionInfo:
    """One sitting at the cell: a task, a mode, an operator and the identities that explain its data.

    primitive / params: the task's primitive and fixed parameters at recording time, so the
        session's actions decode the same even if the task's defaults change later.
    cell_hash: sha256 of the cell file the session ran with (None on a cell without one).
    policy: checkpoint identities by role, e.g. {"sl": "sha256:...", "dpo": "sha256:..."}.
    created: Unix seconds.
    """

    id: str
    task: str
    mode: SessionMode
    operator: str
    primitive: PrimitiveKind
    params: PrimitiveParams
    cell_hash: str | None
    policy: dict[str, str]
    code_version: str
    created: float
    notes: str = ""


@dataclass(frozen=True)
class FinalInfo:
    """Where a trial's final observation lives (schema version 3): the cell observed once more when the
    trial ended after a step that ran the robot, since each step's blob holds the state *before* it.

    blob: the .npz path relative to the store's root (``blobs/<session>/tTTTT-final.npz``), checked
    against ``blob_sha256`` on read; n_points: the cloud's size; has_frame: the RGB-D frame is kept too;
    created: Unix seconds (the trial's end)."""

    blob: str
    blob_sha256: str
    n_points: int
    has_frame: bool
    created: float


@dataclass(frozen=True, eq=False)
class TrialInfo:
    """One attempt at the task from an initial state. initial_metrics: the state before step 0.
    final: where the observation after its last step is (``SessionStore.load_final`` reads it); None while
    the trial is open, when no step ran the robot, or for trials ended before schema version 3."""

    session_id: str
    index: int
    seed: int | None
    started: float
    ended: float | None = None
    outcome: TrialOutcome | None = None
    initial_metrics: Metrics | None = None
    final: FinalInfo | None = None

    @property
    def is_open(self) -> bool:
        return self.ended is None


@dataclass(frozen=True, eq=False)
class Observation:
    """What the cell saw at a step: the object's cloud (world frame) and optionally the raw frame."""

    cloud: PointCloud
    frame: RGBDFrame | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.cloud, PointCloud):
            raise InvalidRecordError(f"observation cloud must be a PointCloud, got {type(self.cloud).__name__}")
        if self.cloud.is_empty:
            raise InvalidCloudError("observation cloud is empty: a step must see the object")
        if self.frame is not None and not isinstance(self.frame, RGBDFrame):
            raise InvalidRecordError(f"observation frame must be an RGBDFrame, got {type(self.frame).__name__}")


@dataclass(frozen=True, eq=False)
class Decision:
    """The operator's decision. ``candidate`` for approved/selected, ``action`` for overridden."""

    kind: DecisionKind
    candidate: int | None = None
    action: Action | None = None

    def __post_init__(self) -> None:
        kind = _enum(DecisionKind, self.kind, "decision kind")
        object.__setattr__(self, "kind", kind)
        object.__setattr__(self, "candidate", _index(self.candidate, "decision candidate", allow_none=True))
        if kind in (DecisionKind.APPROVED, DecisionKind.SELECTED):
            if self.candidate is None or self.action is not None:
                raise InvalidRecordError(f"a '{kind.value}' decision names a candidate index and no action")
        elif kind is DecisionKind.OVERRIDDEN:
            if self.action is None or self.candidate is not None:
                raise InvalidRecordError("an 'overridden' decision carries the operator's action and no candidate")
            _check_action(self.action, "overriding action")
        elif self.candidate is not None or self.action is not None:
            raise InvalidRecordError(f"a '{kind.value}' decision has neither candidate nor action")

    @classmethod
    def approved(cls, candidate: int) -> Decision:
        return cls(DecisionKind.APPROVED, candidate=candidate)

    @classmethod
    def selected(cls, candidate: int) -> Decision:
        return cls(DecisionKind.SELECTED, candidate=candidate)

    @classmethod
    def overridden(cls, action: Action) -> Decision:
        return cls(DecisionKind.OVERRIDDEN, action=action)

    @classmethod
    def skipped(cls) -> Decision:
        return cls(DecisionKind.SKIPPED)

    @classmethod
    def done(cls) -> Decision:
        return cls(DecisionKind.DONE)

    def chosen(self, candidates: tuple[Action, ...]) -> Action | None:
        """The action this decision sends to the robot (None for skipped/done)."""
        if self.kind is DecisionKind.OVERRIDDEN:
            return self.action
        if self.candidate is not None:
            return candidates[self.candidate]
        return None

    def describe(self) -> str:
        if self.candidate is not None:
            return f"{self.kind.value} {self.candidate}"
        return self.kind.value


@dataclass(frozen=True, eq=False)
class Stage1Annotation:
    """The stage-1 label of a state: the optimal action a0 and K auxiliary good actions.

    a0 may be None in a revision that only carries auxiliary actions (or retracts a0).
    """

    a0: Action | None
    auxiliary: tuple[Action, ...] = ()

    def __post_init__(self) -> None:
        if self.a0 is not None:
            _check_action(self.a0, "a0")
        aux = tuple(self.auxiliary)
        for i, a in enumerate(aux):
            _check_action(a, f"auxiliary action {i}")
        object.__setattr__(self, "auxiliary", aux)
        _same_primitive(([("a0", self.a0)] if self.a0 is not None else []) + [(f"aux{i}", a) for i, a in enumerate(aux)])

    @property
    def actions(self) -> tuple[Action, ...]:
        return ((self.a0,) if self.a0 is not None else ()) + self.auxiliary


SAFETY_SOURCES = ("decision", "check_all")


@dataclass(frozen=True)
class SafetyRecord:
    """One safety check, generic so the hardware layer's Verdict converts into it.

    candidate: which candidate was checked (None: the operator's override).
    reasons: a human-readable line per failed check (empty when ok).
    details: JSON-serialisable extras (residuals, distances, timings, plan summary).
    source: why the check was made: "decision" (the step's chosen action and its fallbacks, right
        before executing) or "check_all" (the console's check of every candidate while deciding).
    """

    ok: bool
    reasons: tuple[str, ...] = ()
    details: dict = field(default_factory=dict)
    candidate: int | None = None
    source: str = "decision"

    def __post_init__(self) -> None:
        if not isinstance(self.ok, bool):
            raise InvalidRecordError(f"safety ok must be a bool, got {self.ok!r}")
        object.__setattr__(self, "reasons", tuple(str(r) for r in self.reasons))
        object.__setattr__(self, "details", check_json_dict(self.details, "safety details"))
        object.__setattr__(self, "candidate", _index(self.candidate, "safety candidate", allow_none=True))
        if self.source not in SAFETY_SOURCES:
            raise InvalidRecordError(f"safety source must be one of {list(SAFETY_SOURCES)}, got {self.source!r}")

    @classmethod
    def from_verdict(cls, verdict, candidate: int | None = None, source: str = "decision") -> SafetyRecord:
        """Convert any verdict-like object (``ok``, ``reasons``, optional ``details``/``to_dict()``)."""
        details = getattr(verdict, "details", None)
        if details is None and hasattr(verdict, "to_dict"):
            details = {k: v for k, v in verdict.to_dict().items() if k not in ("ok", "reasons")}
        return cls(bool(verdict.ok), tuple(str(r) for r in getattr(verdict, "reasons", ())), details or {}, candidate,
                   source)


@dataclass(frozen=True)
class ExecutionRecord:
    """What the robot reported after executing (generic, like SafetyRecord).

    duration_s: wall seconds of the motion, when known.
    """

    ok: bool
    reasons: tuple[str, ...] = ()
    details: dict = field(default_factory=dict)
    duration_s: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.ok, bool):
            raise InvalidRecordError(f"execution ok must be a bool, got {self.ok!r}")
        object.__setattr__(self, "reasons", tuple(str(r) for r in self.reasons))
        object.__setattr__(self, "details", check_json_dict(self.details, "execution details"))
        if self.duration_s is not None:
            d = float(self.duration_s)
            if not math.isfinite(d) or d < 0:
                raise InvalidRecordError(f"execution duration_s must be finite and >= 0, got {self.duration_s!r}")
            object.__setattr__(self, "duration_s", d)

    @classmethod
    def from_result(cls, result) -> ExecutionRecord:
        """Convert any result-like object (``ok``, optional ``reasons``/``error``, ``details``, ``duration_s``)."""
        reasons = tuple(getattr(result, "reasons", ()) or ())
        if not reasons and getattr(result, "error", None):
            reasons = (str(result.error),)
        details = getattr(result, "details", None)
        if details is None and hasattr(result, "to_dict"):
            details = {k: v for k, v in result.to_dict().items() if k not in ("ok", "reasons", "duration_s")}
        return cls(bool(result.ok), reasons, details or {}, getattr(result, "duration_s", None))


@dataclass(frozen=True, eq=False)
class StepRecord:
    """Everything about one state of a trial.

    observation: None only when read back without loading its blob.
    candidates: the N proposed actions (the policy's (N, 2, 3) points), possibly none.
    rewards: one finite reward per candidate from ``scorer`` (e.g. "implicit:dpo@sha256:..."), or None.
    stage1 / ranking: the latest annotations (on reading) or the first revision (on recording).
    safety: every check made at this step, in order: the console's check of all candidates first, when
        the operator asked for it (source "check_all"), then the decision's (a RAS fallback checks
        several candidates); the last one is the check of what ran, when something ran.
    metrics_after: the state's metrics after the executed action.
    timings: seconds by phase, e.g. {"propose": 0.03, "score": 0.05, "check": 0.01, "execute": 4.2}.
    created: Unix seconds; None means "now" when recorded.
    """

    trial: int
    index: int
    observation: Observation | None
    decision: Decision
    candidates: tuple[Action, ...] = ()
    rewards: tuple[float, ...] | None = None
    scorer: str | None = None
    stage1: Stage1Annotation | None = None
    ranking: RankingAnnotation | None = None
    safety: tuple[SafetyRecord, ...] = ()
    execution: ExecutionRecord | None = None
    metrics_after: Metrics | None = None
    timings: dict[str, float] = field(default_factory=dict)
    created: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "trial", _index(self.trial, "trial"))
        object.__setattr__(self, "index", _index(self.index, "step index"))
        if self.observation is not None and not isinstance(self.observation, Observation):
            raise InvalidRecordError(f"observation must be an Observation, got {type(self.observation).__name__}")
        if not isinstance(self.decision, Decision):
            raise InvalidRecordError(f"decision must be a Decision, got {type(self.decision).__name__}")
        cands = tuple(self.candidates)
        for i, c in enumerate(cands):
            _check_action(c, f"candidate {i}")
        object.__setattr__(self, "candidates", cands)
        n = len(cands)
        if self.rewards is not None:
            rewards = tuple(float(r) for r in self.rewards)
            if len(rewards) != n:
                raise InvalidRecordError(f"rewards has {len(rewards)} values for {n} candidates")
            for i, r in enumerate(rewards):
                if not math.isfinite(r):
                    raise InvalidRecordError(f"reward of candidate {i} is not finite: {r!r}")
            if not self.scorer:
                raise InvalidRecordError("rewards need the scorer's identity (scorer)")
            object.__setattr__(self, "rewards", rewards)
        if self.scorer is not None and not isinstance(self.scorer, str):
            raise InvalidRecordError(f"scorer must be a string, got {self.scorer!r}")
        if self.decision.candidate is not None and self.decision.candidate >= n:
            raise InvalidRecordError(
                f"decision '{self.decision.kind.value}' names candidate {self.decision.candidate}, but there are {n} candidates"
            )
        if self.stage1 is not None and not isinstance(self.stage1, Stage1Annotation):
            raise InvalidRecordError(f"stage1 must be a Stage1Annotation, got {type(self.stage1).__name__}")
        if self.ranking is not None:
            if not isinstance(self.ranking, RankingAnnotation):
                raise InvalidRecordError(f"ranking must be a RankingAnnotation, got {type(self.ranking).__name__}")
            if self.ranking.n_candidates != n:
                raise InvalidRecordError(f"ranking judges {self.ranking.n_candidates} candidates, the step has {n}")
        safety = tuple(self.safety)
        for i, s in enumerate(safety):
            if not isinstance(s, SafetyRecord):
                raise InvalidRecordError(f"safety[{i}] must be a SafetyRecord, got {type(s).__name__}")
            if s.candidate is not None and s.candidate >= n:
                raise InvalidRecordError(f"safety[{i}] checked candidate {s.candidate}, but there are {n} candidates")
        object.__setattr__(self, "safety", safety)
        if self.execution is not None and not isinstance(self.execution, ExecutionRecord):
            raise InvalidRecordError(f"execution must be an ExecutionRecord, got {type(self.execution).__name__}")
        if self.metrics_after is not None and not is_metrics(self.metrics_after):
            raise InvalidRecordError(f"metrics_after must be a hardware.metrics.Metrics, got {type(self.metrics_after).__name__}")
        timings = {}
        for k, v in dict(self.timings).items():
            try:
                fv = float(v)
            except (TypeError, ValueError):
                raise InvalidRecordError(f"timing {k!r} must be a number of seconds, got {v!r}") from None
            if not math.isfinite(fv) or fv < 0:
                raise InvalidRecordError(f"timing {k!r} must be finite and >= 0 seconds, got {v!r}")
            timings[str(k)] = fv
        object.__setattr__(self, "timings", timings)
        if self.created is not None:
            c = float(self.created)
            if not math.isfinite(c):
                raise InvalidRecordError(f"created must be finite Unix seconds, got {self.created!r}")
            object.__setattr__(self, "created", c)
        acts = [(f"candidate {i}", c) for i, c in enumerate(cands)]
        if self.decision.action is not None:
            acts.append(("override", self.decision.action))
        if self.stage1 is not None:
            acts += [(f"stage1 {i}", a) for i, a in enumerate(self.stage1.actions)]
        if self.ranking is not None and self.ranking.a0 is not None:
            acts.append(("ranking a0", self.ranking.a0))
        _same_primitive(acts)

    @property
    def primitive(self) -> PrimitiveKind | None:
        """The primitive of the step's actions (None when it has none)."""
        acts = list(self.candidates)
        if self.decision.action is not None:
            acts.append(self.decision.action)
        if self.stage1 is not None:
            acts += self.stage1.actions
        if self.ranking is not None and self.ranking.a0 is not None:
            acts.append(self.ranking.a0)
        return acts[0].primitive if acts else None

    @property
    def executed_action(self) -> Action | None:
        """The action the decision sent to the robot (None for skipped/done)."""
        return self.decision.chosen(self.candidates)


@dataclass(frozen=True, eq=False)
class StoredStep:
    """A step as read back: its record plus where its blob is and which annotation revisions it shows.

    blob: path of the observation file relative to the store's root.
    problem: why the observation could not be loaded (only when read with ``errors``), else None.
    """

    key: StepKey
    record: StepRecord
    blob: str
    blob_sha256: str
    n_points: int
    has_frame: bool
    stage1_revision: int | None = None
    ranking_revision: int | None = None
    problem: str | None = None


@dataclass(frozen=True, eq=False)
class AnnotationRevision:
    """One version of a state's annotation; revisions count from 1 and are never overwritten.

    value: Stage1Annotation (kind stage1), RankingAnnotation (kind ranking), or None (retracted).
    """

    key: StepKey
    kind: AnnotationKind
    revision: int
    created: float
    author: str
    value: Stage1Annotation | RankingAnnotation | None


@dataclass(frozen=True)
class Event:
    """One line of a session's event log (mode changes, stops, trials, annotation revisions...)."""

    session_id: str
    id: int
    time: float
    kind: str
    trial: int | None = None
    step: int | None = None
    payload: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class TargetInfo:
    """A captured target: the segmented cloud an operator recorded as the goal shape of an object.

    A real cell scores its metrics and its success check against the latest capture for its task
    and object (the simulated cell keeps its own analytic target). id: counts from 1 per store.
    task / object: what it is the target of. session_id: the session it was captured in, if any.
    blob: the cloud's .npz path relative to the store's root. created: Unix seconds.
    cloud: the captured points (world frame, metres); None when listed without loading.
    """

    id: int
    task: str
    object: str
    created: float
    note: str
    session_id: str | None
    n_points: int
    blob: str
    blob_sha256: str
    cloud: PointCloud | None = None


@dataclass(frozen=True)
class ResumePoint:
    """Where recording continues: the next (trial, step). ``trial_open`` False means start trial ``trial``."""

    session_id: str
    trial: int
    step: int
    trial_open: bool


@dataclass(frozen=True)
class StepProblem:
    """A step whose data could not be read; the rest of the session stays readable."""

    key: StepKey
    problem: str
    path: str | None = None

    def __str__(self) -> str:
        where = f" ({self.path})" if self.path else ""
        return f"{self.key}: {self.problem}{where}"
