"""Export recorded sessions as a LeRobotDataset v3.0 (parquet + JSON metadata), for LeRobot users.

Trials become episodes and steps become frames. Every feature has a fixed shape (LeRobot's
``features`` need one): the point cloud is resampled to a fixed point count, and the sets that vary
per step (candidates, auxiliary actions, the ranking) are padded to a fixed size with a mask. Each
feature is described in ``meta/info.json`` (``description``) and in the dataset's ``README.md``.

Layout (LeRobot v3.0; one data file unless it would pass ``max_file_mb``)::

    meta/info.json                              codebase_version "v3.0", fps, features, totals, path templates
    meta/stats.json                             min / max / mean / std / count per numeric feature
    meta/tasks.parquet                          task string (the pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet    one row per episode: length, data file, frame range
    data/chunk-000/file-000.parquet             one row per frame
    videos/observation.images.color/chunk-000/file-000.mp4   the colour frames, when every step has one
    deformpam/final_observations.parquet        each episode's final cloud (after its last step), not a frame
    README.md                                   what every feature means

pyarrow (and PyAV, the optional ``video`` extra, for the colour frames) is imported inside the functions
that use it, so importing this module (and ``deformpam --help``) stays fast. Nothing in the store is written: the export only reads.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import shutil
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hardware.files import atomic_folder
from hardware.version import code_version
from policy.config import ModelConfig
from policy.normalize import fixed_count
from sessions.errors import DuplicateError, InvalidRecordError, UnknownSessionError
from sessions.portable import _session_json
from sessions.protocols import StoreReader
from sessions.records import UNUSABLE_OUTCOMES, DecisionKind, SessionInfo, StoredStep, TrialInfo

CODEBASE_VERSION = "v3.0"
FORMAT = "deformpam-lerobot-export"
FORMAT_VERSION = 3  # 2: + deformpam/final_observations.parquet and the episodes' deformpam/final_n_points;
# 3: + the colour frames as video (observation.images.color) when the steps have them
DEFAULT_N_POINTS = ModelConfig.n_points  # the policy's fixed input size (3000)
DEFAULT_N_CANDIDATES = 8  # the paper's N: candidates are padded to at least this many
DEFAULT_N_AUXILIARY = 9  # the paper's K: auxiliary actions are padded to at least this many
DEFAULT_CHUNK_SIZE = 1000  # LeRobot's: files per chunk folder
DEFAULT_DATA_FILE_MB = 100  # LeRobot's: a data file is closed (at an episode boundary) before this size
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"  # LeRobot's template
VIDEO_KEY = "observation.images.color"
VIDEO_CODEC = "libx264"  # PyAV's encoder; info.json names the stream's codec as ffprobe does: h264
VIDEO_PIX_FMT = "yuv444p"  # no chroma subsampling: with crf 0, colours round-trip within 2 levels of 255
VIDEO_OPTIONS = {"crf": "0", "g": "2"}  # lossless (in YUV); a keyframe every 2 frames, as LeRobot, for seeking
DEFAULT_VIDEO_FILE_MB = 200  # LeRobot's: a video file is closed (at an episode boundary) past this size
VIDEO_FIX = "pip install 'deformpam[video]' (PyAV, av==15.1.0)"
FINALS_PATH = "deformpam/final_observations.parquet"  # outside meta/ and data/: LeRobot never reads it
DECISION_KINDS = tuple(k.value for k in DecisionKind)  # decision.kind's codes, in this order

FINAL_OBSERVATIONS = (
    "A frame is a state before a step, so the state after an episode's last step is no frame. Where the "
    "trial recorded it (the cell observed once more when the trial ended after a step that ran the robot; "
    "session schema 3), it is in " + FINALS_PATH + ": one row per such episode, episode_index, "
    "observation.point_cloud (the same fixed-count resample as the frames' (P, 6), seeded by session, trial "
    "and 'final') and observation.n_points. The episodes' deformpam/final_n_points is its recorded point "
    "count, 0 where the episode has none. LeRobot does not read this file; it is not in stats.json."
)
NO_VIDEO = (
    "No video is exported: {why}. The colour frame is optional per step (sessions recorded without "
    "deformpam run --record-frames keep only the segmented cloud); when every exported step has one, the colour frames are "
    "exported as the video feature " + VIDEO_KEY + ". The observation is observation.point_cloud; recorded "
    "RGB-D frames stay in the store and in the folder export (`deformpam sessions export ID DIR`, "
    "frame_color / frame_depth in each state's npz)."
)
VIDEO = (
    "The camera's colour frame of every step is the video feature " + VIDEO_KEY + " (H, W, 3): one frame per "
    "data frame, encoded with " + VIDEO_CODEC + " " + VIDEO_PIX_FMT + " crf 0 (lossless in YUV: the RGB values "
    "come back within 2 levels), a keyframe every 2 frames. Episodes are concatenated in " + VIDEO_PATH + " "
    "(a file is closed at an episode boundary past video_files_size_in_mb); an episode's frames are at "
    "videos/" + VIDEO_KEY + "/from_timestamp + timestamp in its file (meta/episodes), timestamp = "
    "frame_index / fps as in the data files. Its stats are per channel over all pixels, in [0, 1], shape "
    "(3, 1, 1), as LeRobot's. Depth is not exported as video (it stays in the store and the folder export); "
    "the final observation's frame is no data frame and is not in the video."
)


@dataclass(frozen=True)
class LeRobotExportConfig:
    """How sessions become fixed-shape frames.

    n_points: points per frame's cloud (P): a seeded subset without replacement, or every point plus
        seeded repeats, as the policy's own input (``policy.normalize.fixed_count``); the seed is a hash
        of (session, trial, step), so a frame's points do not depend on what else is exported.
    n_candidates / n_auxiliary: padded set sizes (N, K); None: the largest in the data, at least the
        paper's 8 / 9 (so exports of one task usually agree in shape). A step with more is refused.
    fps: frames per second written to info.json; timestamp = frame_index / fps (steps are not at a
        fixed rate: a timestamp is a step count, not wall time).
    include_discarded: also export trials ended as re-recorded or discarded (left out by default, as
        in the training datasets).
    max_file_mb: a data file is closed at an episode boundary before its (uncompressed) size passes this.
    chunks_size: files per chunk folder (LeRobot's 1000).
    video: export the steps' colour frames as the video feature observation.images.color when every
        exported step has one (needs PyAV: the ``video`` extra); False leaves them out. An export whose
        steps only partly have frames is refused unless False; without PyAV, one whose steps have frames
        is refused (naming the fix) unless False.
    max_video_file_mb: a video file is closed at an episode boundary once its encoded size passes this.
    """

    n_points: int = DEFAULT_N_POINTS
    n_candidates: int | None = None
    n_auxiliary: int | None = None
    fps: int = 1
    include_discarded: bool = False
    max_file_mb: int = DEFAULT_DATA_FILE_MB
    chunks_size: int = DEFAULT_CHUNK_SIZE
    video: bool = True
    max_video_file_mb: int = DEFAULT_VIDEO_FILE_MB

    def __post_init__(self) -> None:
        for name in ("n_points", "fps", "max_file_mb", "chunks_size", "max_video_file_mb"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InvalidRecordError(f"{name} must be an integer >= 1, got {v!r}")
        for name in ("n_candidates", "n_auxiliary"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise InvalidRecordError(f"{name} must be an integer >= 1 (or None: from the data), got {v!r}")


@dataclass(frozen=True)
class LeRobotExportReport:
    """What an export wrote."""

    directory: Path
    sessions: tuple[str, ...]
    episodes: int
    frames: int
    tasks: tuple[str, ...]
    data_files: int
    n_points: int
    n_candidates: int
    n_auxiliary: int
    skipped_trials: tuple[str, ...] = field(default=())  # "session trial i: why"
    video_files: int = 0  # mp4 files of observation.images.color (0: no video feature)

    def to_json(self) -> dict:
        return {"dir": str(self.directory), "format": "lerobot", "codebase_version": CODEBASE_VERSION,
                "sessions": list(self.sessions), "episodes": self.episodes, "frames": self.frames,
                "tasks": list(self.tasks), "data_files": self.data_files, "n_points": self.n_points,
                "n_candidates": self.n_candidates, "n_auxiliary": self.n_auxiliary,
                "skipped_trials": list(self.skipped_trials), "video_files": self.video_files}


# --- features -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Feature:
    name: str
    dtype: str  # LeRobot dtype: float32, int64, bool
    shape: tuple[int, ...]
    names: list | None
    description: str
    stats: str | None = "frame"  # "frame": per element over frames; "pooled": over frames and the set axis
    # (valid members only); None: no stats (masks and indices)
    mask: str | None = None  # the feature whose True entries say which values are real

    def info(self) -> dict:
        return {"dtype": self.dtype, "shape": list(self.shape), "names": self.names, "description": self.description}


def _features(p: int, n: int, k: int) -> list[_Feature]:
    pts = ("two 3-D points (metres, world frame: origin at the table-top centre, z up) in the primitive's role "
           "order (sweep: start, end; pick_place: pick, place; fling: left, right)")
    return [
        _Feature("observation.point_cloud", "float32", (p, 6), ["point", "channel"],
                 f"The object's segmented point cloud at this state, {p} points x (x, y, z, r, g, b): xyz in metres "
                 "in the world frame, rgb in [0, 1] (0 where the cloud was recorded without colours). Resampled to "
                 "a fixed count as the policy does: a seeded subset when the recorded cloud is larger, every point "
                 "plus seeded repeats when smaller (see observation.n_points).", "pooled"),
        _Feature("observation.n_points", "int64", (1,), None,
                 "Points in the recorded cloud before resampling to observation.point_cloud's fixed count."),
        _Feature("action", "float32", (2, 3), ["point", "coordinate"],
                 f"The executed primitive's parameters: {pts}. Zeros where nothing was executed (decision.executed "
                 "false: the operator skipped the state or declared the trial done).", mask="decision.executed"),
        _Feature("decision.executed", "bool", (1,), None, "Whether an action was executed at this state (action is real).",
                 None),
        _Feature("decision.kind", "int64", (1,), None,
                 "The operator's decision, as a code: " + ", ".join(f"{i} = {v}" for i, v in enumerate(DECISION_KINDS))
                 + " (approved / selected: a candidate ran; overridden: the operator's own action ran).", None),
        _Feature("decision.candidate", "int64", (1,), None,
                 "Index of the executed candidate in candidates.actions; -1 for an override or when nothing ran.", None),
        _Feature("candidates.actions", "float32", (n, 2, 3), ["candidate", "point", "coordinate"],
                 f"The actions the policy proposed at this state, each {pts}; padded with zeros to {n} "
                 "(candidates.mask says which are real).", "pooled", "candidates.mask"),
        _Feature("candidates.mask", "bool", (n,), [f"candidate_{i}" for i in range(n)],
                 "True for the real proposals in candidates.actions (the first ones), False for padding.", None),
        _Feature("candidates.rewards", "float32", (n,), [f"candidate_{i}" for i in range(n)],
                 "Each candidate's reward from the scorer of the time (implicit DPO-vs-SL reward, explicit reward "
                 "head, ...); 0 where none was recorded (candidates.reward_mask).", "pooled", "candidates.reward_mask"),
        _Feature("candidates.reward_mask", "bool", (n,), [f"candidate_{i}" for i in range(n)],
                 "True where candidates.rewards holds a recorded reward.", None),
        _Feature("annotation.a0", "float32", (2, 3), ["point", "coordinate"],
                 f"Stage-1 label: the optimal action a0 an annotator gave for this state, {pts}; zeros where none "
                 "(annotation.a0_mask).", mask="annotation.a0_mask"),
        _Feature("annotation.a0_mask", "bool", (1,), None, "Whether annotation.a0 holds a stage-1 a0.", None),
        _Feature("annotation.auxiliary", "float32", (k, 2, 3), ["auxiliary", "point", "coordinate"],
                 f"Stage-1 label: further good actions for this state (the paper's K auxiliary actions), each {pts}; "
                 f"padded with zeros to {k} (annotation.auxiliary_mask).", "pooled", "annotation.auxiliary_mask"),
        _Feature("annotation.auxiliary_mask", "bool", (k,), [f"auxiliary_{i}" for i in range(k)],
                 "True for the real entries of annotation.auxiliary (the first ones).", None),
        _Feature("annotation.has_ranking", "bool", (1,), None,
                 "Whether the state has a stage-2 judgement (the annotation.ranking* features are meaningful).", None),
        _Feature("annotation.ranking", "int64", (n,), [f"rank_{i}" for i in range(n)],
                 "Stage-2 label: indices into candidates.actions of the rankable candidates, best first, padded "
                 "with -1. Preference pairs: every earlier over every later entry, every ranked over every "
                 "unrankable candidate, and annotation.ranking_a0 over all candidates when annotation.a0_better.",
                 None),
        _Feature("annotation.unrankable", "bool", (n,), [f"candidate_{i}" for i in range(n)],
                 "Stage-2 label: True for the candidates set aside as unrankable (no progress, worse, failed); "
                 "candidates neither ranked nor unrankable were not judged.", None),
        _Feature("annotation.ranking_a0", "float32", (2, 3), ["point", "coordinate"],
                 f"Stage-2 label: the optimal action a0 annotated with the ranking, {pts}; zeros where none "
                 "(annotation.ranking_a0_mask).", mask="annotation.ranking_a0_mask"),
        _Feature("annotation.ranking_a0_mask", "bool", (1,), None, "Whether annotation.ranking_a0 holds an action.", None),
        _Feature("annotation.a0_better", "bool", (1,), None,
                 "Stage-2 label: whether annotation.ranking_a0 is judged better than every candidate.", None),
        _Feature("next.done", "bool", (1,), None, "True on the last recorded state of the episode (trial).", None),
        _Feature("timestamp", "float32", (1,), None,
                 "frame_index / fps. Steps are primitives, not samples at a fixed rate: this counts steps, it is "
                 "not wall time."),
        _Feature("frame_index", "int64", (1,), None, "Index of the frame in its episode (the step index in its trial)."),
        _Feature("episode_index", "int64", (1,), None, "Index of the episode (one recorded trial; see meta/episodes)."),
        _Feature("index", "int64", (1,), None, "Index of the frame in the whole dataset."),
        _Feature("task_index", "int64", (1,), None, "Index of the task string in meta/tasks.parquet."),
    ]


# --- frames ---------------------------------------------------------------------------------------

def _frame_seed(session_id: str, trial: int, index: int | str) -> int:
    return int.from_bytes(hashlib.sha256(f"{session_id}:{trial}:{index}".encode()).digest()[:8], "little")


def point_cloud_frame(points: np.ndarray, colors: np.ndarray | None, n_points: int, seed: int) -> np.ndarray:
    """(n_points, 6) float32: xyz and rgb in [0, 1] of a seeded fixed-count resample of the cloud."""
    rgb = np.zeros_like(points) if colors is None else np.asarray(colors, np.float32) / np.float32(255.0)
    both = np.concatenate([np.asarray(points, np.float32), rgb.astype(np.float32)], axis=1)
    return fixed_count(both, n_points, np.random.default_rng(seed)).astype(np.float32)


def _frame(step: StoredStep, cfg: LeRobotExportConfig, n: int, k: int) -> dict[str, np.ndarray]:
    r = step.record
    cloud = r.observation.cloud
    f: dict[str, np.ndarray] = {
        "observation.point_cloud": point_cloud_frame(cloud.points, cloud.colors, cfg.n_points,
                                                     _frame_seed(step.key.session_id, step.key.trial, step.key.index)),
        "observation.n_points": np.int64(len(cloud)),
    }
    executed = r.executed_action
    f["action"] = np.zeros((2, 3), np.float32) if executed is None else executed.points.astype(np.float32)
    f["decision.executed"] = np.bool_(executed is not None)
    f["decision.kind"] = np.int64(DECISION_KINDS.index(r.decision.kind.value))
    f["decision.candidate"] = np.int64(-1 if r.decision.candidate is None else r.decision.candidate)
    m = len(r.candidates)
    cands = np.zeros((n, 2, 3), np.float32)
    if m:
        cands[:m] = np.stack([c.points for c in r.candidates])
    f["candidates.actions"] = cands
    f["candidates.mask"] = np.arange(n) < m
    rewards = np.zeros(n, np.float32)
    if r.rewards is not None:
        rewards[:m] = r.rewards
    f["candidates.rewards"] = rewards
    f["candidates.reward_mask"] = (np.arange(n) < m) & (r.rewards is not None)
    s1 = r.stage1
    a0 = None if s1 is None else s1.a0
    f["annotation.a0"] = np.zeros((2, 3), np.float32) if a0 is None else a0.points.astype(np.float32)
    f["annotation.a0_mask"] = np.bool_(a0 is not None)
    aux = () if s1 is None else s1.auxiliary
    auxa = np.zeros((k, 2, 3), np.float32)
    if aux:
        auxa[:len(aux)] = np.stack([a.points for a in aux])
    f["annotation.auxiliary"] = auxa
    f["annotation.auxiliary_mask"] = np.arange(k) < len(aux)
    rk = r.ranking
    ranking = np.full(n, -1, np.int64)
    unrankable = np.zeros(n, bool)
    if rk is not None:
        ranking[:len(rk.ranking)] = rk.ranking
        unrankable[list(rk.unrankable)] = True
    f["annotation.has_ranking"] = np.bool_(rk is not None)
    f["annotation.ranking"] = ranking
    f["annotation.unrankable"] = unrankable
    ra0 = None if rk is None else rk.a0
    f["annotation.ranking_a0"] = np.zeros((2, 3), np.float32) if ra0 is None else ra0.points.astype(np.float32)
    f["annotation.ranking_a0_mask"] = np.bool_(ra0 is not None)
    f["annotation.a0_better"] = np.bool_(rk is not None and rk.a0_better)
    return f


# --- statistics -----------------------------------------------------------------------------------

class _Moments:
    """Running min / max / mean / variance (Chan et al.'s pairwise update, float64) over batches of samples."""

    def __init__(self) -> None:
        self.count = 0
        self.mean = self.m2 = self.min = self.max = None

    def update(self, batch: np.ndarray) -> None:
        if len(batch) == 0:
            return
        x = np.asarray(batch, np.float64)
        nb, mb = len(x), x.mean(axis=0)
        m2b = ((x - mb) ** 2).sum(axis=0)
        if self.count == 0:
            self.count, self.mean, self.m2, self.min, self.max = nb, mb, m2b, x.min(axis=0), x.max(axis=0)
            return
        n = self.count + nb
        delta = mb - self.mean
        self.mean = self.mean + delta * (nb / n)
        self.m2 = self.m2 + m2b + delta ** 2 * (self.count * nb / n)
        self.min, self.max = np.minimum(self.min, x.min(axis=0)), np.maximum(self.max, x.max(axis=0))
        self.count = n

    def to_json(self) -> dict:
        def lst(a):
            return np.atleast_1d(a).tolist()
        return {"min": lst(self.min), "max": lst(self.max), "mean": lst(self.mean),
                "std": lst(np.sqrt(self.m2 / self.count)), "count": [int(self.count)]}


def _stat_samples(feat: _Feature, cols: dict[str, np.ndarray]) -> np.ndarray:
    """The samples a feature's statistics are over: (frames, *shape) for per-frame stats, flattened over
    the set axis (valid members only) for pooled ones; frames whose mask is False are left out."""
    x = cols[feat.name]
    if x.ndim == 1:
        x = x[:, None]
    mask = None if feat.mask is None else cols[feat.mask]
    if feat.stats == "pooled":
        if mask is None:  # the point cloud: every point is real
            return x.reshape(-1, *x.shape[2:])
        return x[mask.astype(bool)]
    if mask is not None:
        return x[mask.reshape(len(x)).astype(bool)]
    return x


# --- parquet --------------------------------------------------------------------------------------

def _arrow_type(pa, dtype: str):
    return {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_()}[dtype]


def _column(pa, feat: _Feature, values: np.ndarray):
    """One feature as an arrow column, typed as Hugging Face ``datasets`` (and so LeRobot) stores it:
    a scalar for shape (1,), a fixed-size list for (n,), nested lists for 2-D and 3-D (Array2D / Array3D)."""
    t = _arrow_type(pa, feat.dtype)
    x = np.ascontiguousarray(values).reshape(len(values), *feat.shape)
    if feat.shape == (1,):
        return pa.array(x.reshape(-1), type=t)
    if len(feat.shape) == 1:
        return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1), type=t), feat.shape[0])
    arr = pa.array(x.reshape(-1), type=t)
    rows = len(x)
    for d in reversed(feat.shape):  # innermost first: offsets of lists of length d
        rows_here = len(arr) // d
        arr = pa.ListArray.from_arrays(pa.array(np.arange(0, rows_here * d + 1, d, dtype=np.int32)), arr)
    assert len(arr) == rows
    return arr


