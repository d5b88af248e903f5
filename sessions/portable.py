"""Export a session to a portable folder and import it into another store.

The folder is readable with numpy and a JSON parser alone (its README says how): one
``states/*.npz`` per state (the observation plus the state's latest labels as arrays) and
``manifest.jsonl`` (a header, then one JSON object per trial, step, annotation revision and event).
Import re-checks every file's sha256, decodes everything before it writes anything, and is
idempotent: what the store already holds identically is skipped, anything that differs is refused.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hardware.files import atomic_folder
from hardware.version import code_version
from sessions import codec
from sessions.errors import DuplicateError, ExportFormatError, InvalidRecordError, UnknownSessionError
from sessions.protocols import SessionStore, StoreReader
from sessions.records import AnnotationKind, Observation, StepKey, StepRecord, StoredStep
from sessions.store import SCHEMA_VERSION, check_session_id

FORMAT = "deformpam-session-export"
FORMAT_VERSION = 2  # 1: trials, steps, annotations, events; 2: + each trial's final observation (schema 3)
MANIFEST = "manifest.jsonl"


@dataclass(frozen=True)
class ExportReport:
    """What an export wrote."""

    session_id: str
    directory: Path
    trials: int
    steps: int
    annotations: int
    events: int
    finals: int = 0  # trials exported with their final observation


@dataclass(frozen=True)
class ImportReport:
    """What an import added; all zero (``unchanged``) when the store already held the export."""

    session_id: str
    created_session: bool
    trials_added: int
    steps_added: int
    annotations_added: int
    events_added: int
    finals_added: int = 0

    @property
    def unchanged(self) -> bool:
        return not (self.created_session or self.trials_added or self.steps_added or self.annotations_added
                    or self.events_added or self.finals_added)


def _session_json(info) -> dict:
    return {
        "id": info.id, "task": info.task, "mode": info.mode.value, "operator": info.operator,
        "primitive": info.primitive.value, "params": codec.params_to_json(info.params), "cell_hash": info.cell_hash,
        "policy": info.policy, "code_version": info.code_version, "created": info.created, "notes": info.notes,
    }


def _state_arrays(step: StoredStep) -> dict[str, np.ndarray]:
    r = step.record
    arrays = codec.observation_arrays(r.observation)
    arrays["candidates"] = codec.actions_array(r.candidates)
    if r.rewards is not None:
        arrays["rewards"] = np.asarray(r.rewards, np.float32)
    if r.executed_action is not None:
        arrays["executed"] = r.executed_action.points
    if r.stage1 is not None:
        if r.stage1.a0 is not None:
            arrays["a0"] = r.stage1.a0.points
        arrays["auxiliary"] = codec.actions_array(r.stage1.auxiliary)
    if r.ranking is not None:
        arrays["ranking"] = np.asarray(r.ranking.ranking, np.int64)
        arrays["unrankable"] = np.asarray(r.ranking.unrankable, np.int64)
        arrays["a0_better"] = np.asarray(r.ranking.a0_better)
        if r.ranking.a0 is not None:
            arrays["ranking_a0"] = r.ranking.a0.points
    return arrays


def export_session(store: StoreReader, session_id: str, directory: str | os.PathLike) -> ExportReport:
    """Write session ``session_id`` to ``directory`` (which must not exist or be empty).

    Built in a hidden sibling folder and renamed at the end, so an interrupted export leaves no
    half-written folder. A step whose blob is missing or damaged stops the export with its name.
    """
    out = Path(directory)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DuplicateError(f"export folder {out} exists and is not empty: choose a new folder")
    info = store.get_session(session_id)
    with atomic_folder(out) as tmp:  # built in a hidden sibling, fsynced, renamed to `out` at the end
        (tmp / "states").mkdir()
        lines: list[dict] = []
        annotations: list[dict] = []
        trials = store.trials(session_id)
        n_steps = n_finals = 0
        for tr in trials:
            final = None
            if tr.final is not None:
                name = f"states/t{tr.index:04d}-final.npz"
                data = codec.npz_bytes(codec.observation_arrays(store.load_final(tr)))
                (tmp / name).write_bytes(data)
                n_finals += 1
                final = {"file": name, "sha256": codec.sha256(data), "n_points": tr.final.n_points,
                         "has_frame": tr.final.has_frame, "created": tr.final.created}
            lines.append({"type": "trial", "trial": tr.index, "seed": tr.seed, "started": tr.started,
                          "ended": tr.ended, "outcome": None if tr.outcome is None else tr.outcome.value,
                          "initial_metrics": codec.metrics_to_json(tr.initial_metrics), "final": final})
            for st in store.steps(session_id, trial=tr.index, load_observation=True):
                name = f"states/t{st.key.trial:04d}-s{st.key.index:04d}.npz"
                data = codec.npz_bytes(_state_arrays(st))
                (tmp / name).write_bytes(data)
                n_steps += 1
                lines.append({
                    "type": "step", "trial": st.key.trial, "index": st.key.index, "file": name,
                    "sha256": codec.sha256(data), "n_points": st.n_points, "has_frame": st.has_frame,
                    **codec.step_fields_to_json(st.record),
                    "stage1": codec.stage1_to_json(st.record.stage1), "ranking": codec.ranking_to_json(st.record.ranking),
                    "stage1_revision": st.stage1_revision, "ranking_revision": st.ranking_revision,
                })
                for kind in AnnotationKind:
                    for rev in store.annotation_history(st.key, kind):
                        value = (codec.stage1_to_json(rev.value) if kind is AnnotationKind.STAGE1
                                 else codec.ranking_to_json(rev.value))
                        annotations.append({"type": "annotation", "trial": st.key.trial, "index": st.key.index,
                                            "kind": kind.value, "revision": rev.revision, "created": rev.created,
                                            "author": rev.author, "value": value})
        events = [{"type": "event", "time": e.time, "kind": e.kind, "trial": e.trial, "step": e.step,
                   "payload": e.payload} for e in store.events(session_id)]
        header = {"type": "header", "format": FORMAT, "format_version": FORMAT_VERSION, "schema_version": SCHEMA_VERSION,
                  "exported": time.time(), "exported_by": str(code_version()), "session": _session_json(info),
                  "counts": {"trials": len(trials), "steps": n_steps, "annotations": len(annotations), "events": len(events),
                             "finals": n_finals}}
        with open(tmp / MANIFEST, "w", encoding="utf-8") as fh:
            for rec in [header, *lines, *annotations, *events]:
                fh.write(codec.dumps(rec) + "\n")
        (tmp / "README.md").write_text(_README.format(session=info.id, task=info.task, steps=n_steps), encoding="utf-8")
    return ExportReport(info.id, out, len(trials), n_steps, len(annotations), len(events), n_finals)


# --- import ---------------------------------------------------------------------------------------

def _read_manifest(folder: Path) -> tuple[dict, list[dict]]:
    path = folder / MANIFEST
    if not path.is_file():
        if (folder / "meta" / "info.json").is_file():
            raise ExportFormatError(
                f"{folder} is a LeRobot dataset (`sessions export --format lerobot`), not a session export: a "
                "fixed-shape view for LeRobot (resampled clouds, no safety checks, timings or annotation history) "
                "that cannot be imported; import the folder export of the session (`sessions export ID DIR`)")
        raise ExportFormatError(f"{folder} is not a session export: it has no {MANIFEST}")
    records = []
    with open(path, encoding="utf-8") as fh:
        for n, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ExportFormatError(f"{path} line {n} is not JSON: {exc}") from None
            if not isinstance(rec, dict) or "type" not in rec:
                raise ExportFormatError(f"{path} line {n} is not a manifest record (no 'type')")
            rec["_line"] = n
            records.append(rec)
    if not records or records[0]["type"] != "header":
        raise ExportFormatError(f"{path} does not start with a header line")
    header = records[0]
    if header.get("format") != FORMAT:
        raise ExportFormatError(f"{path} is not a {FORMAT} manifest (format {header.get('format')!r})")
    if not isinstance(header.get("format_version"), int) or header["format_version"] > FORMAT_VERSION:
        raise ExportFormatError(
            f"{path} uses export format version {header.get('format_version')}; this deformpam reads up to "
            f"{FORMAT_VERSION}: upgrade deformpam to import it"
        )
    return header, records[1:]


@dataclass
class _Plan:
    trials: list[dict]
    steps: dict[tuple[int, int], tuple[dict, StepRecord]]
    annotations: list[tuple[dict, object]]
    events: list[dict]
    finals: dict[int, Observation]  # by trial


def _read_state(folder: Path, name, digest, where: str) -> Observation:
    """A state file's observation, checked against its sha256 and kept inside the export."""
    file = folder / name
    if not file.resolve().is_relative_to(folder.resolve()):
        raise ExportFormatError(f"{where}: state file {name!r} lies outside the export")
    try:
        data = file.read_bytes()
    except FileNotFoundError:
        raise ExportFormatError(f"{where}: state file {name} is missing") from None
    if codec.sha256(data) != digest:
        raise ExportFormatError(f"{where}: state file {name} does not match its sha256 (damaged?)")
    return codec.observation_from_arrays(codec.npz_load(data))


