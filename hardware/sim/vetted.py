"""Auxiliary actions that are good alternatives, vetted by one-step lookahead.

Stage 1 of the method learns the mixture of the optimal action a0 and K auxiliary ones,
so the mixture's quality is the ceiling of the SL policy. A scripted expert's ranked list
alone is not enough: past its first few entries it proposes moves that make the state
worse (the rope's mirror-direction places sent the rope across its circle). This wrapper
asks the expert for a larger pool, adds small displacements of a0 (a person's nearby
alternatives), simulates every option from a clone of the state, and keeps as auxiliary
only those that make at least ``min_fraction`` of a0's progress, far enough from each other
to cover distinct modes. The expert's own a0 is kept as a0: it is what the operator
executes, and the experts' multi-step plans succeed where a greedy choice may not.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hardware.metrics import primary_score
from hardware.primitives import Action, PrimitiveKind
from hardware.sim.base import Expert, ExpertAnnotation, SimCell

Feasible = Callable[[Action], bool]


def lookahead_gain(cell: SimCell, action: Action, base: float | None = None) -> float:
    """Change of the task's success metric (higher is better) if ``action`` ran now; the cell is untouched."""
    task = cell.task
    with_emd = task.success_metric == "emd"
    if base is None:
        base = primary_score(cell.metrics(with_emd=with_emd), task)
    trial = cell.clone()
    return primary_score(trial.step(action, with_emd=with_emd).metrics, task) - base


def _gains_or_none(cell: SimCell, actions: list[Action], base: float,
                   feasible: Feasible | None = None) -> list[float | None]:
    """One-step gains of ``actions`` from ``cell``; None where ``feasible`` refuses one or the task does
    (off the table). A worker's job, and the serial path's."""
    out: list[float | None] = []
    for a in actions:
        if feasible is not None and not feasible(a):
            out.append(None)
            continue
        try:
            out.append(lookahead_gain(cell, a, base))
        except ValueError:
            out.append(None)
    return out


_WORKER_FEASIBLE: dict[tuple, Feasible] = {}


def _worker_gains(cell: SimCell, actions: list[Action], base: float,
                  feasible: Feasible | None) -> list[float | None]:
    """``_gains_or_none`` in a pool worker, which keeps one feasibility checker (a PyBullet world) per
    ``cache_key`` for its life instead of building one for every state it is sent."""
    key = getattr(feasible, "cache_key", None)
    if feasible is not None and key is not None:
        feasible = _WORKER_FEASIBLE.setdefault(key(), feasible)
    return _gains_or_none(cell, actions, base, feasible)


class LookaheadPool:
    """Worker processes that run a state's lookaheads side by side (they are independent of each other).

    Stage-1 vetting simulates ~23 options a state; on two cores two workers make the pile's stage-1
    collection ×1.4 faster (benchmarks/stage1_lookahead_pool.py, docs/BENCHMARKS.md). The cell goes to
    the workers by pickle (a few ms), the workers are spawned (no fork of a process that holds torch or
    PyBullet), and the gains are exactly the serial ones: the physics is deterministic given the state.
    """

    def __init__(self, workers: int = 2):
        import multiprocessing as mp

        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        self.workers = int(workers)
        self._pool = mp.get_context("spawn").Pool(self.workers)

    def gains(self, cell: SimCell, actions: list[Action], base: float,
              feasible: Feasible | None = None) -> list[float | None]:
        """``_gains_or_none`` of every action, the actions dealt round-robin to the workers, in order.
        ``feasible`` must pickle (``hardware.safety.checker.LabelFeasibility`` does)."""
        chunks = [actions[i::self.workers] for i in range(self.workers)]
        parts = self._pool.starmap(_worker_gains, [(cell, c, base, feasible) for c in chunks if c])
        out: list[float | None] = [None] * len(actions)
        for i, part in enumerate(parts):
            out[i::self.workers] = part
        return out

    def close(self) -> None:
        """Let the workers finish and exit (the normal end)."""
        self._pool.close()
        self._pool.join()

    def terminate(self) -> None:
        """Stop the workers now: after an error or ctrl-c, when a worker may be mid-lookahead or gone."""
        self._pool.terminate()
        self._pool.join()

    def __enter__(self) -> LookaheadPool:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.terminate()


def action_distance(a: np.ndarray, b: np.ndarray, unordered: bool) -> float:
    """Largest point-to-point distance (m) between two (2, 3) actions; either order for unordered ones."""
    d = float(np.linalg.norm(a - b, axis=1).max())
    if unordered:
        d = min(d, float(np.linalg.norm(a - b[::-1], axis=1).max()))
    return d


