"""Captured targets (decision 0068): a task's goal shape for one object, one cloud per capture, kept
append-only so the latest capture wins and the earlier ones stay for the record.
"""

from __future__ import annotations

import dataclasses
import secrets
import time

from hardware.cloud import PointCloud
from hardware.files import atomic_write, ensure_dir
from sessions import codec
from sessions.errors import InvalidRecordError
from sessions.protocols import SessionLookup
from sessions.records import Observation, TargetInfo
from sessions.store.catalog import ID_RE
from sessions.store.core import StoreCore
from sessions.store.journal import append_event

_TARGET_COLS = "id, task, object, created, note, session_id, n_points, blob, blob_sha256"


def _task_name(task) -> str:
    from hardware.tasks import TaskSpec  # at first use, as the store always imported it

    return task.name if isinstance(task, TaskSpec) else str(task)


class TargetShelf:
    """``store.target_shelf``: the ``targets`` table and the clouds under ``targets/``."""

    def __init__(self, core: StoreCore, sessions: SessionLookup):
        self._core = core
        self._sessions = sessions

    def save_target(self, task, object_name: str, cloud: PointCloud, note: str = "", *,
                    session_id: str | None = None, created: float | None = None) -> TargetInfo:
        """Record ``cloud`` as the newest target of ``object_name`` in ``task`` (earlier ones are kept).

        The blob is written (temporary name, fsync, rename) inside the row's transaction, before it
        commits, so a crash leaves at most an unreferenced file and a repair (which holds the write
        lock) never sees it without its row. With ``session_id`` the capture is also logged there."""
        task_name = _task_name(task)
        for what, name in (("task", task_name), ("object name", object_name)):
            if not isinstance(name, str) or not ID_RE.match(name):
                raise InvalidRecordError(f"target {what} must be 1-128 letters, digits, '.', '_' or '-', got {name!r}")
        if not isinstance(cloud, PointCloud):
            raise InvalidRecordError(f"a target is a hardware.cloud.PointCloud, got {type(cloud).__name__}")
        if len(cloud) == 0:
            raise InvalidRecordError(f"refusing an empty cloud as the target of {task_name}/{object_name}")
        if not isinstance(note, str):
            raise InvalidRecordError(f"a target note is a string, got {type(note).__name__}")
        if session_id is not None:
            self._sessions.get_session(session_id)
        created = time.time() if created is None else float(created)
        data = codec.npz_bytes(codec.observation_arrays(Observation(cloud)))
        digest = codec.sha256(data)
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(created))
        rel = f"targets/{task_name}/{object_name}/{stamp}-{secrets.token_hex(4)}.npz"
        path = self._core.root / rel
        with self._core.tx() as c:
            ensure_dir(path.parent)
            atomic_write(path, data)
            cur = c.execute(
                "INSERT INTO targets (task, object, created, note, session_id, blob, blob_sha256, n_points) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (task_name, object_name, created, note, session_id, rel, digest, len(cloud)),
            )
            tid = int(cur.lastrowid)
            if session_id is not None:
                append_event(c, session_id, created, "target_captured",
                             {"target": tid, "task": task_name, "object": object_name, "n_points": len(cloud),
                              "note": note})
        return TargetInfo(tid, task_name, object_name, created, note, session_id, len(cloud), rel, digest, cloud)

    def _from_row(self, row: tuple, load: bool) -> TargetInfo:
        info = TargetInfo(int(row[0]), row[1], row[2], float(row[3]), row[4], row[5], int(row[6]), row[7], row[8])
        return dataclasses.replace(info, cloud=self.load_target(info)) if load else info

    def targets(self, task, object_name: str | None = None, load: bool = False) -> list[TargetInfo]:
        """Every captured target of ``task`` (of one object when given), oldest first."""
        sql, args = f"SELECT {_TARGET_COLS} FROM targets WHERE task = ?", [_task_name(task)]
        if object_name is not None:
            sql += " AND object = ?"
            args.append(object_name)
        return [self._from_row(r, load) for r in self._core.query(sql + " ORDER BY id", tuple(args))]

    def latest_target(self, task, object_name: str, load: bool = True) -> TargetInfo | None:
        """The newest capture for ``object_name`` in ``task`` (its cloud loaded), or None if none was captured."""
        row = self._core.query_one(f"SELECT {_TARGET_COLS} FROM targets WHERE task = ? AND object = ? "
                                   "ORDER BY id DESC LIMIT 1", (_task_name(task), object_name))
        return None if row is None else self._from_row(row, load)

    def load_target(self, target: TargetInfo) -> PointCloud:
        """A target's cloud; a missing or damaged blob raises an error naming the target."""
        where = f"target {target.id} ({target.task}/{target.object})"
        return self._core.read_observation(target.blob, target.blob_sha256, where, "blob holds").cloud
