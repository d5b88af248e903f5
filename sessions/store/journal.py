"""The event journal: each session's log of what happened besides its steps (mode switches, stops,
faults, target captures, trial starts and ends, recoveries).

The other parts add their events inside their own transactions (``append_event``), so an event
commits with the change it describes or not at all.
"""

from __future__ import annotations

import json
import sqlite3
import time as _time

from sessions import codec
from sessions.errors import InvalidRecordError
from sessions.protocols import SessionLookup
from sessions.records import Event, check_json_dict
from sessions.store.core import StoreCore


def append_event(conn: sqlite3.Connection, session_id: str, t: float, kind: str, payload: dict,
                 trial: int | None = None, step: int | None = None) -> int:
    """Inside the caller's transaction: one row of ``events``; its id."""
    cur = conn.execute(
        "INSERT INTO events (session_id, time, kind, trial, step, payload_json) VALUES (?, ?, ?, ?, ?, ?)",
        (session_id, t, kind, trial, step, codec.dumps(payload)),
    )
    return int(cur.lastrowid)


class Journal:
    """``store.journal``: the ``events`` table."""

    def __init__(self, core: StoreCore, sessions: SessionLookup):
        self._core = core
        self._sessions = sessions

    def log_event(self, session_id: str, kind: str, payload: dict | None = None, *, trial: int | None = None,
                  step: int | None = None, time: float | None = None) -> Event:
        """Append to the session's event log (mode changes, stops, faults, target captures, ...)."""
        self._sessions.get_session(session_id)
        if not isinstance(kind, str) or not kind:
            raise InvalidRecordError(f"event kind must be a non-empty string, got {kind!r}")
        payload = check_json_dict(payload or {}, f"payload of event {kind!r}")
        t = _time.time() if time is None else float(time)
        with self._core.tx() as c:
            eid = append_event(c, session_id, t, kind, payload, trial, step)
        return Event(session_id, eid, t, kind, trial, step, payload)

    def events(self, session_id: str) -> list[Event]:
        """The session's events, in the order they were logged."""
        self._sessions.get_session(session_id)
        rows = self._core.query("SELECT id, time, kind, trial, step, payload_json FROM events WHERE session_id = ? "
                                "ORDER BY id", (session_id,))
        return [Event(session_id, r[0], r[1], r[2], r[3], r[4], json.loads(r[5])) for r in rows]