def _decode(folder: Path, header: dict, records: list[dict]) -> _Plan:
    from hardware.primitives import PrimitiveKind

    s = header["session"]
    params = codec.params_from_json(s["params"])
    PrimitiveKind(s["primitive"])
    plan = _Plan([], {}, [], [], {})
    for rec in records:
        where = f"{folder / MANIFEST} line {rec['_line']}"
        try:
            t = rec["type"]
            if t == "trial":
                codec.metrics_from_json(rec["initial_metrics"])
                final = rec.get("final")  # format 1 has none
                if final is not None:
                    if rec["ended"] is None:
                        raise ExportFormatError(f"{where}: trial {rec['trial']} is open but has a final observation")
                    plan.finals[rec["trial"]] = _read_state(folder, final["file"], final["sha256"], where)
                plan.trials.append(rec)
            elif t == "step":
                obs = _read_state(folder, rec["file"], rec["sha256"], where)
                step = StepRecord(
                    trial=rec["trial"], index=rec["index"], observation=obs,
                    decision=codec.decision_from_json(rec["decision"], params),
                    candidates=codec.actions_from_json(rec["candidates"], params),
                    rewards=None if rec["rewards"] is None else tuple(rec["rewards"]), scorer=rec["scorer"],
                    safety=codec.safety_from_json(rec["safety"]), execution=codec.execution_from_json(rec["execution"]),
                    metrics_after=codec.metrics_from_json(rec["metrics_after"]), timings=rec["timings"],
                    created=rec["created"],
                )
                if (step.trial, step.index) in plan.steps:
                    raise ExportFormatError(f"{where}: trial {step.trial} step {step.index} appears twice")
                plan.steps[(step.trial, step.index)] = (rec, step)
            elif t == "annotation":
                kind = AnnotationKind(rec["kind"])
                value = (codec.stage1_from_json(rec["value"], params) if kind is AnnotationKind.STAGE1
                         else codec.ranking_from_json(rec["value"], params))
                plan.annotations.append((rec, value))
            elif t == "event":
                plan.events.append(rec)
            else:
                raise ExportFormatError(f"{where}: unknown record type {t!r}")
        except ExportFormatError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise ExportFormatError(f"{where}: malformed {rec.get('type')} record ({type(exc).__name__}: {exc})") from None
    return plan


