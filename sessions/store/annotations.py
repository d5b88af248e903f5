"""Annotations of recorded steps: the stage-1 label (a0 and auxiliary actions) and the stage-2 ranking.

Revisions are added, never overwritten (``annotations.revision`` counts from 1), so a relabelled
step keeps its history; reading a step shows its latest revision of each kind.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence

from hardware.annotation import RankingAnnotation
from hardware.primitives import Action
from sessions import codec
from sessions.errors import CorruptRecordError, InvalidRecordError, UnknownSessionError
from sessions.protocols import SessionLookup
from sessions.records import AnnotationKind, AnnotationRevision, Stage1Annotation, StepKey
from sessions.store.catalog import check_primitive
from sessions.store.core import StoreCore


def annotation_to_json(kind: AnnotationKind, value) -> dict | None:
    """The ``value_json`` of an annotation row (None: a retraction)."""
    return codec.stage1_to_json(value) if kind is AnnotationKind.STAGE1 else codec.ranking_to_json(value)


class Annotations:
    """``store.annotations``: the ``annotations`` table (a step recorded with its annotations writes
    their first revisions itself, in the step's transaction)."""

    def __init__(self, core: StoreCore, sessions: SessionLookup):
        self._core = core
        self._sessions = sessions

    def annotate(self, key: StepKey, kind: AnnotationKind | str, value, author: str = "",
                 created: float | None = None) -> AnnotationRevision:
        """Add a revision (the next number) of a step's annotation; ``value`` None retracts it."""
        try:
            kind = AnnotationKind(kind)
        except ValueError:
            raise InvalidRecordError(f"annotation kind must be one of {[k.value for k in AnnotationKind]}, got {kind!r}") from None
        info = self._sessions.get_session(key.session_id)
        if kind is AnnotationKind.STAGE1:
            if value is not None and not isinstance(value, Stage1Annotation):
                raise InvalidRecordError(f"a stage1 annotation is a Stage1Annotation, got {type(value).__name__}")
            if value is not None and value.actions:
                check_primitive(info, value.actions[0].primitive, f"stage-1 annotation of {key}")
        else:
            if value is not None and not isinstance(value, RankingAnnotation):
                raise InvalidRecordError(f"a ranking annotation is a RankingAnnotation, got {type(value).__name__}")
            if value is not None and value.a0 is not None:
                check_primitive(info, value.a0.primitive, f"ranking a0 of {key}")
        created = time.time() if created is None else float(created)
        author = str(author or info.operator)
        payload = codec.dumps(annotation_to_json(kind, value))
        with self._core.tx() as c:
            row = c.execute("SELECT n_candidates FROM steps WHERE session_id = ? AND trial = ? AND idx = ?",
                            (key.session_id, key.trial, key.index)).fetchone()
            if row is None:
                raise UnknownSessionError(f"no step {key} to annotate")
            if kind is AnnotationKind.RANKING and value is not None and value.n_candidates != row[0]:
                raise InvalidRecordError(f"ranking judges {value.n_candidates} candidates, {key} has {row[0]}")
            rev = c.execute(
                "SELECT COALESCE(MAX(revision), 0) + 1 FROM annotations WHERE session_id = ? AND trial = ? AND step = ? AND kind = ?",
                (key.session_id, key.trial, key.index, kind.value),
            ).fetchone()[0]
            c.execute(
                "INSERT INTO annotations (session_id, trial, step, kind, revision, created, author, value_json) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (key.session_id, key.trial, key.index, kind.value, rev, created, author, payload),
            )
        return AnnotationRevision(key, kind, rev, created, author, value)

    def annotate_stage1(self, key: StepKey, value: Stage1Annotation | None, author: str = "") -> AnnotationRevision:
        return self.annotate(key, AnnotationKind.STAGE1, value, author)

    def annotate_ranking(self, key: StepKey, value: RankingAnnotation | None, author: str = "") -> AnnotationRevision:
        return self.annotate(key, AnnotationKind.RANKING, value, author)

    def add_auxiliary(self, key: StepKey, actions: Sequence[Action], author: str = "") -> AnnotationRevision:
        """A new stage-1 revision: the latest one (or none) with ``actions`` appended to its auxiliary actions."""
        hist = self.annotation_history(key, AnnotationKind.STAGE1)
        base = hist[-1].value if hist and hist[-1].value is not None else Stage1Annotation(None)
        return self.annotate_stage1(key, Stage1Annotation(base.a0, base.auxiliary + tuple(actions)), author)

    def annotation_history(self, key: StepKey, kind: AnnotationKind | str) -> tuple[AnnotationRevision, ...]:
        """Every revision of a step's annotation, oldest first (the last is what reading shows)."""
        kind = AnnotationKind(kind)
        info = self._sessions.get_session(key.session_id)
        rows = self._core.query(
            "SELECT revision, created, author, value_json FROM annotations WHERE session_id = ? AND trial = ? AND step = ? "
            "AND kind = ? ORDER BY revision",
            (key.session_id, key.trial, key.index, kind.value),
        )
        if not rows and not self._core.query_one("SELECT 1 FROM steps WHERE session_id = ? AND trial = ? AND idx = ?",
                                                 (key.session_id, key.trial, key.index)):
            raise UnknownSessionError(f"no step {key}")
        out = []
        for rev, created, author, value in rows:
            try:
                d = json.loads(value)
                v = codec.stage1_from_json(d, info.params) if kind is AnnotationKind.STAGE1 else codec.ranking_from_json(d, info.params)
            except (ValueError, TypeError, KeyError) as exc:
                raise CorruptRecordError(f"{key}: {kind.value} revision {rev} does not decode ({exc})", key) from None
            out.append(AnnotationRevision(key, kind, int(rev), float(created), author, v))
        return tuple(out)