def read_feature(table, name: str, shape: Sequence[int]) -> np.ndarray:
    """A feature column of a data file as a numpy array (frames, *shape) (for tests and readers)."""
    col = table.column(name).combine_chunks()
    for _ in range(len(shape) if tuple(shape) != (1,) else 0):
        col = col.flatten()
    return col.to_numpy(zero_copy_only=False).reshape(len(table), *shape)


def _write_parquet(pa, pq, path: Path, columns: dict, metadata: dict | None = None) -> None:
    table = pa.table(columns)
    if metadata:
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), **metadata})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="snappy")


def _tasks_table(pa, tasks: list[str]):
    """meta/tasks.parquet as pandas writes LeRobot's: column task_index, the task strings as the index."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    cols = {"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)), "task": pa.array(tasks, pa.string())}
    return cols, {b"pandas": json.dumps(pandas_meta).encode()}


# --- the export -----------------------------------------------------------------------------------

@dataclass
class _Episode:
    info: SessionInfo
    trial: TrialInfo
    length: int
    task: str
    framed: int = 0  # of its steps, those with a camera frame


def _task_string(task: str) -> str:
    from hardware.tasks import TASKS

    spec = TASKS.get(task)
    return spec.description if spec is not None and spec.description else task


def _check_out(out: Path, store: StoreReader, force: bool) -> None:
    root = Path(store.root).resolve()
    if out.resolve() == root or out.resolve().is_relative_to(root):
        raise DuplicateError(f"export folder {out} lies inside the session store {root}: choose a folder outside it")
    if out.exists() and not out.is_dir():
        raise DuplicateError(f"export folder {out} exists and is a file: choose a new folder")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise DuplicateError(f"export folder {out} exists and is not empty: choose a new folder, or pass --force "
                                 "to replace an earlier LeRobot export there")
        if not (out / INFO_PATH).is_file():
            raise DuplicateError(f"export folder {out} is not empty and holds no LeRobot dataset ({INFO_PATH}): "
                                 "--force replaces only an earlier LeRobot export; choose a new folder")


def _select_sessions(store: StoreReader, sessions: Sequence[str] | None, task: str | None) -> tuple[list[SessionInfo], bool]:
    """The sessions to export, and whether they were named (a named empty session is an error)."""
    if sessions:
        infos = []
        for prefix in sessions:
            info = store.get_session(store.resolve_session_id(prefix))
            if task is not None and info.task != task:
                raise InvalidRecordError(f"session {info.id} is a '{info.task}' session, not '{task}'")
            if info.id not in {i.id for i in infos}:
                infos.append(info)
        return infos, True
    if task is None:
        raise InvalidRecordError("name the sessions to export (session ids) or a task (--task T)")
    infos = store.list_sessions(task=task)
    if not infos:
        known = sorted({i.task for i in store.list_sessions()})
        raise UnknownSessionError(f"no '{task}' sessions in {store.root}"
                                  + (f" (it has sessions of: {', '.join(known)})" if known else " (it has no sessions)"))
    return infos, False


def _plan(store: StoreReader, infos: list[SessionInfo], named: bool, cfg: LeRobotExportConfig):
    """First pass, without loading any cloud: the episodes, the set sizes, and what is left out."""
    episodes: list[_Episode] = []
    skipped: list[str] = []
    max_n = max_k = 0
    for info in infos:
        counts: dict[int, int] = {}
        framed: dict[int, int] = {}
        for st in store.steps(info.id, load_observation=False):
            counts[st.key.trial] = counts.get(st.key.trial, 0) + 1
            framed[st.key.trial] = framed.get(st.key.trial, 0) + bool(st.has_frame)
            r = st.record
            max_n = max(max_n, len(r.candidates))
            max_k = max(max_k, 0 if r.stage1 is None else len(r.stage1.auxiliary))
            if cfg.n_candidates is not None and len(r.candidates) > cfg.n_candidates:
                raise InvalidRecordError(f"{st.key} has {len(r.candidates)} candidates, more than n_candidates="
                                         f"{cfg.n_candidates}: raise it (--candidates)")
            if cfg.n_auxiliary is not None and r.stage1 is not None and len(r.stage1.auxiliary) > cfg.n_auxiliary:
                raise InvalidRecordError(f"{st.key} has {len(r.stage1.auxiliary)} auxiliary actions, more than "
                                         f"n_auxiliary={cfg.n_auxiliary}: raise it (--auxiliary)")
        if not counts:
            if named:
                raise InvalidRecordError(f"session {info.id} has no recorded steps: nothing to export from it")
            skipped.append(f"session {info.id}: no recorded steps")
            continue
        task = _task_string(info.task)
        n_before = len(episodes)
        for tr in store.trials(info.id):
            n = counts.get(tr.index, 0)
            if n == 0:
                skipped.append(f"session {info.id} trial {tr.index}: no recorded steps")
            elif tr.outcome in UNUSABLE_OUTCOMES and not cfg.include_discarded:
                skipped.append(f"session {info.id} trial {tr.index}: ended as {tr.outcome.value} (--include-discarded "
                               "exports it)")
            else:
                episodes.append(_Episode(info, tr, n, task, framed.get(tr.index, 0)))
        if named and len(episodes) == n_before:
            raise InvalidRecordError(f"session {info.id} has no usable trials (all re-recorded or discarded): "
                                     "nothing to export from it; --include-discarded exports them")
    if not episodes:
        raise InvalidRecordError(f"nothing to export: the sessions ({', '.join(i.id for i in infos)}) have no "
                                 "recorded steps in usable trials")
    n = cfg.n_candidates if cfg.n_candidates is not None else max(DEFAULT_N_CANDIDATES, max_n)
    k = cfg.n_auxiliary if cfg.n_auxiliary is not None else max(DEFAULT_N_AUXILIARY, max_k)
    return episodes, n, k, skipped


def _video_plan(episodes: list[_Episode], cfg: LeRobotExportConfig):
    """Whether the export has the video feature, and the PyAV module when it has; refusals before writing."""
    framed = sum(e.framed for e in episodes)
    total = sum(e.length for e in episodes)
    if not cfg.video:
        return None, "left out on request (--no-video)" if framed else "no exported step has a camera frame"
    if framed == 0:
        return None, "no exported step has a camera frame"
    if framed < total:
        partly = [f"{e.info.id} trial {e.trial.index} ({e.framed} of {e.length})" for e in episodes
                  if e.framed < e.length]
        raise InvalidRecordError(
            f"{framed} of the {total} exported steps have a camera frame: a LeRobot video needs one for every "
            f"frame; steps without one are in {', '.join(partly[:5])}{' ...' if len(partly) > 5 else ''}. "
            "Export sessions recorded all with (or all without) frames (deformpam run --record-frames), or pass --no-video")
    try:
        import av
    except ImportError as e:
        raise InvalidRecordError(f"the exported steps have camera frames, and writing them as video needs PyAV, "
                                 f"which is not installed ({e}): {VIDEO_FIX}; or pass --no-video to export "
                                 "without the video") from None
    return av, None


_MB = 1024 * 1024  # bytes in a max_video_file_mb (a test makes it smaller)


class _VideoWriter:
    """observation.images.color's mp4 files: episodes appended to the open file, which is closed at an
    episode boundary past max_video_file_mb; frame p of a file has pts p in time base 1 / fps."""

    def __init__(self, av, root: Path, cfg: LeRobotExportConfig) -> None:
        self.av, self.root, self.cfg = av, root, cfg
        self.chunk = self.file = 0
        self.container = self.stream = None
        self.frames = self.bytes = self.files = 0
        self.shape: tuple[int, int] | None = None
        self.moments = _Moments()

    def start_episode(self) -> tuple[int, int, float]:
        """(chunk, file, from_timestamp) of the episode about to be added."""
        if self.container is not None and self.bytes > self.cfg.max_video_file_mb * _MB:
            self._close()
            self.chunk, self.file = (self.chunk + 1, 0) if self.file == self.cfg.chunks_size - 1 \
                else (self.chunk, self.file + 1)
        return self.chunk, self.file, self.frames / self.cfg.fps

    def add(self, color: np.ndarray, where: str) -> None:
        color = np.ascontiguousarray(color, np.uint8)
        h, w = color.shape[:2]
        if self.shape is None:
            self.shape = (h, w)
        elif (h, w) != self.shape:
            raise InvalidRecordError(f"{where}'s colour frame is {w} x {h}, the earlier ones {self.shape[1]} x "
                                     f"{self.shape[0]}: one video needs one size; pass --no-video")
        if self.container is None:
            path = self.root / VIDEO_PATH.format(video_key=VIDEO_KEY, chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.container = self.av.open(str(path), "w")
            self.stream = self.container.add_stream(VIDEO_CODEC, rate=self.cfg.fps)
            self.stream.width, self.stream.height, self.stream.pix_fmt = w, h, VIDEO_PIX_FMT
            self.stream.options = dict(VIDEO_OPTIONS)
        vf = self.av.VideoFrame.from_ndarray(color, format="rgb24")
        vf.pts = self.frames
        self._mux(self.stream.encode(vf))
        self.frames += 1
        self.moments.update(color.reshape(-1, 3).astype(np.float64) / 255.0)

    def end_timestamp(self) -> float:
        return self.frames / self.cfg.fps

    def _mux(self, packets) -> None:
        for pkt in packets:
            self.bytes += pkt.size
            self.container.mux(pkt)

    def _close(self) -> None:
        self._mux(self.stream.encode())
        self.container.close()
        self.container = self.stream = None
        self.files += 1
        self.frames = self.bytes = 0  # the next episode starts the next file at 0 s

    def close(self) -> None:
        if self.container is not None:
            self._close()

    def feature_info(self) -> dict:
        h, w = self.shape
        return {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                "description": "The camera's colour frame (RGB, uint8 decoded) at this state, before the step; "
                               "see the video notes (deformpam.video).",
                "info": {"video.height": h, "video.width": w, "video.codec": "h264", "video.pix_fmt": VIDEO_PIX_FMT,
                         "video.is_depth_map": False, "video.fps": self.cfg.fps, "video.channels": 3,
                         "has_audio": False}}

    def stats(self) -> dict:
        return {k: [[[x]] for x in v] if k != "count" else v for k, v in self.moments.to_json().items()}


def export_lerobot(store: StoreReader, directory: str | os.PathLike, *, sessions: Sequence[str] | None = None,
                   task: str | None = None, config: LeRobotExportConfig | None = None,
                   force: bool = False) -> LeRobotExportReport:
    """Write the trials of ``sessions`` (ids or unique prefixes; all of ``task``'s sessions when None) as
    a LeRobotDataset v3.0 in ``directory``.

    ``directory`` must be new or empty; with ``force`` an earlier LeRobot export there (a folder with
    meta/info.json) is replaced, anything else is still refused. The dataset is built in a hidden
    sibling folder and renamed at the end, so an interrupted export leaves nothing half-written. A step
    whose observation cannot be read stops the export with its name. The store is only read.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    cfg = config or LeRobotExportConfig()
    out = Path(directory)
    _check_out(out, store, force)
    infos, named = _select_sessions(store, sessions, task)
    episodes, n, k, skipped = _plan(store, infos, named, cfg)
    av, no_video = _video_plan(episodes, cfg)
    feats = _features(cfg.n_points, n, k)
    task_strings = list(dict.fromkeys(e.task for e in episodes))
    bytes_per_frame = sum(int(np.prod(f.shape)) * (1 if f.dtype == "bool" else 4 if f.dtype == "float32" else 8)
                          for f in feats)
    frames_per_file = max(1, (cfg.max_file_mb * 1024 * 1024) // bytes_per_frame)

    # Built in a hidden sibling, fsynced, renamed to `out` at the end; an earlier export there (--force) goes first.
    with atomic_folder(out, replace=shutil.rmtree) as tmp:
        moments = {f.name: _Moments() for f in feats if f.stats is not None}
        ep_rows: list[dict] = []
        finals: list[tuple[int, np.ndarray, int]] = []  # (episode, (P, 6) cloud, recorded points)
        chunk = file = 0
        buffer: list[dict[str, np.ndarray]] = []
        index = 0
        n_files = 0
        video = None if av is None else _VideoWriter(av, tmp, cfg)

        def flush() -> None:
            nonlocal n_files
            if not buffer:
                return
            cols = {f.name: np.stack([fr[f.name] for fr in buffer]) for f in feats}
            for f in feats:
                if f.stats is not None:
                    moments[f.name].update(_stat_samples(f, cols))
            _write_parquet(pa, pq, tmp / DATA_PATH.format(chunk_index=chunk, file_index=file),
                           {f.name: _column(pa, f, cols[f.name]) for f in feats})
            buffer.clear()
            n_files += 1

        for ep_index, ep in enumerate(episodes):
            if buffer and len(buffer) + ep.length > frames_per_file:
                flush()
                chunk, file = (chunk + 1, 0) if file == cfg.chunks_size - 1 else (chunk, file + 1)
            start = index
            steps = list(_iter_steps(store, ep))
            if video is not None:
                v_chunk, v_file, v_from = video.start_episode()
            for i, st in enumerate(steps):
                if video is not None:
                    frame = st.record.observation.frame
                    if frame is None or st.key.index != i:  # a step gained or lost its frame since the plan
                        raise InvalidRecordError(f"{st.key}: no camera frame, or not the trial's step {i}: the "
                                                 "video needs one frame per step, in order; pass --no-video")
                    video.add(frame.color, str(st.key))
                fr = _frame(st, cfg, n, k)
                fr.update({"next.done": np.bool_(i == len(steps) - 1),
                           "timestamp": np.float32(st.key.index / cfg.fps), "frame_index": np.int64(st.key.index),
                           "episode_index": np.int64(ep_index), "index": np.int64(index),
                           "task_index": np.int64(task_strings.index(ep.task))})
                buffer.append(fr)
                index += 1
            final = store.load_final(ep.trial)
            if final is not None:
                cloud = final.cloud
                finals.append((ep_index, point_cloud_frame(cloud.points, cloud.colors, cfg.n_points,
                                                           _frame_seed(ep.info.id, ep.trial.index, "final")),
                               len(cloud)))
            ep_rows.append({"episode_index": ep_index, "tasks": [ep.task], "length": len(steps),
                            "data/chunk_index": chunk, "data/file_index": file,
                            "dataset_from_index": start, "dataset_to_index": index,
                            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                            "deformpam/session_id": ep.info.id, "deformpam/trial": ep.trial.index,
                            "deformpam/seed": ep.trial.seed,
                            "deformpam/outcome": None if ep.trial.outcome is None else ep.trial.outcome.value,
                            "deformpam/task": ep.info.task,
                            "deformpam/final_n_points": finals[-1][2] if final is not None else 0})
            if video is not None:
                ep_rows[-1].update({f"videos/{VIDEO_KEY}/chunk_index": v_chunk, f"videos/{VIDEO_KEY}/file_index": v_file,
                                    f"videos/{VIDEO_KEY}/from_timestamp": v_from,
                                    f"videos/{VIDEO_KEY}/to_timestamp": video.end_timestamp()})
        flush()
        if video is not None:
            video.close()
        _write_finals(pa, pq, tmp / FINALS_PATH, finals, cfg.n_points)

        _write_parquet(pa, pq, tmp / EPISODES_PATH.format(chunk_index=0, file_index=0), _episodes_columns(pa, ep_rows))
        cols, meta = _tasks_table(pa, task_strings)
        _write_parquet(pa, pq, tmp / TASKS_PATH, cols, meta)
        stats = {name: m.to_json() for name, m in moments.items() if m.count}
        if video is not None:
            stats[VIDEO_KEY] = video.stats()
        _write_json(tmp / STATS_PATH, stats)
        info = _info(feats, cfg, len(episodes), index, task_strings, infos, episodes, n, k,
                     None if video is None else video.feature_info(), no_video)
        _write_json(tmp / INFO_PATH, info)
        (tmp / "README.md").write_text(_readme(info, feats), encoding="utf-8")
    return LeRobotExportReport(out, tuple(dict.fromkeys(e.info.id for e in episodes)), len(episodes), index,
                               tuple(task_strings), n_files, cfg.n_points, n, k, tuple(skipped),
                               0 if video is None else video.files)


def _write_finals(pa, pq, path: Path, finals: list[tuple[int, np.ndarray, int]], p: int) -> None:
    """deformpam/final_observations.parquet: one row per episode with a final cloud (written even when empty)."""
    cloud = _Feature("observation.point_cloud", "float32", (p, 6), None, "")
    points = np.stack([f[1] for f in finals]) if finals else np.zeros((0, p, 6), np.float32)
    _write_parquet(pa, pq, path, {
        "episode_index": pa.array([f[0] for f in finals], pa.int64()),
        "observation.point_cloud": _column(pa, cloud, points),
        "observation.n_points": pa.array([f[2] for f in finals], pa.int64()),
    })


def _iter_steps(store: StoreReader, ep: _Episode) -> Iterable[StoredStep]:
    # Only the steps the plan counted: a trial still being recorded may have gained some since.
    return itertools.islice(store.steps(ep.info.id, trial=ep.trial.index, load_observation=True), ep.length)


def _episodes_columns(pa, rows: list[dict]) -> dict:
    cols: dict = {}
    for key in rows[0]:
        vals = [r[key] for r in rows]
        if key == "tasks":
            cols[key] = pa.array(vals, pa.list_(pa.string()))
        elif key in ("deformpam/session_id", "deformpam/outcome", "deformpam/task"):
            cols[key] = pa.array(vals, pa.string())
        elif key.endswith("_timestamp"):
            cols[key] = pa.array(vals, pa.float64())
        else:
            cols[key] = pa.array(vals, pa.int64())
    return cols


def _write_json(path: Path, value) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value, indent=2, allow_nan=False) + "\n", encoding="utf-8")