def _same_session(info, s: dict) -> list[str]:
    mine = _session_json(info)
    return [k for k in mine if json.dumps(mine[k], sort_keys=True) != json.dumps(s.get(k), sort_keys=True)]


def _obs_sha256(obs: Observation) -> str:
    """The sha256 the store records for an observation's blob (the npz writer is deterministic)."""
    return codec.sha256(codec.npz_bytes(codec.observation_arrays(obs)))


def _ann_json(kind: AnnotationKind, value) -> dict | None:
    return codec.stage1_to_json(value) if kind is AnnotationKind.STAGE1 else codec.ranking_to_json(value)


def import_session(store: SessionStore, directory: str | os.PathLike) -> ImportReport:
    """Add an exported session to ``store``; importing the same folder again adds nothing.

    Refused with a clear message (before anything is written): a damaged export, a store session
    with the same id but different content, or a step or annotation revision that differs.
    """
    folder = Path(directory)
    header, records = _read_manifest(folder)
    plan = _decode(folder, header, records)
    s = header["session"]
    sid = check_session_id(s["id"])
    try:
        info = store.get_session(sid)
    except UnknownSessionError:
        info = None

    # Check everything against the store before writing anything.
    local_trials = {t.index: t for t in store.trials(sid)} if info is not None else {}
    if info is not None:
        diff = _same_session(info, s)
        if diff:
            raise DuplicateError(f"the store already has a different session {sid} (differs in: {', '.join(diff)})")
    trials = sorted(plan.trials, key=lambda r: r["trial"])
    for i, tr in enumerate(trials):
        if tr["trial"] != i:
            raise ExportFormatError(f"{folder / MANIFEST}: trials are not numbered 0..{len(trials) - 1}")
        lt = local_trials.get(i)
        if lt is None:
            continue
        if lt.seed != tr["seed"] or lt.started != tr["started"]:
            raise DuplicateError(f"session {sid} trial {i} differs between the store and the export (seed/start)")
        if lt.ended is not None and tr["ended"] is not None and (lt.ended != tr["ended"] or lt.outcome.value != tr["outcome"]):
            raise DuplicateError(f"session {sid} trial {i} ended differently in the store and the export")
        final = plan.finals.get(i)
        if lt.final is not None and final is not None and _obs_sha256(final) != lt.final.blob_sha256:
            raise DuplicateError(f"session {sid} trial {i}: its final observation differs between the store and "
                                 "the export")
    new_steps: list[StepRecord] = []
    for (t, i), (rec, step) in sorted(plan.steps.items()):
        if t >= len(trials):
            raise ExportFormatError(f"{folder / MANIFEST} line {rec['_line']}: step of unknown trial {t}")
        key = StepKey(sid, t, i)
        try:
            local = store.read_step(key, load_observation=False) if t in local_trials else None
        except UnknownSessionError:
            local = None
        if local is None:
            lt = local_trials.get(t)
            if lt is not None and lt.ended is not None:
                raise DuplicateError(f"{key} is not in the store, but the store has ended that trial: cannot add it")
            new_steps.append(step)
            continue
        want = json.loads(codec.dumps(codec.step_fields_to_json(step)))
        have = json.loads(codec.dumps(codec.step_fields_to_json(local.record)))
        obs_sha = codec.sha256(codec.npz_bytes(codec.observation_arrays(step.observation)))
        if want != have or obs_sha != local.blob_sha256:
            fields = [k for k in want if want[k] != have.get(k)] or ["observation"]
            raise DuplicateError(f"{key} differs between the store and the export (in: {', '.join(fields)})")
    ann_groups: dict[tuple, list[tuple[dict, object]]] = {}
    for rec, value in plan.annotations:
        ann_groups.setdefault((rec["trial"], rec["index"], rec["kind"]), []).append((rec, value))
    new_anns: list[tuple[StepKey, AnnotationKind, dict, object]] = []
    new_keys = {(st.trial, st.index) for st in new_steps}
    for (t, i, kind_s), revs in sorted(ann_groups.items()):
        kind = AnnotationKind(kind_s)
        key = StepKey(sid, t, i)
        if (t, i) not in plan.steps:
            raise ExportFormatError(f"{folder / MANIFEST}: annotation of {key}, which the export does not hold")
        local = store.annotation_history(key, kind) if info is not None and (t, i) not in new_keys else ()
        revs.sort(key=lambda rv: rv[0]["revision"])
        for n, (rec, value) in enumerate(revs, 1):
            if rec["revision"] != n:
                raise ExportFormatError(f"{folder / MANIFEST} line {rec['_line']}: {kind.value} revisions of {key} are not 1..{len(revs)}")
            if n <= len(local):
                lr = local[n - 1]
                if (_ann_json(kind, lr.value) != rec["value"] or lr.author != rec["author"] or lr.created != rec["created"]):
                    raise DuplicateError(
                        f"{key}: {kind.value} revision {n} differs between the store and the export "
                        f"(both were revised separately); import refused"
                    )
            else:
                new_anns.append((key, kind, rec, value))

    # Apply: session, then per trial its new steps and its end; then annotations and events.
    created = info is None
    if created:
        store.create_session(
            s["task"], s["mode"], s["operator"], cell_hash=s["cell_hash"], policy=s["policy"],
            code_version=s["code_version"], notes=s["notes"], session_id=sid, created=s["created"],
            primitive=s["primitive"], params=codec.params_from_json(s["params"]),
        )
    trials_added = finals_added = 0
    for tr in trials:
        i = tr["trial"]
        if i not in local_trials:
            store.start_trial(sid, seed=tr["seed"], initial_metrics=codec.metrics_from_json(tr["initial_metrics"]),
                              started=tr["started"])
            trials_added += 1
        for step in (st for st in new_steps if st.trial == i):
            store.record_step(sid, step)
        lt = local_trials.get(i)
        final = plan.finals.get(i)
        if tr["ended"] is not None and (lt is None or lt.ended is None):
            store.end_trial(sid, i, tr["outcome"], ended=tr["ended"], final=final)
            finals_added += final is not None
        elif final is not None and lt.final is None:  # ended in the store without it (an older export)
            store.record_final(sid, i, final, created=tr["final"]["created"])
            finals_added += 1
    for key, kind, rec, value in new_anns:
        rev = store.annotate(key, kind, value, author=rec["author"], created=rec["created"])
        if rev.revision != rec["revision"]:
            raise InvalidRecordError(f"{key}: {kind.value} revision {rec['revision']} was stored as {rev.revision}")
    have = {(e.time, e.kind, e.trial, e.step, codec.dumps(e.payload)) for e in store.events(sid)}
    events_added = 0
    for ev in sorted(plan.events, key=lambda e: e["time"]):
        k = (ev["time"], ev["kind"], ev["trial"], ev["step"], codec.dumps(ev["payload"]))
        if k not in have:
            store.log_event(sid, ev["kind"], ev["payload"], trial=ev["trial"], step=ev["step"], time=ev["time"])
            have.add(k)
            events_added += 1
    report = ImportReport(sid, created, trials_added, len(new_steps), len(new_anns), events_added, finals_added)
    if not report.unchanged:
        store.log_event(sid, "imported", {"from": str(folder), "steps": len(new_steps), "annotations": len(new_anns)})
    return report


