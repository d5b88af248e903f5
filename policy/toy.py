"""Synthetic stage-1 data with a known answer, for tests, benchmarks and smoke runs.

Each state is a straight strip of rope-like points; the labelled action picks one end
of the strip and places it halfway to the middle. Both ends are right (two modes), so
a policy that collapses onto one mode, or ignores the cloud, is caught by counting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hardware.tasks import TaskSpec, get_task
from policy.data import SLSample, Trial


@dataclass(frozen=True, eq=False)
class ToyState(SLSample):
    """An ``SLState`` plus its true modes (m, 2, 3), metres, world frame."""

    modes: np.ndarray | None = None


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
                            key=Trial("toy", i % n_trials), modes=modes))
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
