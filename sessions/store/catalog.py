"""The catalogue of sessions: creating one, and finding them by id, by prefix or by what they recorded.

The other parts ask it for a session's ``SessionInfo`` (``get_session``) before they write: its
primitive and params decode and check their records. Sessions never change once created, so each
is read from the database once per open store.
"""

from __future__ import annotations

import json
import re
import secrets
import sqlite3
import time
from collections.abc import Sequence
from datetime import datetime

from hardware.files import ensure_dir
from hardware.primitives import PrimitiveKind, PrimitiveParams
from hardware.version import code_version as running_code_version  # `code_version` is a field name here
from sessions import codec
from sessions.errors import CorruptRecordError, DuplicateError, InvalidRecordError, UnknownSessionError
from sessions.records import SessionInfo, SessionMode
from sessions.store.core import StoreCore
from sessions.store.journal import append_event

ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")  # session ids, target tasks and objects: folder names
_SESSION_COLS = "id, task, mode, operator, primitive, params_json, cell_hash, policy_json, code_version, created, notes"


def check_session_id(session_id: str) -> str:
    """Session ids name folders: letters, digits, '.', '_', '-' only."""
    if not isinstance(session_id, str) or not ID_RE.match(session_id):
        raise InvalidRecordError(
            f"session id must be 1-128 letters, digits, '.', '_' or '-' (not starting with a symbol), got {session_id!r}"
        )
    return session_id


def check_primitive(info: SessionInfo, prim: PrimitiveKind | None, what: str) -> None:
    """A session records one primitive: refuse an action of another (steps and annotations alike)."""
    if prim is not None and prim is not info.primitive:
        raise InvalidRecordError(
            f"{what} uses primitive '{prim.value}', but session {info.id} ({info.task}) uses '{info.primitive.value}'"
        )


def _to_timestamp(value: float | datetime | None) -> float | None:
    if value is None:
        return None
    if isinstance(value, datetime):
        return value.timestamp()  # naive datetimes are local time
    return float(value)


def _session_from_row(row: tuple) -> SessionInfo:
    sid = row[0]
    try:
        return SessionInfo(
            id=sid, task=row[1], mode=SessionMode(row[2]), operator=row[3], primitive=PrimitiveKind(row[4]),
            params=codec.params_from_json(json.loads(row[5])), cell_hash=row[6], policy=json.loads(row[7]),
            code_version=row[8], created=float(row[9]), notes=row[10],
        )
    except (ValueError, TypeError, KeyError) as exc:
        raise CorruptRecordError(f"session {sid}: its record does not decode ({exc})") from None


