"""Records to plain JSON and arrays to deterministic ``.npz`` bytes, and back.

One codec for the database rows and the portable export, so the two never drift. JSON holds
no NaN (a NaN metric is written as null): the export must parse with any JSON reader. The
``.npz`` writer fixes every zip timestamp, so the same arrays always give the same bytes and
a file's sha256 identifies its content (that is how import recognises what it already has).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import zipfile
from dataclasses import asdict, fields

import numpy as np

from hardware.annotation import RankingAnnotation
from hardware.cloud import CameraIntrinsics, PointCloud, RGBDFrame
from hardware.primitives import Action, PrimitiveKind, PrimitiveParams
from sessions.records import (
    Decision,
    ExecutionRecord,
    Observation,
    SafetyRecord,
    Stage1Annotation,
    StepRecord,
)

_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def dumps(value) -> str:
    """Compact JSON that refuses NaN/inf (callers map those to null first)."""
    return json.dumps(value, separators=(",", ":"), allow_nan=False)


def points_list(arr: np.ndarray) -> list:
    # float(np.float32) is exact in a double, and JSON keeps doubles exactly: lossless round trip.
    return np.asarray(arr, dtype=np.float32).astype(np.float64).tolist()


# --- actions and annotations -------------------------------------------------------------------

def params_to_json(params: PrimitiveParams) -> dict:
    return asdict(params)


def params_from_json(d: dict) -> PrimitiveParams:
    known = {f.name for f in fields(PrimitiveParams)}  # a newer writer may add fields: ignore them
    return PrimitiveParams(**{k: float(v) for k, v in d.items() if k in known})


def action_to_json(a: Action | None) -> dict | None:
    return None if a is None else {"primitive": a.primitive.value, "points": points_list(a.points)}


def action_from_json(d: dict | None, params: PrimitiveParams) -> Action | None:
    return None if d is None else Action(PrimitiveKind(d["primitive"]), np.asarray(d["points"], np.float32), params)


def actions_to_json(actions: tuple[Action, ...]) -> dict:
    """Several actions of one primitive as {"primitive", "points": (N, 2, 3)}."""
    prim = actions[0].primitive.value if actions else None
    return {"primitive": prim, "points": [points_list(a.points) for a in actions]}


def actions_from_json(d: dict, params: PrimitiveParams) -> tuple[Action, ...]:
    if not d["points"]:
        return ()
    kind = PrimitiveKind(d["primitive"])
    return tuple(Action(kind, np.asarray(p, np.float32), params) for p in d["points"])


def actions_array(actions: tuple[Action, ...]) -> np.ndarray:
    """(N, 2, 3) float32, also for N = 0."""
    if not actions:
        return np.zeros((0, 2, 3), np.float32)
    return np.stack([a.points for a in actions]).astype(np.float32)


def stage1_to_json(s: Stage1Annotation | None) -> dict | None:
    if s is None:
        return None
    return {"a0": action_to_json(s.a0), "auxiliary": actions_to_json(s.auxiliary)}


def stage1_from_json(d: dict | None, params: PrimitiveParams) -> Stage1Annotation | None:
    if d is None:
        return None
    return Stage1Annotation(action_from_json(d["a0"], params), actions_from_json(d["auxiliary"], params))


def ranking_to_json(r: RankingAnnotation | None) -> dict | None:
    if r is None:
        return None
    return {
        "n_candidates": r.n_candidates,
        "ranking": list(r.ranking),
        "unrankable": list(r.unrankable),
        "a0": action_to_json(r.a0),
        "a0_better": bool(r.a0_better),
    }


def ranking_from_json(d: dict | None, params: PrimitiveParams) -> RankingAnnotation | None:
    if d is None:
        return None
    return RankingAnnotation(
        n_candidates=int(d["n_candidates"]),
        ranking=tuple(d["ranking"]),
        unrankable=tuple(d["unrankable"]),
        a0=action_from_json(d["a0"], params),
        a0_better=bool(d["a0_better"]),
    )


def decision_to_json(d: Decision) -> dict:
    return {"kind": d.kind.value, "candidate": d.candidate, "action": action_to_json(d.action)}


def decision_from_json(d: dict, params: PrimitiveParams) -> Decision:
    return Decision(d["kind"], d.get("candidate"), action_from_json(d.get("action"), params))


def safety_to_json(items: tuple[SafetyRecord, ...]) -> list:
    return [{"ok": s.ok, "reasons": list(s.reasons), "details": s.details, "candidate": s.candidate,
             "source": s.source} for s in items]


def safety_from_json(items: list) -> tuple[SafetyRecord, ...]:
    # "source" came later: a check stored without one was the decision's (nothing else was recorded).
    return tuple(SafetyRecord(bool(s["ok"]), tuple(s["reasons"]), s["details"], s.get("candidate"),
                              s.get("source", "decision")) for s in items)


def execution_to_json(e: ExecutionRecord | None) -> dict | None:
    if e is None:
        return None
    return {"ok": e.ok, "reasons": list(e.reasons), "details": e.details, "duration_s": e.duration_s}


def execution_from_json(d: dict | None) -> ExecutionRecord | None:
    if d is None:
        return None
    return ExecutionRecord(bool(d["ok"]), tuple(d["reasons"]), d["details"], d.get("duration_s"))


def metrics_to_json(m) -> dict | None:
    if m is None:
        return None
    return {k: (None if not math.isfinite(v) else float(v)) for k, v in m.to_dict().items()}


def metrics_from_json(d: dict | None):
    if d is None:
        return None
    from hardware.metrics import Metrics  # slow module (POT): imported when a metric is read

    return Metrics(**{k: (float("nan") if d.get(k) is None else float(d[k])) for k in ("iou", "coverage", "emd")})


def step_fields_to_json(step: StepRecord) -> dict:
    """The step's own fields (not its observation, not its revisable annotations), as JSON values."""
    return {
        "created": step.created,
        "candidates": actions_to_json(step.candidates),
        "rewards": None if step.rewards is None else list(step.rewards),
        "scorer": step.scorer,
        "decision": decision_to_json(step.decision),
        "safety": safety_to_json(step.safety),
        "execution": execution_to_json(step.execution),
        "metrics_after": metrics_to_json(step.metrics_after),
        "timings": step.timings,
    }


