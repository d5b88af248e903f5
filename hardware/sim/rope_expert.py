"""Scripted stand-in for the operator on the rope task.

It reads the rope's particles (privileged sim state), fits the target circle to
them (centre at the centroid, as the metric does; best rotation and direction of
travel), and proposes pick-and-places that move the most misplaced stretches of
rope onto their circle positions. While the loop crosses itself it only picks
inside the smaller lobe of a crossing: a loop that crosses itself cannot lie on a
circle, and pulling that lobe out flips it open.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hardware.sim.base import ExpertAnnotation, SimCell
from hardware.sim.rope import ROPE_RADIUS, xy_crossings
from hardware.targets import ROPE_CIRCLE_RADIUS
from hardware.tasks import TaskSpec


@dataclass(frozen=True)
class CircleFit:
    """The circle the rope is aligned to.

    centre: (2,) metres; targets: (N, 2) each particle's place on the circle;
    deviation: (N,) xy distance of each particle to its place (m);
    direction: +1 if particle indices run anticlockwise round the circle, else -1;
    cost: sum of squared deviations (m^2).
    """

    centre: np.ndarray
    targets: np.ndarray
    deviation: np.ndarray
    direction: int
    cost: float


def fit_circle(
    xy: np.ndarray, centre: np.ndarray, radius: float = ROPE_CIRCLE_RADIUS, direction: int | None = None
) -> CircleFit:
    """Best cyclic correspondence of particles (N, 2) to N evenly spaced circle positions.

    Particle i goes to angle theta0 + direction * 2 pi i / N. For each direction the
    least-squares theta0 has a closed form, which covers every cyclic shift at once;
    the direction with the smaller residual wins unless ``direction`` is given.
    """
    n = len(xy)
    z = (xy[:, 0] - centre[0]) + 1j * (xy[:, 1] - centre[1])
    best: CircleFit | None = None
    for d in (1, -1) if direction is None else (direction,):
        w = np.exp(1j * d * 2 * np.pi * np.arange(n) / n)
        q = radius * w * np.exp(1j * np.angle(np.sum(z * np.conj(w))))
        cost = float(np.sum(np.abs(z - q) ** 2))
        if best is None or cost < best.cost:
            tgt = np.column_stack([q.real + centre[0], q.imag + centre[1]])
            best = CircleFit(np.asarray(centre, dtype=np.float64), tgt, np.abs(z - q), d, cost)
    assert best is not None
    return best


def crossing_lobes(x: np.ndarray) -> np.ndarray:
    """(N,) bool: particles in the smaller lobe of some self-crossing (seen from above)."""
    n = len(x)
    mask = np.zeros(n, dtype=bool)
    for up, lo, _, _ in xy_crossings(x):
        a, b = sorted((up, lo))
        inner = np.arange(a + 1, b + 1)
        outer = np.r_[np.arange(b + 1, n), np.arange(0, a + 1)]
        mask[inner if len(inner) <= len(outer) else outer] = True
    return mask


class RopeExpert:
    """Annotates a rope state with an optimal pick-and-place a0 and k auxiliary ones.

    window: particles either side whose deviations are summed when ranking picks, so
    a whole misplaced stretch outranks one stray particle.
    overshoot: places the grasped particle this fraction beyond its circle place,
    because the dragged rope pulls it back a little when it is released.
    min_gap: picks of different candidates are at least this many particles apart.
    Deterministic: ``rng`` is accepted for the Expert protocol and not used.
    """

    def __init__(self, task: TaskSpec, window: int = 3, overshoot: float = 0.1, min_gap: int = 3):
        self.task = task
        self.window = window
        self.overshoot = overshoot
        self.min_gap = min_gap

    def annotate(self, cell: SimCell, k: int = 9, rng: np.random.Generator | None = None) -> ExpertAnnotation:
        x = np.asarray(cell.obj.state_arrays()["positions"], dtype=np.float64)
        actions = []
        seen: list[np.ndarray] = []
        for pts in self.candidates(x):
            pts = self.task.clip_to_workspace(pts)
            if any(np.abs(pts - s).max() < 0.01 for s in seen):
                continue
            seen.append(pts)
            actions.append(self.task.make_action(pts))
            if len(actions) == k + 1:
                break
        return ExpertAnnotation(actions[0], tuple(actions[1:]))

    def circle_centre(self, x: np.ndarray) -> np.ndarray:
        """Where to put the circle: the centroid, pulled in so the circle fits the workspace."""
        c = x[:, :2].mean(axis=0)
        lo = np.asarray(self.task.workspace.lo[:2]) + ROPE_CIRCLE_RADIUS + 0.03
        hi = np.asarray(self.task.workspace.hi[:2]) - ROPE_CIRCLE_RADIUS - 0.03
        return np.clip(c, lo, hi)

    def candidates(self, x: np.ndarray) -> list[np.ndarray]:
        """Candidate (pick, place) point pairs (2, 3), best first (unclipped)."""
        n = len(x)
        fit = fit_circle(x[:, :2], self.circle_centre(x))
        score = fit.deviation.copy()
        if self.window:
            w = self.window
            score = np.convolve(np.r_[score[-w:], score, score[:w]], np.ones(2 * w + 1), "valid")
        lobes = crossing_lobes(x)
        if lobes.any():  # untangle first: lobe particles outrank everything else
            score = score + lobes * (score.max() + 1.0)
        order = [int(i) for i in np.argsort(-score, kind="stable")]

        picks: list[int] = []
        for i in order:
            if all(min(abs(i - j), n - abs(i - j)) >= self.min_gap for j in picks):
                picks.append(i)
        ranked: list[tuple[float, np.ndarray]] = [
            (float(score[i]), self._pair(x[i], fit.targets[i])) for i in picks
        ]
        # Other plausible placements of the two best picks: the mirror-direction fit
        # (a tangled loop can open either way) and straight onto the nearest circle point.
        other = fit_circle(x[:, :2], fit.centre, direction=-fit.direction)
        for rank, i in enumerate(picks[:2]):
            rel = x[i, :2] - fit.centre
            nearest = fit.centre + ROPE_CIRCLE_RADIUS * rel / max(float(np.linalg.norm(rel)), 1e-9)
            for alt in (other.targets[i], nearest):
                if np.linalg.norm(alt - fit.targets[i]) > 0.03:
                    ranked.append((float(score[i]) * (0.8 - 0.1 * rank), self._pair(x[i], alt)))
        ranked.sort(key=lambda t: -t[0])
        out = [p for _, p in ranked]
        out += [self._pair(x[i], fit.targets[i]) for i in order if i not in picks]  # a nearly done rope
        return out

    def _pair(self, p: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
        place_xy = target_xy + self.overshoot * (target_xy - p[:2])
        return np.stack([p, np.array([place_xy[0], place_xy[1], ROPE_RADIUS])])