def _info(feats: list[_Feature], cfg: LeRobotExportConfig, n_episodes: int, n_frames: int, tasks: list[str],
          infos: list[SessionInfo], episodes: list[_Episode], n: int, k: int, video: dict | None = None,
          no_video: str | None = None) -> dict:
    used = {e.info.id for e in episodes}
    features = {f.name: f.info() for f in feats}
    if video is not None:  # after the point cloud, as LeRobot lists cameras among the observations
        items = list(features.items())
        features = dict(items[:2] + [(VIDEO_KEY, video)] + items[2:])
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "deformpam",
        "total_episodes": n_episodes,
        "total_frames": n_frames,
        "total_tasks": len(tasks),
        "chunks_size": cfg.chunks_size,
        "data_files_size_in_mb": cfg.max_file_mb,
        "video_files_size_in_mb": cfg.max_video_file_mb,
        "fps": cfg.fps,
        "splits": {"train": f"0:{n_episodes}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if video is not None else None,  # null: as LeRobot writes it without video
        "features": features,
        "deformpam": {
            "format": FORMAT, "format_version": FORMAT_VERSION, "exported": time.time(),
            "exported_by": str(code_version()),
            "video": VIDEO if video is not None else NO_VIDEO.format(why=no_video),
            "final_observations": FINAL_OBSERVATIONS, "final_observations_path": FINALS_PATH,
            "n_points": cfg.n_points, "n_candidates": n, "n_auxiliary": k,
            "padding": ("Sets that vary per step are padded to a fixed size: candidates.* to n_candidates, "
                        "annotation.auxiliary to n_auxiliary (zeros, with a mask: *_mask False), "
                        "annotation.ranking with -1. Single actions that may be absent (action, annotation.a0, "
                        "annotation.ranking_a0) are zeros with a mask (decision.executed, annotation.a0_mask, "
                        "annotation.ranking_a0_mask)."),
            "stats": ("meta/stats.json has min, max, mean, std and count for the float features and the integer "
                      "columns; masks and index-valued features (decision.*, annotation.ranking) have none. "
                      "Per element over frames, except observation.point_cloud (pooled over points: shape (6,)), "
                      "candidates.actions / annotation.auxiliary (pooled over the real entries: (2, 3)) and "
                      "candidates.rewards (over the real entries: (1,)); each broadcasts against its feature. "
                      "Masked-out values are left out; count is the number of values each statistic is over."),
            "sessions": [_session_json(i) for i in infos if i.id in used],
        },
    }


