"""The granular pile simulator and its scripted expert, tested through their public
surface: the SimObject protocol, the registry and the SimCell."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.primitives import Action, PrimitiveKind
from hardware.sim.base import SimCell, SimObject
from hardware.sim.granular import GranularPile
from hardware.sim.granular_expert import GranularExpert
from hardware.sim.registry import make_cell, make_expert
from hardware.targets import in_letter_t
from hardware.tasks import GRANULAR, TABLE

R = GranularPile.radius


def sweep(x0, y0, x1, y1) -> Action:
    return GRANULAR.make_action([[x0, y0, 0.004], [x1, y1, 0.004]])


def assert_sane(pile: GranularPile, n: int) -> None:
    pts = pile.object_points()
    assert pts.shape == (n, 3) and pts.dtype == np.float32
    assert np.isfinite(pts).all()
    lo, hi = np.asarray(TABLE.lo[:2]), np.asarray(TABLE.hi[:2])
    assert (pts[:, :2] >= lo - 1e-6).all() and (pts[:, :2] <= hi + 1e-6).all()
    assert (pts[:, 2] >= R - 1e-6).all(), "a nut sank into the table"


def monolayer(centre, size, spacing=2.1 * R) -> np.ndarray:
    """A square patch of touching-free nuts lying on the table."""
    g = np.arange(-size / 2, size / 2 + 1e-9, spacing)
    xy = np.array([[centre[0] + x, centre[1] + y] for x in g for y in g])
    return xy


def pile_from(xy: np.ndarray, seed: int = 0) -> GranularPile:
    n = len(xy)
    return GranularPile(GRANULAR, xy, np.full(n, R), np.full((n, 3), 120, np.uint8), np.random.default_rng(seed))


@pytest.fixture(scope="module")
def pile0() -> GranularPile:
    return GranularPile.random(GRANULAR, seed=0)


# ---------------------------------------------------------------- construction


def test_random_pile_is_a_disordered_heap_mostly_outside_the_t(pile0):
    assert isinstance(pile0, SimObject)
    assert len(pile0.object_points()) == 1200
    assert_sane(pile0, 1200)
    pts = pile0.object_points()
    ws = GRANULAR.workspace
    assert (pts[:, :2] >= np.asarray(ws.lo[:2]) - 0.02).all() and (pts[:, :2] <= np.asarray(ws.hi[:2]) + 0.02).all()
    assert in_letter_t(pts[:, :2].astype(np.float64)).mean() < 0.3
    # Heaps have height, but stand no taller than a few nuts (angle of repose).
    assert pts[:, 2].max() > 3 * R
    assert pts[:, 2].max() < 0.07
    # Settled: no two nuts interpenetrate.
    from scipy.spatial import cKDTree

    pairs = cKDTree(pts.astype(np.float64)).query_pairs(2 * R * 0.9)
    assert len(pairs) == 0


def test_random_piles_differ_by_seed_and_respect_size():
    a = GranularPile.random(GRANULAR, seed=1, n_particles=1000)
    b = GranularPile.random(GRANULAR, seed=2, n_particles=1000)
    assert len(a.object_points()) == len(b.object_points()) == 1000
    assert not np.array_equal(a.object_points(), b.object_points())
    with pytest.raises(ValueError):
        GranularPile.random(GRANULAR, seed=0, n_particles=0)


def test_initial_pile_is_at_rest(pile0):
    """A freshly built pile does not creep: sweeping empty table elsewhere moves nothing."""
    p = pile0.clone()
    before = p.state_arrays()["xy"]
    p.apply(sweep(-0.34, -0.34, -0.34, -0.20))  # a corner the seed-0 pile leaves empty
    assert np.array_equal(p.state_arrays()["xy"], before)


# ---------------------------------------------------------------- determinism


def test_same_seed_and_actions_give_bitwise_equal_state():
    actions = [sweep(0.3, -0.3, 0.0, 0.0), sweep(-0.3, 0.3, 0.0, 0.1), sweep(0.25, 0.25, -0.05, 0.1)]
    runs = []
    for _ in range(2):
        p = GranularPile.random(GRANULAR, seed=7, n_particles=1000)
        for a in actions:
            p.apply(a)
        runs.append(p.state_arrays())
    assert runs[0].keys() == runs[1].keys()
    for k in runs[0]:
        assert np.array_equal(runs[0][k], runs[1][k]), k


def test_clone_is_independent_and_replays_identically(pile0):
    original = pile0.clone()
    snapshot = original.state_arrays()
    c = original.clone()
    a = sweep(0.3, 0.05, -0.05, 0.1)
    c.apply(a)
    # The clone moved; the original did not.
    assert not np.array_equal(c.state_arrays()["xy"], snapshot["xy"])
    for k, v in original.state_arrays().items():
        assert np.array_equal(v, snapshot[k]), k
    # The original, given the same action, arrives at the very same state (rng included).
    original.apply(a)
    for k, v in original.state_arrays().items():
        assert np.array_equal(v, c.state_arrays()[k]), k


def test_surface_samples_are_deterministic_nut_brown(pile0):
    pts, cols = pile0.surface_samples()
    pts2, cols2 = pile0.clone().surface_samples()
    assert pts.dtype == np.float32 and pts.shape[1] == 3 and len(pts) >= len(pile0.object_points())
    assert cols.dtype == np.uint8 and cols.shape == pts.shape
    assert np.array_equal(pts, pts2) and np.array_equal(cols, cols2)
    assert np.isfinite(pts).all()
    c = cols.astype(int)
    assert (c[:, 0] > c[:, 1]).mean() > 0.99 and (c[:, 1] > c[:, 2]).mean() > 0.99  # brown: R > G > B
    assert len(np.unique(c, axis=0)) > 20  # varies per nut


# ---------------------------------------------------------------- physics


def test_sweep_carries_nuts_in_the_sweep_direction():
    patch = monolayer((-0.10, 0.0), 0.08)
    p = pile_from(patch)
    n = len(patch)
    info = p.apply(sweep(-0.20, 0.0, 0.10, 0.0))
    assert_sane(p, n)
    xy = p.object_points()[:, :2].astype(np.float64)
    in_band = np.abs(patch[:, 1]) < 0.04
    # The nuts in the board's path end up ahead of where the board stopped.
    assert (xy[in_band, 0] > 0.10).mean() > 0.9
    assert info["touched"] >= in_band.sum()
    # Everything that moved went with the board, not against it or sideways on average.
    d = xy - patch
    moved = np.hypot(*d.T) > 1e-3
    assert d[moved, 0].mean() > 0.15
    assert abs(d[moved, 1].mean()) < 0.02
    assert (d[:, 0] > -1e-3).all()


def test_carried_heap_spills_round_the_board_ends():
    """A patch wider than the board: its edges are left behind beside the path."""
    patch = monolayer((-0.10, 0.0), 0.16)
    p = pile_from(patch)
    p.apply(sweep(-0.22, 0.0, 0.10, 0.0))
    xy = p.object_points()[:, :2].astype(np.float64)
    beside = np.abs(patch[:, 1]) > 0.06
    assert np.hypot(*(xy[beside] - patch[beside]).T).max() < 0.02
    assert (xy[:, 0] > 0.10).sum() > 0.3 * len(patch)


def test_pushed_nuts_stack_up_and_relax_to_a_heap():
    patch = monolayer((-0.05, 0.0), 0.10)
    p = pile_from(patch)
    p.apply(sweep(-0.12, 0.0, 0.15, 0.0))
    pts = p.object_points()
    assert pts[:, 2].max() > 2.5 * R  # a monolayer became a heap with height
    assert pts[:, 2].max() < 0.06  # but it avalanched instead of walling up
    from scipy.spatial import cKDTree

    assert len(cKDTree(pts.astype(np.float64)).query_pairs(2 * R * 0.9)) == 0, "nuts interpenetrate"


def test_nuts_far_from_the_board_do_not_move(pile0):
    p = pile0.clone()
    before = p.object_points().astype(np.float64)
    start, end = np.array([0.30, 0.0]), np.array([0.05, -0.10])
    p.apply(sweep(*start, *end))
    after = p.object_points().astype(np.float64)
    u = (end - start) / np.linalg.norm(end - start)
    v = np.array([-u[1], u[0]])
    a = (before[:, :2] - start) @ u
    b = np.abs((before[:, :2] - start) @ v)
    far = (b > 0.05 + 0.10) | (a < -0.10) | (a > np.linalg.norm(end - start) + 0.25)
    assert far.sum() > 100
    assert np.array_equal(after[far], before[far])
    assert not np.array_equal(after[~far], before[~far])


def test_degenerate_and_edge_sweeps_keep_the_pile_sane(pile0):
    p = pile0.clone()
    before = p.state_arrays()
    p.apply(sweep(0.1, 0.1, 0.1, 0.1))  # zero length: nothing happens
    assert np.array_equal(p.state_arrays()["xy"], before["xy"])
    for a in (sweep(0.0, 0.0, 0.35, 0.35), sweep(0.35, -0.35, -0.35, -0.35), sweep(-0.35, 0.35, 0.35, 0.35)):
        p.apply(a)
        assert_sane(p, 1200)


def test_nuts_never_leave_the_table():
    """Even a board driven off the table's edge (no task would allow it) leaves nuts on it."""
    patch = monolayer((0.74, 0.0), 0.06)
    p = pile_from(patch)
    p.apply(Action(PrimitiveKind.SWEEP, np.array([[0.62, 0.0, 0.0], [0.95, 0.0, 0.0]]), GRANULAR.params))
    assert_sane(p, len(patch))
    assert p.object_points()[:, 0].max() <= TABLE.hi[0] + 1e-6


