"""Scripted stand-in for the operator who picks the two grasp points of a T-shirt fling.

It reads privileged simulator state: where the shirt's landmarks (shoulders, sleeve tips,
cuffs, hem corners) are now, wherever the crumpling put them. Pairs are ranked by how well
a fling from them unfolds the shirt in this simulator (measured once, see ``PAIR_RESULTS``),
then adjusted by the current state: a small bonus for a pair already lying spread apart
(which decides between near-equal pairs, so a0 varies with the state), penalties for a
landmark outside the workspace (the grasp would be clipped onto another node) or one the
grippers could not single out (another part of the cloth lies closer to the point).
"""

from __future__ import annotations

import numpy as np

from hardware.primitives import Action
from hardware.sim.base import ExpertAnnotation, SimCell
from hardware.tasks import TaskSpec

# (coverage, IoU) after one fling from 8 seeded crumpled states with the default
# hardware.sim.cloth parameters, for grasp pairs a person would consider.
# ``measure_pair_results()`` recomputes it; do so when the cloth physics changes.
PAIR_RESULTS: dict[tuple[str, str], tuple[float, float]] = {
    ("cuff_bottom_left", "shoulder_right"): (0.948, 0.760),
    ("shoulder_left", "cuff_bottom_right"): (0.940, 0.758),
    ("shoulder_left", "sleeve_tip_right"): (0.933, 0.783),
    ("sleeve_tip_left", "sleeve_tip_right"): (0.928, 0.827),
    ("shoulder_left", "hem_left"): (0.925, 0.844),
    ("sleeve_tip_left", "shoulder_right"): (0.924, 0.782),
    ("shoulder_right", "hem_right"): (0.918, 0.845),
    ("hem_left", "hem_right"): (0.907, 0.762),
    ("sleeve_tip_left", "hem_left"): (0.906, 0.698),
    ("sleeve_tip_right", "hem_right"): (0.896, 0.698),
    ("sleeve_tip_left", "cuff_bottom_right"): (0.872, 0.760),
    ("shoulder_left", "shoulder_right"): (0.862, 0.768),
    ("cuff_bottom_left", "sleeve_tip_right"): (0.851, 0.751),
    ("cuff_bottom_right", "hem_right"): (0.847, 0.698),
    ("cuff_bottom_left", "hem_left"): (0.839, 0.701),
    ("cuff_bottom_left", "cuff_bottom_right"): (0.814, 0.716),
    ("side_left", "hem_right"): (0.770, 0.690),
    ("hem_left", "side_right"): (0.764, 0.681),
}
# The operator wants the shirt spread (coverage, the task's metric) and lying square (IoU).
IOU_WEIGHT = 0.5

_SPREAD_BONUS = 0.08  # for a pair lying as far apart as in the flat shirt
_CLIP_PENALTY = 2.0  # quality lost per metre a point had to be moved into the workspace
_AMBIGUOUS_PENALTY = 0.15  # the gripper would pinch a node far (on the cloth) from the landmark
_AMBIGUOUS_REST_M = 0.04  # rest-frame distance beyond which a pinched node counts as another part