@dataclass(frozen=True)
class VettingConfig:
    """How auxiliary actions are chosen.

    pool: the expert is asked for ``pool * k`` auxiliary proposals.
    jitters: displaced copies of a0 added to the pool (each point moved by up to ``jitter_m``).
    jitter_m: largest displacement of a jittered copy (m).
    min_fraction: an auxiliary action must gain at least this fraction of a0's gain (when a0 gains);
        when a0 makes no progress (a rope being untangled), at least a0's gain less ``slack``.
    slack: tolerance of the no-progress case, in the success metric's units.
    min_separation: auxiliary actions (and a0) lie at least this far apart (m, largest point distance).
    """

    pool: int = 2
    jitters: int = 4
    jitter_m: float = 0.04
    min_fraction: float = 0.5
    slack: float = 0.005
    min_separation: float = 0.03


class VettedExpert:
    """An ``Expert`` whose auxiliary actions each make real progress, as the method assumes."""

    def __init__(self, inner: Expert, config: VettingConfig | None = None, feasible: Feasible | None = None,
                 pool: LookaheadPool | None = None):
        self.inner = inner
        self.config = config or VettingConfig()
        self.feasible = feasible
        self.pool = pool  # None: the lookaheads run here, one after the other

    def threshold(self, a0_gain: float) -> float:
        """The least gain an auxiliary action may have, given a0's."""
        c = self.config
        return c.min_fraction * a0_gain if a0_gain > 0 else a0_gain - c.slack

    def annotate(self, cell: SimCell, k: int = 9, rng: np.random.Generator | None = None) -> ExpertAnnotation:
        if k <= 0 and self.feasible is None:  # only a0 is wanted (the demo, timing): nothing to vet
            return self.inner.annotate(cell, k=0, rng=rng)
        if k <= 0:
            a = self.inner.annotate(cell, k=0, rng=rng)
            if self.feasible(a.a0):
                return a
            full = self.annotate(cell, k=1, rng=rng)  # a feasible a0 from the alternatives
            return ExpertAnnotation(full.a0, (), gains=full.gains[:1] if full.gains else None)
        c = self.config
        task = cell.task
        rng = rng if rng is not None else np.random.default_rng(cell.seed + 7919 * cell.steps_taken)
        raw = self.inner.annotate(cell, k=max(k, c.pool * k), rng=rng)
        pool = [*raw.auxiliary, *self._jitters(raw.a0, cell, rng)]
        with_emd = task.success_metric == "emd"
        base = primary_score(cell.metrics(with_emd=with_emd), task)
        a0 = raw.a0
        if self.feasible is not None and not self.feasible(a0):
            # The expert's first choice cannot run in this cell: the best option that can becomes a0.
            ok = [a for a in pool if self.feasible(a)]
            if ok:
                gains = [lookahead_gain(cell, a, base) for a in ok]
                a0 = ok[int(np.argmax(gains))]
                pool = [a for a in pool if a is not a0]
        g0 = lookahead_gain(cell, a0, base)
        unordered = not task.primitive.ordered
        # The feasibility check (a PyBullet safety check for flings) and the lookahead of every option,
        # here or in the pool's workers; a refused option (infeasible or off the table: None) is no label.
        gains = (self.pool.gains(cell, pool, base, self.feasible) if self.pool is not None
                 else _gains_or_none(cell, pool, base, self.feasible))
        scored = [(g, a) for g, a in zip(gains, pool, strict=True) if g is not None]
        need = self.threshold(g0)
        chosen: list[tuple[float, Action]] = []
        kept = [a0.points]
        for g, a in sorted(scored, key=lambda t: -t[0]):
            if len(chosen) == k or g < need:
                break
            if all(action_distance(a.points, p, unordered) >= c.min_separation for p in kept):
                chosen.append((g, a))
                kept.append(a.points)
        return ExpertAnnotation(a0, tuple(a for _, a in chosen), gains=(g0, *(g for g, _ in chosen)))

    def _jitters(self, a0: Action, cell: SimCell, rng: np.random.Generator) -> list[Action]:
        """Displaced copies of a0; grasp points are moved onto the nearest object point (a person picks the
        object, not the table beside it), other points stay on the table where they were put."""
        task = cell.task
        grasps = {PrimitiveKind.PICK_PLACE: (0,), PrimitiveKind.FLING: (0, 1)}.get(task.primitive, ())
        obj = np.asarray(cell.obj.object_points(), dtype=np.float64) if grasps else None
        out = []
        for _ in range(self.config.jitters):
            d = rng.uniform(-1.0, 1.0, size=(2, 3)) * self.config.jitter_m
            d[:, 2] = 0.0  # heights are the primitive's business (contact, table)
            pts = np.asarray(a0.points, dtype=np.float64) + d
            for j in grasps:
                pts[j] = obj[int(np.argmin(np.linalg.norm(obj[:, :2] - pts[j, :2], axis=1)))]
            try:
                out.append(task.make_action(task.clip_to_workspace(pts)))
            except ValueError:
                continue
        return out
