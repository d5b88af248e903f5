"""The recording of trials and steps, and reading them back: the ``trials``, ``trial_finals`` and
``steps`` tables and the observation blobs they refer to.

Write protocol (decision 0024): a step's blob (and a trial's final observation) is written to a
temporary name, fsynced and renamed inside the transaction that inserts its row, before it commits,
so a killed writer leaves at most an unreferenced file. Writing claims the session's lock first.
"""

from __future__ import annotations

import dataclasses
import json
import sqlite3
import time
from collections.abc import Iterator

from hardware.files import atomic_write, ensure_dir
from sessions import codec
from sessions.blobs import sweep_temp_files
from sessions.errors import (
    BlobError,
    CorruptRecordError,
    DuplicateError,
    InvalidRecordError,
    UnknownSessionError,
)
from sessions.protocols import SessionLookup
from sessions.records import (
    AnnotationKind,
    FinalInfo,
    Observation,
    ResumePoint,
    SessionInfo,
    StepKey,
    StepProblem,
    StepRecord,
    StoredStep,
    TrialInfo,
    TrialOutcome,
    is_metrics,
)
from sessions.store.annotations import annotation_to_json
from sessions.store.catalog import check_primitive
from sessions.store.core import StoreCore
from sessions.store.journal import append_event

# A trial's row with its final observation's (NULLs without one); the first six columns are the trial's.
_TRIAL_SELECT = (
    "SELECT t.idx, t.seed, t.started, t.ended, t.outcome, t.initial_metrics_json, "
    "f.blob, f.blob_sha256, f.n_points, f.has_frame, f.created FROM trials t "
    "LEFT JOIN trial_finals f ON f.session_id = t.session_id AND f.trial = t.idx"
)
_STEP_COLS = "trial, idx, created, blob, blob_sha256, n_points, has_frame, fields_json"
ENDED = 3  # the column of ``trial_row`` that is NULL while the trial is open


def trial_row(c: sqlite3.Connection, session_id: str, trial: int) -> tuple | None:
    """A trial's row (``_TRIAL_SELECT``'s columns), None when the session has no such trial."""
    return c.execute(f"{_TRIAL_SELECT} WHERE t.session_id = ? AND t.idx = ?", (session_id, trial)).fetchone()


def _trial_from_row(sid: str, row: tuple) -> TrialInfo:
    idx, seed, started, ended, outcome, m, blob, digest, n_points, has_frame, created = row
    try:
        final = None if blob is None else FinalInfo(blob, digest, int(n_points), bool(has_frame), float(created))
        return TrialInfo(sid, int(idx), seed, float(started), ended, TrialOutcome(outcome) if outcome else None,
                         codec.metrics_from_json(json.loads(m)) if m else None, final)
    except (ValueError, TypeError, KeyError) as exc:
        raise CorruptRecordError(f"session {sid} trial {idx}: its record does not decode ({exc})") from None


def _final_bytes(final) -> bytes:
    if not isinstance(final, Observation):
        raise InvalidRecordError(f"a trial's final observation is an Observation, got {type(final).__name__}")
    return codec.npz_bytes(codec.observation_arrays(final))