def _readme(info: dict, feats: list[_Feature]) -> str:  # feats: unused, the table is info.json's
    d = info["deformpam"]
    lines = [
        "---", "tags:", "- LeRobot", "- deformpam", "---", "",
        "# deformpam sessions as a LeRobotDataset v3.0", "",
        f"{info['total_episodes']} episodes (recorded trials), {info['total_frames']} frames (states), "
        f"{info['total_tasks']} task(s), written by `deformpam sessions export ... --format lerobot` "
        f"({d['exported_by']}). Sessions: {', '.join(s['id'] for s in d['sessions'])}.", "",
        "Each frame is one state of a trial: the observed point cloud, the candidates the policy proposed with "
        "their rewards, the operator's decision and the executed action, and the annotations that teach the "
        "policy (stage 1: a0 and auxiliary actions; stage 2: a ranking of the candidates).", "",
        "## Layout", "",
        "- `meta/info.json`: LeRobot's dataset info (codebase_version v3.0, fps, features with dtype, shape, names "
        "and a description, totals, path templates) and a `deformpam` block (sessions, padding, stats notes).",
        "- `meta/stats.json`: min / max / mean / std / count per numeric feature.",
        "- `meta/tasks.parquet`: the task strings (index `task`) and their `task_index`.",
        "- `meta/episodes/chunk-000/file-000.parquet`: one row per episode: `episode_index`, `tasks`, `length`, "
        "`data/chunk_index`, `data/file_index`, `dataset_from_index`, `dataset_to_index` (frame range, end "
        "exclusive), and `deformpam/session_id`, `deformpam/trial`, `deformpam/seed`, `deformpam/outcome`, "
        "`deformpam/task`, `deformpam/final_n_points`.",
        f"- `{info['data_path']}`: one row per frame.",
        *([f"- `{info['video_path']}`: the colour frames (`{VIDEO_KEY}`; meta/episodes' `videos/{VIDEO_KEY}/*` "
           "columns say where each episode is; below)."] if info["video_path"] else []),
        f"- `{d['final_observations_path']}`: each episode's final cloud, after its last step (below).", "",
        "## Features", "",
        "| feature | dtype | shape | meaning |", "| --- | --- | --- | --- |",
    ]
    lines += [f"| `{name}` | {f['dtype']} | {tuple(f['shape'])} | {f['description']} |"
              for name, f in info["features"].items()]
    lines += ["", "## Padding", "", d["padding"], "", "## Statistics", "", d["stats"], "", "## Video", "", d["video"], "",
              "## Final observations", "", d["final_observations"], "",
              "## Reading it with pyarrow", "", "```python", "import pyarrow.parquet as pq",
              "t = pq.read_table('data/chunk-000/file-000.parquet')",
              "import numpy as np",
              "cands = np.array(t.column('candidates.actions').to_pylist(), np.float32)  # (frames, N, 2, 3)",
              "mask = np.array(t.column('candidates.mask').to_pylist())                  # (frames, N)",
              "```", ""]
    return "\n".join(lines)


def is_lerobot_dataset(directory: str | os.PathLike) -> bool:
    """Whether ``directory`` holds a LeRobot dataset (meta/info.json with a codebase_version)."""
    p = Path(directory) / INFO_PATH
    try:
        return "codebase_version" in json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False


__all__ = ["CODEBASE_VERSION", "DEFAULT_N_POINTS", "LeRobotExportConfig", "LeRobotExportReport", "export_lerobot",
           "is_lerobot_dataset", "point_cloud_frame", "read_feature"]