def test_apply_rejects_other_primitives(pile0):
    with pytest.raises(ValueError):
        pile0.clone().apply(Action(PrimitiveKind.FLING, np.zeros((2, 3)), GRANULAR.params))


# ---------------------------------------------------------------- expert


@pytest.fixture(scope="module")
def expert() -> GranularExpert:
    ex = make_expert("granular", vetted=False)
    assert isinstance(ex, GranularExpert)
    return ex


def _distinct(p: Action, q: Action) -> bool:
    return bool(np.abs(p.points[:, :2] - q.points[:, :2]).max() > 0.02)


@pytest.mark.parametrize("seed", [0, 3])
def test_expert_returns_k_plus_one_distinct_valid_sweeps(expert, seed):
    cell = make_cell("granular", seed)
    ann = expert.annotate(cell, k=9)
    actions = [ann.a0, *ann.auxiliary]
    assert len(actions) == 10
    for a in actions:
        assert a.primitive is PrimitiveKind.SWEEP
        GRANULAR.validate_action(a)
        assert np.linalg.norm(a.points[1, :2] - a.points[0, :2]) > 0.03
    for x in range(len(actions)):
        for y in range(x):
            assert _distinct(actions[x], actions[y]), (x, y)
    assert expert.annotate(cell, k=0).auxiliary == ()