class Recording:
    """``store.recording``: trials opened and ended (with their final observations), steps recorded in
    order, and both read back."""

    def __init__(self, core: StoreCore, sessions: SessionLookup):
        self._core = core
        self._sessions = sessions

    # --- trials ------------------------------------------------------------------------------------

    def start_trial(self, session_id: str, *, seed: int | None = None, initial_metrics=None,
                    started: float | None = None) -> TrialInfo:
        """Open the next trial; the previous one must be ended first."""
        self._sessions.get_session(session_id)
        if initial_metrics is not None and not is_metrics(initial_metrics):
            raise InvalidRecordError(f"initial_metrics must be a hardware.metrics.Metrics, got {type(initial_metrics).__name__}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise InvalidRecordError(f"trial seed must be an integer, got {seed!r}")
        started = time.time() if started is None else float(started)
        self._core.claim(session_id)
        with self._core.tx() as c:
            last = c.execute("SELECT idx, ended FROM trials WHERE session_id = ? ORDER BY idx DESC LIMIT 1",
                             (session_id,)).fetchone()
            if last is not None and last[1] is None:
                raise InvalidRecordError(f"trial {last[0]} of session {session_id} is still open: end it before starting another")
            idx = 0 if last is None else last[0] + 1
            c.execute(
                "INSERT INTO trials (session_id, idx, seed, started, initial_metrics_json) VALUES (?, ?, ?, ?, ?)",
                (session_id, idx, seed, started,
                 None if initial_metrics is None else codec.dumps(codec.metrics_to_json(initial_metrics))),
            )
            append_event(c, session_id, started, "trial_started", {"seed": seed}, trial=idx)
        return TrialInfo(session_id, idx, seed, started, initial_metrics=initial_metrics)

    def end_trial(self, session_id: str, trial: int, outcome: TrialOutcome | str, ended: float | None = None,
                  final: Observation | None = None) -> TrialInfo:
        """End an open trial with its outcome. ``final``: the observation of the cell after the trial's last
        step (an ``Observation``), stored as the trial's final observation blob: written (temporary name,
        fsync, rename) inside the transaction that ends the trial, so the end and its final commit together
        and a crash leaves at most an unreferenced file (removed when the trial is recovered)."""
        try:
            outcome = TrialOutcome(outcome)
        except ValueError:
            raise InvalidRecordError(f"outcome must be one of {[o.value for o in TrialOutcome]}, got {outcome!r}") from None
        ended = time.time() if ended is None else float(ended)
        self._sessions.get_session(session_id)
        data = None if final is None else _final_bytes(final)
        self._core.claim(session_id)
        with self._core.tx() as c:
            row = trial_row(c, session_id, trial)
            if row is None:
                raise UnknownSessionError(f"session {session_id!r} has no trial {trial}")
            if row[ENDED] is not None:
                raise DuplicateError(f"trial {trial} of session {session_id} already ended ({row[4]})")
            if final is not None:
                self._write_final(c, session_id, trial, final, data, ended)
            c.execute("UPDATE trials SET ended = ?, outcome = ? WHERE session_id = ? AND idx = ?",
                      (ended, outcome.value, session_id, trial))
            append_event(c, session_id, ended, "trial_ended", {"outcome": outcome.value}, trial=trial)
            row = trial_row(c, session_id, trial)
        self._core.release(session_id)  # no open trial left to protect; the next start_trial claims again
        return _trial_from_row(session_id, row)

    def record_final(self, session_id: str, trial: int, final: Observation,
                     created: float | None = None) -> TrialInfo:
        """Add the final observation of an ended trial that has none (an import of a trial whose end is
        already in the store); a trial still open takes it from ``end_trial``, and one that has a final
        keeps it (``DuplicateError``)."""
        info = self._sessions.get_session(session_id)
        data = _final_bytes(final)
        with self._core.tx() as c:
            row = trial_row(c, session_id, trial)
            if row is None:
                raise UnknownSessionError(f"session {session_id!r} has no trial {trial}")
            if row[ENDED] is None:
                raise InvalidRecordError(f"trial {trial} of session {session_id} is open: its final observation "
                                         "is recorded when it ends (end_trial(..., final=...))")
            if row[6] is not None:
                raise DuplicateError(f"trial {trial} of session {session_id} already has a final observation")
            self._write_final(c, info.id, trial, final, data, float(row[ENDED]) if created is None else float(created))
            row = trial_row(c, session_id, trial)
        return _trial_from_row(session_id, row)

    def _write_final(self, c: sqlite3.Connection, sid: str, trial: int, final: Observation, data: bytes,
                     created: float) -> None:
        """Inside the caller's transaction: the blob written durably, then its row (committed with the caller's)."""
        rel = self._core.final_rel(sid, trial)
        path = self._core.root / rel
        ensure_dir(path.parent)
        atomic_write(path, data)
        c.execute("INSERT INTO trial_finals (session_id, trial, created, blob, blob_sha256, n_points, has_frame) "
                  "VALUES (?, ?, ?, ?, ?, ?, ?)",
                  (sid, trial, created, rel, codec.sha256(data), len(final.cloud), int(final.frame is not None)))

    def load_final(self, trial: TrialInfo) -> Observation | None:
        """A trial's final observation (None when it has none); a missing or damaged blob raises an error
        naming the trial."""
        if trial.final is None:
            return None
        where = f"session {trial.session_id} trial {trial.index} final observation"
        return self._core.read_observation(trial.final.blob, trial.final.blob_sha256, where, "blob holds")

    def trials(self, session_id: str) -> list[TrialInfo]:
        self._sessions.get_session(session_id)
        rows = self._core.query(f"{_TRIAL_SELECT} WHERE t.session_id = ? ORDER BY t.idx", (session_id,))
        return [_trial_from_row(session_id, r) for r in rows]

    def resume(self, session_id: str) -> ResumePoint:
        """The next step to record: continue the open trial, or start the next one. Sweeps crash leftovers."""
        self._sessions.get_session(session_id)
        sweep_temp_files(self._core.blob_dir(session_id))
        last = self._core.query_one("SELECT idx, ended FROM trials WHERE session_id = ? ORDER BY idx DESC LIMIT 1",
                                    (session_id,))
        if last is None:
            return ResumePoint(session_id, 0, 0, False)
        if last[1] is not None:
            return ResumePoint(session_id, last[0] + 1, 0, False)
        n = self._core.query_one("SELECT COUNT(*) FROM steps WHERE session_id = ? AND trial = ?",
                                 (session_id, last[0]))[0]
        return ResumePoint(session_id, last[0], n, True)

    # --- steps -------------------------------------------------------------------------------------

    def record_step(self, session_id: str, step: StepRecord) -> StepKey:
        """Store one step: blob first (temp, fsync, rename), then one transaction with its row and annotations.

        Steps are recorded in order: index must be the trial's next one, and the trial must be open.
        """
        if not isinstance(step, StepRecord):
            raise InvalidRecordError(f"record_step takes a StepRecord, got {type(step).__name__}")
        if step.observation is None:
            raise InvalidRecordError("a step is recorded with its observation (got observation=None)")
        info = self._sessions.get_session(session_id)
        check_primitive(info, step.primitive, f"step {step.index} of trial {step.trial}")
        data = codec.npz_bytes(codec.observation_arrays(step.observation))
        digest = codec.sha256(data)
        created = time.time() if step.created is None else step.created
        fields = codec.step_fields_to_json(step)
        fields["created"] = created
        rel = self._core.blob_rel(session_id, step.trial, step.index)
        key = StepKey(session_id, step.trial, step.index)
        self._core.claim(session_id)
        with self._core.tx() as c:
            row = trial_row(c, session_id, step.trial)
            if row is None:
                raise UnknownSessionError(f"session {session_id} has no trial {step.trial}: start it first")
            if row[ENDED] is not None:
                raise InvalidRecordError(f"trial {step.trial} of session {session_id} has ended ({row[4]}); start a new trial")
            n = c.execute("SELECT COUNT(*) FROM steps WHERE session_id = ? AND trial = ?", (session_id, step.trial)).fetchone()[0]
            if step.index < n:
                raise DuplicateError(f"{key} is already recorded (the trial has {n} steps)")
            if step.index > n:
                raise InvalidRecordError(f"{key} would leave a gap: the trial has {n} steps, the next index is {n}")
            blob_path = self._core.root / rel
            ensure_dir(blob_path.parent)
            atomic_write(blob_path, data)
            c.execute(
                "INSERT INTO steps (session_id, trial, idx, created, blob, blob_sha256, n_points, has_frame, fields_json, "
                "decision, n_candidates) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (session_id, step.trial, step.index, created, rel, digest, len(step.observation.cloud),
                 int(step.observation.frame is not None), codec.dumps(fields), step.decision.kind.value,
                 len(step.candidates)),
            )
            for kind, value in ((AnnotationKind.STAGE1, step.stage1), (AnnotationKind.RANKING, step.ranking)):
                if value is not None:
                    c.execute(
                        "INSERT INTO annotations (session_id, trial, step, kind, revision, created, author, value_json) "
                        "VALUES (?, ?, ?, ?, 1, ?, ?, ?)",
                        (session_id, step.trial, step.index, kind.value, created, info.operator,
                         codec.dumps(annotation_to_json(kind, value))),
                    )
        return key

    def _latest_annotations(self, sid: str, trial: int | None = None, index: int | None = None) -> dict:
        sql = "SELECT trial, step, kind, revision, value_json FROM annotations WHERE session_id = ?"
        args: list = [sid]
        if trial is not None:
            sql += " AND trial = ?"
            args.append(trial)
        if index is not None:
            sql += " AND step = ?"
            args.append(index)
        latest: dict = {}
        for t, s, kind, rev, value in self._core.query(sql + " ORDER BY revision", tuple(args)):
            latest[(t, s, kind)] = (rev, value)
        return latest

    def _decode_step(self, info: SessionInfo, row: tuple, latest: dict, load: bool,
                     problems: list[StepProblem] | None) -> StoredStep:
        trial, idx, created, blob, digest, n_points, has_frame, fields_json = row
        key = StepKey(info.id, trial, idx)
        p = info.params
        try:
            f = json.loads(fields_json)
            s1 = latest.get((trial, idx, "stage1"))
            rk = latest.get((trial, idx, "ranking"))
            record = StepRecord(
                trial=trial, index=idx, observation=None,
                decision=codec.decision_from_json(f["decision"], p),
                candidates=codec.actions_from_json(f["candidates"], p),
                rewards=None if f["rewards"] is None else tuple(f["rewards"]),
                scorer=f["scorer"],
                stage1=codec.stage1_from_json(json.loads(s1[1]), p) if s1 else None,
                ranking=codec.ranking_from_json(json.loads(rk[1]), p) if rk else None,
                safety=codec.safety_from_json(f["safety"]),
                execution=codec.execution_from_json(f["execution"]),
                metrics_after=codec.metrics_from_json(f["metrics_after"]),
                timings=f["timings"],
                created=float(created),
            )
        except (ValueError, TypeError, KeyError, IndexError) as exc:
            raise CorruptRecordError(f"{key}: its record does not decode ({type(exc).__name__}: {exc})", key) from None
        stored = StoredStep(key, record, blob, digest, int(n_points), bool(has_frame),
                            s1[0] if s1 else None, rk[0] if rk else None)
        if not load:
            return stored
        try:
            observed = dataclasses.replace(record, observation=self.load_observation(stored))
            return dataclasses.replace(stored, record=observed)
        except BlobError as exc:
            if problems is None:
                raise
            problems.append(StepProblem(key, str(exc), str(self._core.root / blob)))
            return dataclasses.replace(stored, problem=str(exc))

    def load_observation(self, step: StoredStep) -> Observation:
        """The observation of a step read without it; a missing or damaged blob raises an error naming the step."""
        return self._core.read_observation(step.blob, step.blob_sha256, step.key, "observation blob holds")

    def read_step(self, key: StepKey, load_observation: bool = True) -> StoredStep:
        """One step with its latest annotations; a missing or damaged blob raises an error naming the step."""
        info = self._sessions.get_session(key.session_id)
        row = self._core.query_one(f"SELECT {_STEP_COLS} FROM steps WHERE session_id = ? AND trial = ? AND idx = ?",
                                   (key.session_id, key.trial, key.index))
        if row is None:
            raise UnknownSessionError(f"no step {key}")
        return self._decode_step(info, row, self._latest_annotations(key.session_id, key.trial, key.index),
                                 load_observation, None)

    def steps(self, session_id: str, trial: int | None = None, load_observation: bool = False,
              problems: list[StepProblem] | None = None) -> Iterator[StoredStep]:
        """The session's steps in order. With a ``problems`` list, unreadable steps are reported there
        (a step whose blob is missing is still yielded, observation None, ``problem`` set) instead of raising."""
        info = self._sessions.get_session(session_id)
        sql = f"SELECT {_STEP_COLS} FROM steps WHERE session_id = ?"
        args: tuple = (session_id,)
        if trial is not None:
            sql += " AND trial = ?"
            args += (trial,)
        rows = self._core.query(sql + " ORDER BY trial, idx", args)
        latest = self._latest_annotations(session_id, trial)

        def gen() -> Iterator[StoredStep]:
            for row in rows:
                try:
                    yield self._decode_step(info, row, latest, load_observation, problems)
                except CorruptRecordError as exc:
                    if problems is None:
                        raise
                    problems.append(StepProblem(exc.key, str(exc)))

        return gen()

    def verify(self, session_id: str) -> list[StepProblem]:
        """Every step whose record or blob cannot be read (missing, damaged, sha mismatch)."""
        problems: list[StepProblem] = []
        for _ in self.steps(session_id, load_observation=True, problems=problems):
            pass
        return problems
