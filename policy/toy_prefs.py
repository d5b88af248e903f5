"""A toy stage-2 task with a known preference, for tests and benchmarks.

Each state is a strip with a knob (a 3 cm disc) at one end. Stage-1 labels pick either end (two
modes); the stage-2 judge prefers picking the knob end. The preference is a property of the cloud's
shape, not of world coordinates, so it survives the rotation augmentation, and a reward that ignores
the cloud cannot learn it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hardware.annotation import RankingAnnotation
from hardware.tasks import TaskSpec, get_task
from policy.data import SLSample, Trial
from policy.pairs import PreferenceSample
from policy.toy import assign_modes, strip_cloud, strip_modes


@dataclass(frozen=True, eq=False)
class ToyPreferenceState(PreferenceSample):
    """A ``PreferenceState`` plus its modes (2, 2, 3; mode 0 = pick the knob end) and which
    candidates are near the preferred mode (bool (N,))."""

    modes: np.ndarray | None = None
    preferred: np.ndarray | None = None


def _knob_strip(rng: np.random.Generator, task: TaskSpec, n_points: int):
    lo, hi = np.asarray(task.workspace.lo[:2]), np.asarray(task.workspace.hi[:2])
    length = rng.uniform(0.22, 0.40)
    ang = rng.uniform(0, 2 * np.pi)
    half = 0.5 * length * np.array([np.cos(ang), np.sin(ang)])
    c = rng.uniform(lo + 0.22, hi - 0.22)
    knob, plain = c - half, c + half
    n_knob = n_points // 4
    r = 0.03 * np.sqrt(rng.random(n_knob))
    th = rng.uniform(0, 2 * np.pi, n_knob)
    disc = np.column_stack([knob + np.column_stack([r * np.cos(th), r * np.sin(th)]), rng.random(n_knob) * 0.01])
    pts = np.concatenate([strip_cloud(rng, knob, plain, n_points - n_knob), disc.astype(np.float32)])
    m = strip_modes(knob, plain)
    # strip_modes orders by x; put the knob-end pick first.
    if not np.allclose(m[0, 0, :2], knob, atol=1e-5):
        m = m[::-1]
    return pts.astype(np.float32), np.ascontiguousarray(m)


def toy_sl_states(task: TaskSpec | str = "rope", n_states: int = 12, k_aux: int = 9, n_points: int = 600,
                  seed: int = 0) -> list[SLSample]:
    """Stage-1 data: knob strips, labels split evenly between the two ends (both are "good")."""
    task = get_task(task) if isinstance(task, str) else task
    rng = np.random.default_rng([seed, 101])
    out = []
    for i in range(n_states):
        pts, modes = _knob_strip(rng, task, n_points)
        which = rng.permutation(np.arange(k_aux + 1) % 2)
        out.append(SLSample.from_actions(pts, modes[which], trial=i, session="toy-sl"))
    return out


def toy_preference_states(task: TaskSpec | str = "rope", n_states: int = 16, n_candidates: int = 8,
                          n_points: int = 600, noise: float = 0.01, seed: int = 0, policy=None,
                          tolerance: float = 0.04, split: str | None = None,
                          session: str = "toy-pref") -> list[ToyPreferenceState]:
    """Stage-2 data: candidates near either end, or ``policy``'s own proposals (on-policy, as in the
    method), judged by the toy rule: knob-end candidates within ``tolerance`` (mean point distance, m)
    ranked by their distance to the knob mode (closest first), all others unrankable; a0 = the exact
    knob-end action, better than every candidate."""
    task = get_task(task) if isinstance(task, str) else task
    rng = np.random.default_rng([seed, 202])
    out = []
    for i in range(n_states):
        pts, modes = _knob_strip(rng, task, n_points)
        if policy is not None:
            cands = policy.propose(pts, n_candidates, seed=int(rng.integers(2**62))).points
        else:
            which = rng.permutation(np.arange(n_candidates) % 2)
            cands = modes[which] + rng.normal(0, noise, size=(n_candidates, 2, 3)).astype(np.float32)
            cands[..., 2] = np.clip(cands[..., 2], 0.0, 0.03)
            cands = task.clip_to_workspace(cands)
        idx, dist = assign_modes(cands, modes)
        preferred = (idx == 0) & (dist < tolerance)
        ranking = tuple(sorted(np.flatnonzero(preferred).tolist(), key=lambda j: (dist[j], j)))
        unrankable = tuple(np.flatnonzero(~preferred).tolist())
        ann = RankingAnnotation(n_candidates, ranking, unrankable, a0=task.make_action(modes[0]), a0_better=True)
        out.append(ToyPreferenceState(pts, np.asarray(cands, np.float32), ann, Trial(session, i), None, split,
                                      modes=modes, preferred=preferred))
    return out
