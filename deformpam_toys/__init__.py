"""Toy data with a known answer, for the benchmarks, the tests and smoke runs: not part of the library.

Two toys, both strips of rope-like points inside a task's workspace:

- Stage 1 (``toy_states``): each state is a straight strip; the labelled action picks one end of the
  strip and places it halfway to the middle. Both ends are right (two modes), so a policy that collapses
  onto one mode, or ignores the cloud, is caught by counting (``assign_modes``).
- Stage 2 (``toy_sl_states``, ``toy_preference_states``): each state is a strip with a knob (a 3 cm disc)
  at one end. Stage-1 labels pick either end (two modes); the stage-2 judge prefers picking the knob end.
  The preference is a property of the cloud's shape, not of world coordinates, so it survives the
  rotation augmentation, and a reward that ignores the cloud cannot learn it.

Plus ``sheet_cloud``, a crumpled-sheet-like blob, the cloud the latency benches propose from.

Who uses it: ``policy.bench`` and ``policy.bench_score`` (behind ``deformpam bench policy`` and ``bench
perf``), ``benchmarks/`` and ``tests/``. It imports ``hardware`` only and sits between ``hardware`` and
``policy`` in the import layers (pyproject.toml ``[tool.importlinter]``), so the policy's benches can use
it. Its states are plain frozen dataclasses with the field names of the policy's ``SLState`` and
``PreferenceState`` protocols (as ``sessions.datasets``' states are), not the policy's own classes.
Before issue 14 this was ``policy/toy.py`` and ``policy/toy_prefs.py``
(docs/decisions/0078-toy-data-outside-the-library.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hardware.annotation import RankingAnnotation
from hardware.tasks import TaskSpec, get_task

__all__ = ["ToyPreferenceState", "ToyState", "ToyTrial", "assign_modes", "sheet_cloud", "strip_cloud",
           "strip_modes", "toy_preference_states", "toy_sl_states", "toy_states"]


@dataclass(frozen=True)
class ToyTrial:
    """Which toy trial a state comes from (a ``policy.data.TrialKey``)."""

    session_id: str = "toy"
    trial: int = 0


@dataclass(frozen=True, eq=False)
class ToyState:
    """One stage-1 state (a ``policy.data.SLState``) plus its true modes.

    points: float32 (P, 3), metres, world frame. a0: float32 (2, 3), the first label. auxiliary: float32
    (K, 2, 3), the other labels. modes: float32 (2, 2, 3), the two right actions (None: not known).
    """

    points: np.ndarray
    a0: np.ndarray
    auxiliary: np.ndarray
    key: ToyTrial = ToyTrial()
    split: str | None = None
    modes: np.ndarray | None = None

    @property
    def actions(self) -> np.ndarray:
        """All labels, a0 first: float32 (K + 1, 2, 3)."""
        return np.concatenate([np.asarray(self.a0, np.float32)[None], np.asarray(self.auxiliary, np.float32)])


@dataclass(frozen=True, eq=False)
class ToyPreferenceState:
    """One stage-2 state (a ``policy.pairs.PreferenceState``) plus its modes (2, 2, 3; mode 0 = pick the
    knob end) and which candidates are near the preferred mode (bool (N,))."""

    points: np.ndarray
    candidates: np.ndarray
    annotation: RankingAnnotation
    key: ToyTrial = ToyTrial()
    rewards: np.ndarray | None = None
    split: str | None = None
    modes: np.ndarray | None = None
    preferred: np.ndarray | None = None


def _state(points: np.ndarray, actions: np.ndarray, key: ToyTrial, modes: np.ndarray | None) -> ToyState:
    acts = np.asarray(actions, dtype=np.float32)
    return ToyState(np.asarray(points, dtype=np.float32), acts[0], acts[1:], key, modes=modes)


# -- stage 1: plain strips ------------------------------------------------------------------------------

def strip_cloud(rng: np.random.Generator, a: np.ndarray, b: np.ndarray, n: int, width: float = 0.015) -> np.ndarray:
    """n points on a flat strip from a to b (xy, m), ``width`` wide, 0-1 cm high."""
    u = rng.random(n)[:, None]
    d = b - a
    perp = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    xy = a + u * d + (rng.random(n)[:, None] - 0.5) * width * perp
    z = rng.random(n) * 0.01
    return np.column_stack([xy, z]).astype(np.float32)


def strip_modes(a: np.ndarray, b: np.ndarray, z: float = 0.005) -> np.ndarray:
    """The two right actions for a strip a-b: pick an end, place it halfway to the middle."""
    mid = (a + b) / 2
    m = [np.array([[*e, z], [*(e + 0.5 * (mid - e)), z]]) for e in (a, b)]
    # Order the modes by x of the picked end, so mode 0 is a function of the cloud alone.
    m.sort(key=lambda act: -act[0, 0])
    return np.stack(m).astype(np.float32)


def toy_states(task: TaskSpec | str = "rope", n_states: int = 8, k_aux: int = 9, n_trials: int | None = None,
               bimodal: bool = True, n_points: int = 1500, seed: int = 0, label_noise: float = 0.0) -> list[ToyState]:
    """``n_states`` strips at random poses inside the task's workspace, K + 1 labels each.

    bimodal: labels split evenly between the two ends; otherwise every label is mode 0.
    label_noise: std (m) of Gaussian noise added to every labelled point.
    """
    task = get_task(task) if isinstance(task, str) else task
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(task.workspace.lo[:2]), np.asarray(task.workspace.hi[:2])
    n_trials = n_trials or n_states
    out = []
    for i in range(n_states):
        length = rng.uniform(0.20, 0.40)
        ang = rng.uniform(0, np.pi)
        half = 0.5 * length * np.array([np.cos(ang), np.sin(ang)])
        c = rng.uniform(lo + 0.2, hi - 0.2)
        a, b = c - half, c + half
        modes = strip_modes(a, b)
        # Balanced labels: the two ends alternate, in a shuffled order.
        which = rng.permutation(np.arange(k_aux + 1) % 2) if bimodal else np.zeros(k_aux + 1, dtype=int)
        acts = modes[which] + rng.normal(0, label_noise, size=(k_aux + 1, 2, 3)).astype(np.float32) * (label_noise > 0)
        acts = task.clip_to_workspace(acts)
        acts = acts.astype(np.float32)
        out.append(ToyState(points=strip_cloud(rng, a, b, n_points), a0=acts[0], auxiliary=acts[1:],
                            key=ToyTrial("toy", i % n_trials), modes=modes))
    return out


def sheet_cloud(n: int = 8000, seed: int = 0, radius: float = 0.18) -> np.ndarray:
    """A crumpled-sheet-like blob (m): enough points to leave ~3000 after 3.5 mm de-duplication."""
    rng = np.random.default_rng(seed)
    r = radius * np.sqrt(rng.random(n))
    th = rng.uniform(0, 2 * np.pi, n)
    xy = np.column_stack([r * np.cos(th) * 1.2, r * np.sin(th)])
    z = 0.03 * np.exp(-(r / radius) ** 2) * (1 + 0.3 * np.sin(5 * th)) + rng.random(n) * 0.004
    return np.column_stack([xy, z]).astype(np.float32)


def assign_modes(cands: np.ndarray, modes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest mode of each candidate (n,) and its mean point distance (m) to it (n,)."""
    d = np.linalg.norm(cands[:, None] - modes[None], axis=-1).mean(-1)
    idx = d.argmin(1)
    return idx, d[np.arange(len(cands)), idx]


# -- stage 2: knob strips with a known preference ----------------------------------------------------------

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
                  seed: int = 0) -> list[ToyState]:
    """Stage-1 data: knob strips, labels split evenly between the two ends (both are "good")."""
    task = get_task(task) if isinstance(task, str) else task
    rng = np.random.default_rng([seed, 101])
    out = []
    for i in range(n_states):
        pts, modes = _knob_strip(rng, task, n_points)
        which = rng.permutation(np.arange(k_aux + 1) % 2)
        out.append(_state(pts, modes[which], ToyTrial("toy-sl", i), modes))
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
        out.append(ToyPreferenceState(pts, np.asarray(cands, np.float32), ann, ToyTrial(session, i), None, split,
                                      modes=modes, preferred=preferred))
    return out
