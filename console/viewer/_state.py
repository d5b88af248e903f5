"""The viewer's scene description: one frozen value that the app and the browser share.

Everything the viewer draws is derived from a ``ViewerState``; every operator action in
the browser produces a new ``ViewerState`` through the pure transitions below (``select``,
``rank``, ``undo_rank``, ``rest_unrankable``, ``add_pick`` ...). Keeping the transitions
pure lets tests check the ranking and picking rules without a server or a browser. The
ranking rules are not the viewer's own: its ranking fields form a ``console.judgement.Judgement``
(``ViewerState.judgement``), whose transitions the Textual app applies to its key presses too.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from console.judgement import Judgement, Refusal
from console.viewer._plan import PlanSketch
from hardware.cloud import PointCloud
from hardware.primitives import PrimitiveKind
from hardware.tasks import TABLE, TaskSpec

ColorMode = Literal["true", "height"]
PickPurpose = Literal["override", "a0"]
METRIC_NAMES = ("iou", "coverage", "emd")


ViewerInputError = Refusal
"""An operator action the viewer refuses (a repeated ranking click, a third pick point): the viewer's
name for ``console.judgement.Refusal``, the one refusal the app and the viewer share. The message is
meant for the operator; the state is left unchanged."""


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _metrics_dict(m: Any) -> dict[str, float]:
    """Accept ``hardware.metrics.Metrics`` (anything with ``to_dict``) or a mapping, without
    importing ``hardware.metrics`` (it pulls in POT and torch, seconds of start-up)."""
    d = m.to_dict() if hasattr(m, "to_dict") else dict(m)
    out = {}
    for k, v in d.items():
        v = float(v)
        if not np.isfinite(v):
            raise ValueError(f"metrics_history has a non-finite {k}={v!r}")
        out[str(k)] = v
    return out


@dataclass(frozen=True, eq=False)
class ViewerState:
    """What the viewer shows, as plain data (metres, world frame).

    cloud: the segmented object cloud (points float32 (P, 3), colours uint8 (P, 3) or None).
    after: review mode's view of the state after the step: its cloud, drawn over ``cloud`` in one
        colour (None: nothing to compare).
    color_mode: "true" = the cloud's own colours (grey when it has none); "height" = by z.
    task: the task (workspace box, target, primitive, max steps); None draws no workspace.
    target: the target overlay, float32 (M, 3); None = ``task.target_points()``, moved to the
        cloud's xy centroid when the task's target floats (``task.align == "centroid"``).
    show_target: whether the target overlay is drawn.
    primitive: the candidates' primitive; None = the task's.
    candidates: float32 (n, 2, 3), two points per candidate in ``primitive.roles`` order.
    rewards: float (n,) or None (no scorer): colours the glyphs on a colour map.
    ranks: 1 = best, per candidate; None = derived from rewards (highest first).
    safety_ok: per candidate True (passed), False (failed, drawn grey) or None (not checked);
        None for the whole field = nothing checked.
    safety_reasons: per candidate, why it failed ("" when it did not); None = no reasons.
    plans: per candidate, the ``PlanSketch`` of its checked plan (None: no ok verdict); None for
        the whole field = no plans. The selected candidate's plan is drawn.
    selected: index of the highlighted candidate, or None.
    ranking_active: the operator is ranking: candidate clicks append to ``ranking``.
    ranking: candidate indices ranked so far, best first. unrankable: indices set aside.
    picking: "override" / "a0" while the operator picks two cloud points; None otherwise.
    picked: float32 (k, 3), k <= 2, the points picked so far (first = first role).
    a0: the operator's annotated optimal action, float32 (2, 3) in role order, or None; drawn as
        its own glyph so the operator sees what the ranking will be paired against.
    a0_better: the operator judged a0 better than every candidate (needs ``a0``).
    step, max_steps: the step about to be taken (0-based count of steps done) and the
        trial's limit (None = the task's).
    mode: the console mode shown in the panel ("guided", "ranking", "autonomous", "review").
    metrics_history: metrics of the state after 0, 1, 2 ... steps (``Metrics`` or mappings
        with iou / coverage / emd); index 0 is the initial state.
    notes: extra (label, text) lines for the side panel (session, trial, checkpoint ...).
    message: one line for the operator (refusals, hints); "" for none.
    judgement: derived, not given: the ranking fields (ranking, unrankable, ranking_active, a0,
        a0_better) as a ``Judgement`` of the ``n`` candidates, validated by it; the ranking
        transitions below are its transitions.
    """

    cloud: PointCloud | None = None
    after: PointCloud | None = None
    color_mode: ColorMode = "true"
    task: TaskSpec | None = None
    target: np.ndarray | None = None
    show_target: bool = True
    primitive: PrimitiveKind | None = None
    candidates: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 3), np.float32))
    rewards: np.ndarray | None = None
    ranks: tuple[int, ...] | None = None
    safety_ok: tuple[bool | None, ...] | None = None
    safety_reasons: tuple[str, ...] | None = None
    plans: tuple[PlanSketch | None, ...] | None = None
    selected: int | None = None
    ranking_active: bool = False
    ranking: tuple[int, ...] = ()
    unrankable: tuple[int, ...] = ()
    picking: PickPurpose | None = None
    picked: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    a0: np.ndarray | None = None
    a0_better: bool = False
    step: int = 0
    max_steps: int | None = None
    mode: str = "guided"
    metrics_history: tuple[Mapping[str, float], ...] = ()
    notes: tuple[tuple[str, str], ...] = ()
    message: str = ""
    judgement: Judgement = field(init=False, repr=False)

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        if self.cloud is not None and not isinstance(self.cloud, PointCloud):
            raise ValueError(
                f"cloud must be a hardware.cloud.PointCloud or None, got {type(self.cloud).__name__}"
            )
        if self.after is not None and not isinstance(self.after, PointCloud):
            raise ValueError(f"after must be a hardware.cloud.PointCloud or None, got {type(self.after).__name__}")
        if self.color_mode not in ("true", "height"):
            raise ValueError(f"color_mode must be 'true' or 'height', got {self.color_mode!r}")
        if self.target is not None:
            tgt = np.array(self.target, dtype=np.float32)
            if tgt.ndim != 2 or tgt.shape[1] not in (2, 3):
                raise ValueError(f"target must have shape (M, 3), got {tgt.shape}")
            if tgt.shape[1] == 2:
                tgt = np.concatenate([tgt, np.zeros((len(tgt), 1), np.float32)], axis=1)
            set_("target", _readonly(tgt))
        if self.primitive is not None:
            set_("primitive", PrimitiveKind(self.primitive))

        cands = np.array(self.candidates, dtype=np.float32)
        if cands.size == 0:
            cands = cands.reshape(0, 2, 3)
        if cands.ndim != 3 or cands.shape[1:] != (2, 3):
            raise ValueError(f"candidates must have shape (n, 2, 3), got {cands.shape}")
        if not np.isfinite(cands).all():
            raise ValueError("candidates has a non-finite coordinate")
        set_("candidates", _readonly(cands))
        n = len(cands)
        if n and self.kind is None:
            raise ValueError("candidates need a primitive: set primitive or task")

        if self.rewards is not None:
            r = np.array(self.rewards, dtype=np.float64).reshape(-1)
            if r.shape != (n,):
                raise ValueError(f"rewards must have shape ({n},), got {r.shape}")
            if not np.isfinite(r).all():
                raise ValueError("rewards has a non-finite value")
            set_("rewards", _readonly(r))
        if self.ranks is not None:
            ranks = tuple(int(v) for v in self.ranks)
            if len(ranks) != n:
                raise ValueError(f"ranks must have {n} entries, got {len(ranks)}")
            set_("ranks", ranks)
        if self.safety_ok is not None:
            ok = tuple(None if v is None else bool(v) for v in self.safety_ok)
            if len(ok) != n:
                raise ValueError(f"safety_ok must have {n} entries, got {len(ok)}")
            set_("safety_ok", ok)
        if self.safety_reasons is not None:
            why = tuple(str(v) for v in self.safety_reasons)
            if len(why) != n:
                raise ValueError(f"safety_reasons must have {n} entries, got {len(why)}")
            set_("safety_reasons", why)
        if self.plans is not None:
            plans = tuple(self.plans)
            if len(plans) != n:
                raise ValueError(f"plans must have {n} entries, got {len(plans)}")
            if any(p is not None and not isinstance(p, PlanSketch) for p in plans):
                raise ValueError("plans entries must be PlanSketch or None (PlanSketcher.sketch(verdict))")
            set_("plans", plans)
        if self.selected is not None:
            sel = int(self.selected)
            if not 0 <= sel < n:
                raise ValueError(f"selected={sel} is outside 0..{n - 1}")
            set_("selected", sel)

        if self.picking not in (None, "override", "a0"):
            raise ValueError(f"picking must be None, 'override' or 'a0', got {self.picking!r}")
        picked = np.array(self.picked, dtype=np.float32).reshape(-1, 3)
        if len(picked) > 2:
            raise ValueError(f"picked holds at most 2 points, got {len(picked)}")
        if not np.isfinite(picked).all():
            raise ValueError("picked has a non-finite coordinate")
        set_("picked", _readonly(picked))
        if self.a0 is not None:
            a0 = np.array(getattr(self.a0, "points", self.a0), dtype=np.float32)
            if a0.shape != (2, 3) or not np.isfinite(a0).all():
                raise ValueError(f"a0 must be finite with shape (2, 3), got {a0.shape}")
            set_("a0", _readonly(a0))
        # The ranking rules are the Judgement's: it validates the indices (in range, none twice) and a0_better.
        j = Judgement(n=n, ranking=self.ranking, unrankable=self.unrankable, open=self.ranking_active,
                      a0=self.a0, a0_better=self.a0_better)
        set_("judgement", j)
        set_("ranking", j.ranking)
        set_("unrankable", j.unrankable)
        set_("ranking_active", j.open)
        set_("a0_better", j.a0_better)

        if int(self.step) < 0:
            raise ValueError(f"step must be >= 0, got {self.step}")
        set_("step", int(self.step))
        set_("metrics_history", tuple(_metrics_dict(m) for m in self.metrics_history))
        set_("notes", tuple((str(k), str(v)) for k, v in self.notes))
        set_("message", str(self.message))

    # ----- derived values -------------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of candidates."""
        return int(self.candidates.shape[0])

    @property
    def kind(self) -> PrimitiveKind | None:
        """The candidates' primitive (explicit, else the task's)."""
        if self.primitive is not None:
            return self.primitive
        return self.task.primitive if self.task is not None else None

    @property
    def reward_ranks(self) -> tuple[int, ...] | None:
        """``ranks`` if given, else 1 = highest reward (ties by index); None without rewards."""
        if self.ranks is not None:
            return self.ranks
        if self.rewards is None:
            return None
        order = np.argsort(-self.rewards, kind="stable")
        ranks = np.empty(self.n, dtype=int)
        ranks[order] = np.arange(1, self.n + 1)
        return tuple(int(v) for v in ranks)

    def is_unsafe(self, i: int) -> bool:
        """Whether candidate ``i`` failed its safety check (unchecked counts as not failed)."""
        return self.safety_ok is not None and self.safety_ok[i] is False

    def reason(self, i: int) -> str:
        """Why candidate ``i`` failed its safety check ("" when it did not or none is known)."""
        if self.safety_reasons is None:
            return "failed the safety check" if self.is_unsafe(i) else ""
        return self.safety_reasons[i] or ("failed the safety check" if self.is_unsafe(i) else "")

    @property
    def selected_plan(self) -> PlanSketch | None:
        """The selected candidate's plan sketch, or None (nothing selected, or no plan)."""
        if self.selected is None or self.plans is None:
            return None
        return self.plans[self.selected]

    @property
    def ranking_done(self) -> bool:
        """Every candidate is either ranked or set aside."""
        return self.judgement.ranking_done

    @property
    def target_points(self) -> np.ndarray | None:
        """The overlay's points (M, 3) float32, or None when there is no target to draw."""
        if self.target is not None:
            return self.target
        if self.task is None:
            return None
        tgt = np.asarray(self.task.target_points(), dtype=np.float32).reshape(-1, 3).copy()
        if len(tgt) == 0:
            return None
        # Same placement as hardware.metrics.aligned_targets: a floating target follows the
        # object's xy centroid (duplicated here so the viewer does not import POT/torch).
        if self.task.align == "centroid" and self.cloud is not None and len(self.cloud):
            tgt[:, :2] += self.cloud.points[:, :2].mean(axis=0) - tgt[:, :2].mean(axis=0)
        return tgt

    @property
    def step_limit(self) -> int | None:
        if self.max_steps is not None:
            return int(self.max_steps)
        return self.task.max_steps if self.task is not None else None

    # ----- transitions (pure: each returns a new state or raises Refusal, alias ViewerInputError) ----------
    def replace(self, **changes: Any) -> ViewerState:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)

    def select(self, i: int | None) -> ViewerState:
        """Highlight candidate ``i`` (None clears the selection)."""
        if i is not None and not 0 <= int(i) < self.n:
            raise Refusal(f"there is no candidate {i}: candidates are 0..{self.n - 1}", candidate=int(i))
        return self.replace(selected=i, message="")

    def with_judgement(self, j: Judgement, message: str | None = None) -> ViewerState:
        """A copy showing judgement ``j``'s ranking and a0 (of the same candidates); ``message`` replaces
        the message line when given."""
        if j.n != self.n:
            raise ValueError(f"the judgement is of {j.n} candidates, the state shows {self.n}")
        changes: dict[str, Any] = dict(ranking=j.ranking, unrankable=j.unrankable, ranking_active=j.open,
                                       a0=j.a0, a0_better=j.a0_better)
        if message is not None:
            changes["message"] = message
        return self.replace(**changes)

    def start_ranking(self) -> ViewerState:
        """Begin a fresh ranking: clicks on candidates now rank them, best first."""
        return self.with_judgement(self.judgement.start_ranking(), "click the candidates best first")

    def rank(self, i: int) -> ViewerState:
        """Append candidate ``i`` to the ranking; a repeat or an unknown index is refused."""
        j = self.judgement.rank(i)
        done = not j.open
        return self.with_judgement(j, "ranking complete" if done else f"candidate {int(i)} ranked #{len(j.ranking)}")

    def rest_unrankable(self) -> ViewerState:
        """Set every candidate not ranked yet aside as unrankable; this ends the ranking."""
        j = self.judgement.rest_unrankable()
        return self.with_judgement(j, f"ranking complete: {len(j.ranking)} ranked, {len(j.unrankable)} unrankable")

    def undo_rank(self) -> ViewerState:
        """Undo the last ranking action: the 'rest unrankable' step, else the last click."""
        j = self.judgement.undo_rank()
        if j.ranking == self.ranking:
            return self.with_judgement(j, "unrankable set cleared")
        return self.with_judgement(j, f"candidate {self.ranking[-1]} unranked")

    def start_pick(self, purpose: PickPurpose = "override") -> ViewerState:
        """Begin picking two points (an override action or the a0 annotation), each on its surface."""
        if self.cloud is None or len(self.cloud) == 0:
            raise Refusal("there is no cloud to pick points on")
        return self.replace(
            picking=purpose,
            picked=np.zeros((0, 3), np.float32),
            message=f"click the {self.role(0)} point {SURFACE_WORDS[pick_surface(self.kind, 0)]}",
        )

    def role(self, k: int) -> str:
        """The name of action point ``k`` (0 or 1) of the candidates' primitive."""
        return (self.kind.roles if self.kind is not None else ("first", "second"))[k]

    def add_pick(self, point: Sequence[float] | np.ndarray) -> ViewerState:
        """Add one picked point; a third is refused (confirm, undo or cancel first)."""
        if self.picking is None:
            raise Refusal("not picking points now")
        if len(self.picked) >= 2:
            raise Refusal("two points are picked already: confirm, undo the last or cancel")
        picked = np.concatenate([self.picked, np.asarray(point, np.float32).reshape(1, 3)])
        msg = (
            f"click the {self.role(1)} point {SURFACE_WORDS[pick_surface(self.kind, 1)]}"
            if len(picked) == 1
            else "confirm or cancel the two points"
        )
        return self.replace(picked=picked, message=msg)

    def undo_pick(self) -> ViewerState:
        if self.picking is None or len(self.picked) == 0:
            raise Refusal("no picked point to undo")
        return self.replace(picked=self.picked[:-1], message="last point removed")

    def end_pick(self, message: str = "") -> ViewerState:
        """Leave picking mode (after confirm or cancel); the picked points are cleared."""
        return self.replace(picking=None, picked=np.zeros((0, 3), np.float32), message=message)