# --- observations as .npz ------------------------------------------------------------------------

def observation_arrays(obs: Observation) -> dict[str, np.ndarray]:
    """The arrays of an observation under stable names (documented in the export README)."""
    out: dict[str, np.ndarray] = {"points": obs.cloud.points}
    if obs.cloud.colors is not None:
        out["colors"] = obs.cloud.colors
    f = obs.frame
    if f is not None:
        k = f.intrinsics
        out["frame_color"] = np.ascontiguousarray(f.color, dtype=np.uint8)
        out["frame_depth"] = np.ascontiguousarray(f.depth, dtype=np.float32)
        out["frame_intrinsics"] = np.array([k.width, k.height, k.fx, k.fy, k.cx, k.cy], np.float64)
        out["frame_camera_to_world"] = f.camera_to_world
        out["frame_timestamp"] = np.array(f.timestamp, np.float64)
        out["frame_meta"] = np.array(dumps(f.meta))
    return out


def observation_from_arrays(d: dict[str, np.ndarray]) -> Observation:
    cloud = PointCloud(d["points"], d.get("colors"))
    frame = None
    if "frame_color" in d:
        w, h, fx, fy, cx, cy = (float(v) for v in d["frame_intrinsics"])
        frame = RGBDFrame(
            color=d["frame_color"],
            depth=d["frame_depth"],
            intrinsics=CameraIntrinsics(int(w), int(h), fx, fy, cx, cy),
            camera_to_world=d["frame_camera_to_world"],
            timestamp=float(d["frame_timestamp"]),
            meta=json.loads(str(d["frame_meta"])) if "frame_meta" in d else {},
        )
    return Observation(cloud, frame)


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """Compressed .npz (readable by ``numpy.load``) whose bytes depend only on the arrays."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_EPOCH)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(arr), allow_pickle=False)
    return buf.getvalue()


def npz_load(data: bytes) -> dict[str, np.ndarray]:
    """All arrays of an .npz held in memory (no pickles)."""
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()
