"""Candidate labels that do not pile up: the pure placement and what the viewer draws."""

from __future__ import annotations

import numpy as np
import pytest

from console.viewer._labels import LABEL_SPACING, leader_segments, spread_labels
from tests.console.viewer.conftest import ring_candidates


def pairwise_xy(p: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(p[:, None, :2] - p[None, :, :2], axis=-1)
    return d[~np.eye(len(p), dtype=bool)]


def clustered(n: int = 8, seed: int = 0) -> np.ndarray:
    """n anchors within 2 cm of each other, the way proposals cluster on a small object."""
    return np.random.default_rng(seed).uniform((-0.01, -0.01, 0.05), (0.01, 0.01, 0.05), (n, 3))


@pytest.mark.parametrize("seed", range(5))
def test_clustered_labels_end_at_least_the_spacing_apart(seed):
    a = clustered(seed=seed)
    p = spread_labels(a)
    assert p.shape == (8, 3) and p.dtype == np.float32
    assert pairwise_xy(p).min() >= LABEL_SPACING - 1e-6
    assert np.allclose(p[:, 2], a[:, 2])  # only moved in the table plane
    assert np.linalg.norm(p[:, :2] - a[:, :2], axis=1).max() < 4 * LABEL_SPACING  # and not far


def test_free_labels_stay_on_their_anchor_and_the_first_placed_keeps_its_own():
    far = ring_candidates(8).mean(axis=1)
    assert np.allclose(spread_labels(far), far)
    a = clustered()
    assert np.allclose(spread_labels(a, order=[5, 0, 1, 2, 3, 4, 6, 7])[5], a[5])


def test_placement_is_deterministic_and_checks_its_arguments():
    a = clustered()
    assert np.array_equal(spread_labels(a), spread_labels(a.copy()))
    assert spread_labels(np.zeros((0, 3))).shape == (0, 3)
    with pytest.raises(ValueError, match="permutation"):
        spread_labels(a, order=[0, 0, 1, 2, 3, 4, 5, 6])
    with pytest.raises(ValueError, match="spacing"):
        spread_labels(a, spacing=0)


def test_leaders_join_only_the_moved_labels_to_their_anchor():
    glyph = np.array([[0, 0, 0], [1, 0, 0]], np.float32)
    a = glyph + np.float32([0, 0, 0.05])
    b = np.array([[0, 0, 0.05], [1, 0.1, 0.05]], np.float32)
    seg = leader_segments(glyph, a, b)
    assert seg.shape == (1, 2, 3) and np.allclose(seg[0], [glyph[1], b[1]])


def test_the_viewer_spreads_clustered_labels_and_draws_leaders(viewer, rope_state):
    assert viewer.handles.leaders is None  # the ring fixture's labels are far apart
    c = rope_state.candidates * 0.05  # all eight within 2 cm of the centre
    viewer.update(rope_state.replace(candidates=c, selected=3))
    h = viewer.handles
    pos = np.array([lb.position for lb in h.labels])
    assert pairwise_xy(pos).min() >= LABEL_SPACING - 1e-6
    mid = c.mean(axis=1)
    assert np.allclose(pos[3, :2], mid[3, :2])  # the selected label stays on its glyph
    assert h.leaders is not None and len(h.leaders.points) >= 1
    starts = h.leaders.points[:, 0, :2]
    assert all(np.isclose(np.linalg.norm(mid[:, :2] - s_, axis=1), 0, atol=1e-6).any() for s_ in starts)
    viewer.update(rope_state)  # apart again: no leaders left behind
    assert viewer.handles.leaders is None