def test_expert_auxiliary_actions_are_good_too(expert):
    cell = make_cell("granular", 5)
    base = cell.metrics(with_emd=False).iou
    ann = expert.annotate(cell, k=9)
    gains = [cell.clone().step(a, with_emd=False).metrics.iou - base for a in ann.auxiliary]
    assert sum(g > 0.02 for g in gains) >= 7, gains


def test_expert_annotation_is_deterministic(expert):
    cell = make_cell("granular", 1)
    a = expert.annotate(cell, k=9)
    b = expert.annotate(cell, k=9)
    assert np.array_equal(a.a0.points, b.a0.points)
    assert all(np.array_equal(x.points, y.points) for x, y in zip(a.auxiliary, b.auxiliary, strict=True))


@pytest.mark.parametrize("seed", [2, 4])
def test_expert_fills_the_t_within_a_few_sweeps(expert, seed):
    cell: SimCell = make_cell("granular", seed)
    start = cell.metrics(with_emd=False)
    ious = [start.iou]
    for _ in range(5):
        ious.append(cell.step(expert.annotate(cell, k=0).a0, with_emd=False).metrics.iou)
    assert_sane(cell.obj, 1200)
    assert ious[-1] > start.iou + 0.3, ious
    assert cell.metrics(with_emd=False).coverage > start.coverage + 0.3
    assert all(b > a - 0.03 for a, b in zip(ious, ious[1:], strict=False)), ious