class SessionCatalog:
    """``store.catalog``: the ``sessions`` table."""

    def __init__(self, core: StoreCore):
        self._core = core
        self._sessions: dict[str, SessionInfo] = {}

    def create_session(self, task, mode: SessionMode | str, operator: str, *, cell_hash: str | None = None,
                       policy: dict[str, str] | None = None, code_version: str | None = None, notes: str = "",
                       session_id: str | None = None, created: float | None = None,
                       primitive: PrimitiveKind | None = None, params: PrimitiveParams | None = None) -> SessionInfo:
        """Start a session. ``task``: a task name or TaskSpec (its primitive and params are recorded)."""
        from hardware.tasks import TaskSpec, get_task

        if isinstance(task, TaskSpec):
            spec = task
        elif primitive is not None and params is not None:
            spec = None  # e.g. an import of a task this version does not know
        else:
            spec = get_task(task)
        task_name = spec.name if spec is not None else str(task)
        prim = PrimitiveKind(primitive) if primitive is not None else spec.primitive
        prm = params if params is not None else spec.params
        try:
            mode = SessionMode(mode)
        except ValueError:
            raise InvalidRecordError(f"mode must be one of {[m.value for m in SessionMode]}, got {mode!r}") from None
        if not isinstance(operator, str) or not operator.strip():
            raise InvalidRecordError(f"operator must be a non-empty name, got {operator!r}")
        policy = dict(policy or {})
        for k, v in policy.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise InvalidRecordError(f"policy identities map role names to strings, got {k!r}: {v!r}")
        created = time.time() if created is None else float(created)
        if session_id is None:
            stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(created))
            session_id = f"{stamp}-{re.sub(r'[^A-Za-z0-9]+', '', task_name) or 'task'}-{secrets.token_hex(3)}"
        check_session_id(session_id)
        info = SessionInfo(
            id=session_id, task=task_name, mode=mode, operator=operator, primitive=prim, params=prm,
            cell_hash=cell_hash, policy=policy, code_version=code_version or str(running_code_version()),
            created=created, notes=notes,
        )
        try:
            with self._core.tx() as c:
                c.execute(
                    "INSERT INTO sessions (id, task, mode, operator, primitive, params_json, cell_hash, policy_json, "
                    "code_version, created, notes) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (info.id, info.task, info.mode.value, info.operator, info.primitive.value,
                     codec.dumps(codec.params_to_json(info.params)), info.cell_hash, codec.dumps(info.policy),
                     info.code_version, info.created, info.notes),
                )
                append_event(c, info.id, created, "session_created",
                             {"task": info.task, "mode": info.mode.value, "operator": info.operator})
        except sqlite3.IntegrityError:
            raise DuplicateError(f"a session with id {session_id!r} already exists in {self._core.root}") from None
        ensure_dir(self._core.blob_dir(info.id))
        self._sessions[info.id] = info
        return info

    def get_session(self, session_id: str) -> SessionInfo:
        if session_id in self._sessions:
            return self._sessions[session_id]
        row = self._core.query_one(f"SELECT {_SESSION_COLS} FROM sessions WHERE id = ?", (session_id,))
        if row is None:
            raise UnknownSessionError(f"no session {session_id!r} in {self._core.root}")
        info = _session_from_row(row)
        self._sessions[session_id] = info
        return info

    def resolve_session_id(self, prefix: str) -> str:
        """The one session whose id is ``prefix`` or starts with it (so the CLI accepts short ids)."""
        if self._core.query_one("SELECT 1 FROM sessions WHERE id = ?", (prefix,)):
            return prefix
        like = prefix.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%"
        rows = [r[0] for r in self._core.query("SELECT id FROM sessions WHERE id LIKE ? ESCAPE '\\' ORDER BY id",
                                               (like,))]
        if not rows:
            raise UnknownSessionError(f"no session {prefix!r} in {self._core.root}")
        if len(rows) > 1:
            raise UnknownSessionError(f"session id {prefix!r} is ambiguous: {', '.join(rows[:5])}{' ...' if len(rows) > 5 else ''}")
        return rows[0]

    def list_sessions(self, *, task: str | None = None, operator: str | None = None,
                      since: float | datetime | None = None, until: float | datetime | None = None,
                      session_ids: Sequence[str] | None = None) -> list[SessionInfo]:
        """Sessions, oldest first; ``since`` inclusive, ``until`` exclusive (Unix seconds or datetimes)."""
        where, args = [], []
        if task is not None:
            where.append("task = ?")
            args.append(task)
        if operator is not None:
            where.append("operator = ?")
            args.append(operator)
        if since is not None:
            where.append("created >= ?")
            args.append(_to_timestamp(since))
        if until is not None:
            where.append("created < ?")
            args.append(_to_timestamp(until))
        if session_ids is not None:
            ids = list(session_ids)
            if not ids:
                return []
            where.append(f"id IN ({', '.join('?' * len(ids))})")
            args += ids
        sql = f"SELECT {_SESSION_COLS} FROM sessions"
        if where:
            sql += " WHERE " + " AND ".join(where)
        return [_session_from_row(r) for r in self._core.query(sql + " ORDER BY created, id", tuple(args))]