PickSurface = Literal["object", "table", "either"]
SURFACE_WORDS: dict[str, str] = {
    "object": "on the object",
    "table": "on the table",
    "either": "on the object or the table",
}


def pick_surface(kind: PrimitiveKind | None, k: int) -> PickSurface:
    """Where action point ``k`` of ``kind`` lies: what a gripper grasps (a pick, a fling's two points) on
    the object; a place and a sweep's end on the table, where the object goes (the rope's target ring is
    empty table); a sweep's start on the object where the click hits it, else on the table behind it."""
    if kind is PrimitiveKind.PICK_PLACE:
        return "object" if k == 0 else "table"
    if kind is PrimitiveKind.SWEEP:
        return "either" if k == 0 else "table"
    return "object"


def ray_table_point(
    origin: Sequence[float] | np.ndarray,
    direction: Sequence[float] | np.ndarray,
    height: float = TABLE.hi[2],
) -> np.ndarray | None:
    """Where a click ray meets the table top (float32 (3,)), or None when it points away from the
    table or lands beside it."""
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    if not np.isfinite(d).all() or d[2] == 0 or not np.isfinite(o).all():
        return None
    t = (height - o[2]) / d[2]
    if t <= 0:
        return None
    p = o + t * d
    p[2] = height
    if not (TABLE.lo[0] <= p[0] <= TABLE.hi[0] and TABLE.lo[1] <= p[1] <= TABLE.hi[1]):
        return None
    return p.astype(np.float32)


def nearest_point_to_ray(
    points: np.ndarray,
    origin: Sequence[float] | np.ndarray,
    direction: Sequence[float] | np.ndarray,
    max_distance: float = 0.02,
    depth_band: float = 0.004,
) -> int | None:
    """Index of the cloud point a click ray hits, or None when the ray misses the cloud.

    Points whose perpendicular distance to the ray is at most ``max_distance`` (m) and that lie
    in front of the origin are candidates; of those within ``depth_band`` of the closest
    perpendicular distance, the one nearest the camera wins, so a click picks the visible
    surface rather than a point behind it.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return None
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(d)
    if not np.isfinite(norm) or norm == 0:
        raise ValueError(f"ray direction must be a non-zero vector, got {tuple(d)}")
    d = d / norm
    v = pts - o
    t = v @ d
    perp = np.linalg.norm(v - t[:, None] * d, axis=1)
    ok = (t > 0) & (perp <= max_distance)
    if not ok.any():
        return None
    best = perp[ok].min()
    near = ok & (perp <= best + depth_band)
    idx = np.flatnonzero(near)
    return int(idx[np.argmin(t[idx])])
