"""Fixtures for the viewer tests: a seeded rope state and a viewer on a free local port."""

from __future__ import annotations

import numpy as np
import pytest

from console.viewer import Viewer, ViewerState
from hardware.cloud import PointCloud
from hardware.tasks import ROPE, TSHIRT


@pytest.fixture(scope="module")
def rope_cloud() -> PointCloud:
    """The simulated rope's coloured surface (about 2800 points), as the camera would see it."""
    from hardware.sim.registry import make_cell

    pts, cols = make_cell("rope", seed=0).obj.surface_samples()
    return PointCloud(pts, cols)


def ring_candidates(n: int = 8, radius: float = 0.3) -> np.ndarray:
    """n pick-and-place candidates on a ring, pointing inwards: far apart, so clicks are unambiguous."""
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    start = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(n, 0.01)], axis=1)
    end = start * np.array([0.6, 0.6, 1.0])
    return np.stack([start, end], axis=1).astype(np.float32)


@pytest.fixture
def rope_state(rope_cloud) -> ViewerState:
    n = 8
    ok = (True, True, False, True, True, True, False, True)
    why = tuple("" if v else f"arm-table clearance {i} cm < 6 cm" for i, v in enumerate(ok))
    return ViewerState(
        cloud=rope_cloud, task=ROPE, candidates=ring_candidates(n), rewards=np.linspace(-1.0, 1.0, n),
        safety_ok=ok, safety_reasons=why, step=2, mode="guided",
        metrics_history=[{"iou": 0.1, "coverage": 0.2, "emd": 0.05}, {"iou": 0.2, "coverage": 0.3, "emd": 0.04}],
    )  # fmt: skip


@pytest.fixture
def fling_state() -> ViewerState:
    rng = np.random.default_rng(3)
    pts = rng.uniform((-0.3, -0.3, 0.0), (0.3, 0.3, 0.02), (500, 3))
    cands = rng.uniform((-0.3, -0.3, 0.0), (0.3, 0.3, 0.02), (4, 2, 3))
    return ViewerState(cloud=PointCloud(pts), task=TSHIRT, candidates=cands, rewards=rng.normal(size=4))


@pytest.fixture
def viewer(rope_state):
    v = Viewer(rope_state, port=0)
    try:
        yield v
    finally:
        v.close()