_README = """# deformpam session export: {session}

Task `{task}`, {steps} recorded states. Written by `deformpam sessions export`; read it back into a
store with `deformpam sessions import DIR`, or read it directly with numpy and any JSON parser.

## Layout

- `manifest.jsonl`: one JSON object per line, each with a `type`:
  - `header` (first line): `format` ("deformpam-session-export"), `format_version`, `schema_version`,
    `exported` (Unix seconds), `exported_by` (deformpam version), `session` (id, task, mode, operator,
    primitive, params (the primitive's fixed parameters, metres/seconds), cell_hash (sha256 of the cell
    file), policy (checkpoint identities by role), code_version, created, notes) and `counts`.
  - `trial`: `trial` (index from 0), `seed`, `started`, `ended` (Unix seconds or null), `outcome`
    (success, max_steps, cut_short, done, stopped, failed, interrupted, rerecorded, discarded or null;
    rerecorded and discarded trials are kept but were not meant as data), `initial_metrics`, `final`
    (the trial's final observation: {{file, sha256, n_points, has_frame, created}}, or null when none was
    recorded: the cell observed once more when the trial ended after a step that ran the robot, since each
    step's state is the one *before* it).
  - `step`: `trial`, `index` (from 0 within the trial), `file` (its npz, relative to this folder),
    `sha256` (of that file), `n_points`, `has_frame`, `created`, `candidates` ({{primitive, points:
    N x 2 x 3}}), `rewards` (N numbers or null) and `scorer` (who computed them), `decision` ({{kind:
    approved | selected | overridden | skipped | done, candidate, action}}), `safety` (every check at this
    state: ok, reasons, details, candidate, source: decision or check_all), `execution` (ok, reasons, details, duration_s), `metrics_after`
    (iou, coverage, emd in metres; null = not computed), `timings` (seconds by phase), and the latest
    annotations: `stage1` ({{a0, auxiliary}}) and `ranking` ({{n_candidates, ranking (best first),
    unrankable, a0, a0_better}}), with their revision numbers.
  - `annotation`: every revision of every annotation (`kind` stage1 or ranking, `revision` from 1,
    `created`, `author`, `value`; a null value retracts the annotation). Revisions are never overwritten.
  - `event`: the session's event log (`time`, `kind`, `trial`, `step`, `payload`).
- `states/tTTTT-final.npz`: a trial's final observation (`points`, `colors`, and the `frame_*` arrays
  when the frame was kept), for the trials whose `final` is not null.
- `states/tTTTT-sSSSS.npz`: one per step, arrays under these names:
  - `points` float32 (P, 3): the object's point cloud, metres, world frame (origin at the table-top
    centre, z up); `colors` uint8 (P, 3) when recorded.
  - `frame_color` uint8 (H, W, 3), `frame_depth` float32 (H, W) metres, `frame_intrinsics` float64
    (width, height, fx, fy, cx, cy), `frame_camera_to_world` float64 (4, 4) (OpenCV camera axes),
    `frame_timestamp`, `frame_meta` (a JSON string): only when the RGB-D frame was recorded.
  - `candidates` float32 (N, 2, 3): the proposed actions, two points each (the primitive's roles in order);
    `rewards` float32 (N,); `executed` float32 (2, 3): the action sent to the robot.
  - `a0` float32 (2, 3) and `auxiliary` float32 (K, 2, 3): the latest stage-1 annotation.
  - `ranking`, `unrankable` int64 candidate indices, `a0_better` bool, `ranking_a0` float32 (2, 3):
    the latest stage-2 annotation.

All actions are two 3-D points in metres in the world frame.

## Reading it without deformpam

```python
import json
import numpy as np

records = [json.loads(line) for line in open("manifest.jsonl")]
for rec in records:
    if rec["type"] == "step":
        z = np.load(rec["file"])
        print(rec["trial"], rec["index"], z["points"].shape, rec["decision"]["kind"])
```
"""