class TShirtExpert:
    """Fling grasp pairs for a ``hardware.sim.cloth.TShirt`` cell (implements ``Expert``)."""

    def __init__(self, task: TaskSpec):
        self.task = task

    def _candidate(self, shirt, a: str, b: str, quality: float):
        """Points (2, 3) left-first, their state-adjusted score, or None if degenerate."""
        na, nb = shirt.landmark(a), shirt.landmark(b)
        raw = np.stack([shirt.x[na], shirt.x[nb]])
        pts = self.task.clip_to_workspace(raw)
        score = quality - _CLIP_PENALTY * float(np.linalg.norm(pts.astype(np.float64) - raw, axis=1).sum())
        rest = shirt.mesh.rest
        for node, p in ((na, pts[0]), (nb, pts[1])):
            got = shirt.nearest_node(p)
            if got is None or np.linalg.norm(rest[got] - rest[node]) > _AMBIGUOUS_REST_M:
                score -= _AMBIGUOUS_PENALTY
        gap = float(np.linalg.norm(pts[0, :2] - pts[1, :2]))
        if gap < 0.03:
            return None
        # Near-equal pairs are told apart by the state: corners already lying apart are the
        # ones an operator spots first (and the fling drags less cloth to stretch them).
        score += _SPREAD_BONUS * min(1.0, gap / max(float(np.linalg.norm(rest[na] - rest[nb])), 1e-6))
        if pts[0, 0] > pts[1, 0]:
            pts = pts[::-1].copy()
        return pts, score

    def _random_pairs(self, shirt, rng: np.random.Generator, count: int, taken: list[np.ndarray]):
        """Extra well-separated pairs of outline nodes, for k beyond the named pairs."""
        mesh = shirt.mesh
        boundary = np.unique(_boundary_nodes(mesh.tris))
        out: list[np.ndarray] = []
        tries = 0
        while len(out) < count and tries < 50 * max(count, 1):
            tries += 1
            i, j = rng.choice(boundary, 2, replace=False)
            if not 0.3 <= np.linalg.norm(mesh.rest[i] - mesh.rest[j]) <= self.task.params.max_grasp_distance:
                continue
            pts = self.task.clip_to_workspace(np.stack([shirt.x[i], shirt.x[j]]))
            if pts[0, 0] > pts[1, 0]:
                pts = pts[::-1].copy()
            if np.linalg.norm(pts[0, :2] - pts[1, :2]) < 0.03 or _seen(pts, taken + out):
                continue
            out.append(pts)
        return out

    def annotate(self, cell: SimCell, k: int = 9, rng: np.random.Generator | None = None) -> ExpertAnnotation:
        """a0 = the best-scoring landmark pair now; then the next k distinct pairs in score order
        (random well-separated outline pairs only once the named pairs run out)."""
        shirt = cell.obj
        rng = rng if rng is not None else np.random.default_rng(0)
        scored = []
        for (a, b), (cov, iou) in PAIR_RESULTS.items():
            cand = self._candidate(shirt, a, b, cov + IOU_WEIGHT * iou)
            if cand is not None:
                scored.append(cand)
        scored.sort(key=lambda c: -c[1])
        chosen: list[np.ndarray] = []
        for pts, _ in scored:
            if len(chosen) == k + 1:
                break
            if not _seen(pts, chosen):
                chosen.append(pts)
        if len(chosen) < k + 1:
            chosen += self._random_pairs(shirt, rng, k + 1 - len(chosen), chosen)
        if not chosen:  # a shirt wadded so tightly every landmark coincides: grasp its extremes
            xy = shirt.x[:, :2]
            chosen = [
                self.task.clip_to_workspace(shirt.x[[int(np.argmin(xy[:, 0])), int(np.argmax(xy[:, 0]))]])
            ]
        actions: list[Action] = [self.task.make_action(p) for p in chosen]
        return ExpertAnnotation(a0=actions[0], auxiliary=tuple(actions[1:]))


def _seen(pts: np.ndarray, others: list[np.ndarray], tol: float = 0.01) -> bool:
    """Whether a fling with these points (either order) is already in ``others``."""
    return any(np.abs(o - pts).max() < tol or np.abs(o[::-1] - pts).max() < tol for o in others)


def _boundary_nodes(tris: np.ndarray) -> np.ndarray:
    """Nodes on edges that belong to one triangle only (the outline)."""
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    return uniq[counts == 1].ravel()


def measure_pair_results(
    task: TaskSpec, pairs=None, seeds=range(100, 108)
) -> dict[tuple[str, str], tuple[float, float]]:
    """Fling every landmark pair from each seeded crumpled state; mean (coverage, IoU).

    Slow (one simulated fling per pair and seed): the source of ``PAIR_RESULTS``.
    """
    from hardware.metrics import evaluate
    from hardware.sim.cloth import TShirt

    pairs = list(PAIR_RESULTS) if pairs is None else list(pairs)
    states = [TShirt.random(task, s) for s in seeds]
    out = {}
    for a, b in pairs:
        scores = []
        for st in states:
            shirt = st.clone()
            pts = np.stack([shirt.landmark_position(a), shirt.landmark_position(b)])
            shirt.apply(task.make_action(task.clip_to_workspace(pts[np.argsort(pts[:, 0])])))
            m = evaluate(shirt.object_points(), task, rotation_tolerant=True, with_emd=False)
            scores.append((m.coverage, m.iou))
        cov, iou = np.mean(scores, axis=0)
        out[(a, b)] = (float(cov), float(iou))
    return out
