"""The rope simulator and its scripted expert: determinism, physics sanity, expert quality."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.metrics import evaluate
from hardware.sim.base import SimCell, SimObject
from hardware.sim.registry import make_cell, make_expert
from hardware.sim.rope import ROPE_RADIUS, Rope, polyline_length, xy_crossings
from hardware.sim.rope_expert import RopeExpert, fit_circle
from hardware.targets import ROPE_CIRCLE_RADIUS, ROPE_LENGTH, circle_points
from hardware.tasks import ROPE, TABLE


def circle_rope(n: int = 64, scale: float = 1.0) -> Rope:
    """A rope lying exactly on the target circle (optionally shrunk) at the origin."""
    pts = circle_points(n).astype(np.float64)
    pts[:, :2] *= scale * ROPE_LENGTH / polyline_length(pts)
    pts[:, 2] = ROPE_RADIUS
    return Rope(ROPE, pts)


def random_actions(rope: Rope, rng: np.random.Generator, count: int) -> list:
    """Pick-and-places of random particles to random places in the workspace."""
    out = []
    lo, hi = np.asarray(ROPE.workspace.lo), np.asarray(ROPE.workspace.hi)
    for _ in range(count):
        i = int(rng.integers(rope.n))
        place = np.r_[rng.uniform(lo[:2], hi[:2]), ROPE_RADIUS]
        out.append(ROPE.make_action([ROPE.clip_to_workspace(rope.x[i]), place]))
    return out


def nonadjacent_min_distance(rope: Rope) -> float:
    x = rope.state_arrays()["positions"]
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    idx = np.arange(rope.n)
    gap = np.abs(idx[:, None] - idx[None])
    gap = np.minimum(gap, rope.n - gap)
    return float(d[gap >= 2].min())


@pytest.fixture(scope="module")
def rope0() -> Rope:
    return Rope.random(ROPE, seed=0)


# ---------------------------------------------------------------- construction


def test_registry_builds_a_rope_cell_that_follows_the_protocol():
    cell = make_cell("rope", seed=1)
    assert isinstance(cell.obj, Rope)
    assert isinstance(cell.obj, SimObject)
    assert cell.obj.n == 64


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_initial_state_is_a_tangled_loop_on_the_table(seed):
    rope = Rope.random(ROPE, seed)
    x = rope.state_arrays()["positions"]
    assert np.isfinite(x).all()
    assert abs(rope.length() - ROPE_LENGTH) < 0.05 * ROPE_LENGTH
    assert x[:, 2].min() >= ROPE_RADIUS - 1e-9
    assert ROPE.workspace.contains(x[:, :2].mean(axis=0).tolist() + [0.0])
    assert TABLE.contains(np.c_[x[:, :2], np.zeros(len(x))]).all()
    assert 1 <= len(rope.crossings()) <= 4
    assert nonadjacent_min_distance(rope) > 0.8 * 2 * ROPE_RADIUS
    # Not already solved.
    assert evaluate(rope.object_points(), ROPE, with_emd=False).iou < 0.4


def test_different_seeds_give_different_shapes():
    a = Rope.random(ROPE, 10).state_arrays()["positions"]
    b = Rope.random(ROPE, 11).state_arrays()["positions"]
    assert np.abs(a - b).max() > 0.05


@pytest.mark.parametrize("n", [40, 80])
def test_particle_count_can_vary(n):
    rope = Rope.random(ROPE, 5, n_particles=n)
    assert rope.n == n
    assert abs(rope.length() - ROPE_LENGTH) < 0.05 * ROPE_LENGTH


def test_particle_count_outside_range_is_rejected():
    with pytest.raises(ValueError, match="40, 80"):
        Rope.random(ROPE, 0, n_particles=20)


# ---------------------------------------------------------------- determinism


def test_same_seed_and_actions_give_bitwise_equal_state():
    a, b = Rope.random(ROPE, 7), Rope.random(ROPE, 7)
    for k, v in a.state_arrays().items():
        assert np.array_equal(v, b.state_arrays()[k]), k
    for act in random_actions(a, np.random.default_rng(0), 3):
        a.apply(act)
        b.apply(act)
    sa, sb = a.state_arrays(), b.state_arrays()
    assert set(sa) == {"positions", "velocities", "rng_state"}
    for k in sa:
        assert np.array_equal(sa[k], sb[k]), k


def test_clone_is_independent_and_replays_identically(rope0):
    original = rope0.state_arrays()
    twin = rope0.clone()
    acts = random_actions(rope0, np.random.default_rng(1), 2)
    for act in acts:
        twin.apply(act)
    assert np.abs(twin.state_arrays()["positions"] - original["positions"]).max() > 0.01
    for k, v in rope0.state_arrays().items():  # the original did not move
        assert np.array_equal(v, original[k]), k
    # Generator state is copied too: drawing from one does not advance the other.
    twin.rng.random()
    assert np.array_equal(rope0.state_arrays()["rng_state"], original["rng_state"])
    assert not np.array_equal(twin.state_arrays()["rng_state"], original["rng_state"])
    replay = rope0.clone()
    for act in acts:
        replay.apply(act)
    assert np.array_equal(replay.state_arrays()["positions"], twin.state_arrays()["positions"])


def test_cell_clone_carries_the_step_count():
    cell = make_cell("rope", 2)
    cell.step(make_expert("rope", vetted=False).annotate(cell).a0, with_emd=False)
    c2 = cell.clone()
    assert c2.steps_taken == 1
    assert c2.obj is not cell.obj


# ---------------------------------------------------------------- physics


def test_random_actions_keep_the_rope_sane():
    rope = Rope.random(ROPE, 3)
    rng = np.random.default_rng(3)
    for act in random_actions(rope, rng, 6):
        info = rope.apply(act)
        x = rope.state_arrays()["positions"]
        assert np.isfinite(x).all() and np.isfinite(rope.state_arrays()["velocities"]).all()
        assert abs(rope.length() - ROPE_LENGTH) < 0.05 * ROPE_LENGTH
        assert x[:, 2].min() >= ROPE_RADIUS - 1e-9  # never below the table top + radius
        assert TABLE.contains(np.c_[x[:, :2], np.zeros(len(x))]).all()
        # The grasped particle ends where it was put.
        assert info["place_error_xy"] < 0.02
        assert np.linalg.norm(x[info["grasp_index"], :2] - act.points[1][:2]) < 0.02
        assert info["peak_height"] == pytest.approx(ROPE.params.lift_height, abs=1e-6)
        assert nonadjacent_min_distance(rope) > 0.8 * 2 * ROPE_RADIUS


def test_grasps_the_particle_nearest_in_3d():
    rope = circle_rope()
    target = rope.x[10] + np.array([0.004, -0.003, 0.002])
    info = rope.apply(ROPE.make_action([target, [0.2, 0.0, ROPE_RADIUS]]))
    assert info["grasp_index"] == 10
    assert info["grasp_distance"] < 0.006


def test_far_side_of_the_loop_stays_put():
    """Friction: moving one side of a lying loop does not drag the opposite side."""
    rope = circle_rope()
    before = rope.state_arrays()["positions"]
    rope.apply(ROPE.make_action([rope.x[0], rope.x[0] + np.array([0.03, 0.0, 0.0])]))
    after = rope.state_arrays()["positions"]
    far = np.arange(24, 41)  # the opposite third of the ring
    assert np.abs(after[far] - before[far]).max() < 0.003
    assert np.abs(after[0] - before[0]).max() > 0.02


def test_rope_at_rest_stays_at_rest():
    rope = Rope.random(ROPE, 4)
    before = rope.state_arrays()["positions"]
    rope._settle(1.0)
    assert np.abs(rope.state_arrays()["positions"] - before).max() < 0.002


def test_dragged_strands_stack_on_top_instead_of_passing_through():
    rope = circle_rope()
    rope.apply(ROPE.make_action([rope.x[0], [-0.30, 0.0, ROPE_RADIUS]]))
    crossings = xy_crossings(rope.x)
    assert len(crossings) >= 2
    x, n = rope.x, rope.n
    dragged = set(range(0, 14)) | set(range(n - 14, n))  # segments near the grasped particle
    for up, lo, su, sl in crossings:
        z_up = x[up, 2] + su * (x[(up + 1) % n, 2] - x[up, 2])
        z_lo = x[lo, 2] + sl * (x[(lo + 1) % n, 2] - x[lo, 2])
        assert z_up - z_lo > ROPE_RADIUS  # stacked: about one rope thickness apart
        assert up in dragged and lo not in dragged
    assert nonadjacent_min_distance(rope) > 0.8 * 2 * ROPE_RADIUS


def test_object_points_follow_the_centre_line_at_about_5mm():
    rope = Rope.random(ROPE, 1)
    pts = rope.object_points()
    assert pts.dtype == np.float32 and pts.shape[1] == 3
    gaps = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
    assert 0.003 < np.median(gaps) < 0.007
    assert gaps.max() < 0.01
    assert abs(gaps.sum() - rope.length()) < 1e-3
    # A rope lying on the target circle scores almost perfectly; a shrunken one does not.
    assert evaluate(circle_rope().object_points(), ROPE, with_emd=False).iou > 0.9
    assert evaluate(circle_rope(scale=0.85).object_points(), ROPE, with_emd=False).iou < 0.5


def test_surface_samples_are_a_red_tube_and_deterministic():
    rope = Rope.random(ROPE, 2)
    pts, cols = rope.surface_samples()
    assert pts.dtype == np.float32 and cols.dtype == np.uint8 and pts.shape == cols.shape
    assert len(pts) > 2000
    assert pts[:, 2].min() >= -1e-6  # the tube touches, never enters, the table
    centre = rope.object_points().astype(np.float64)
    d = np.min(np.linalg.norm(pts[::7, None, :] - centre[None], axis=2), axis=1)
    assert np.all(np.abs(d - ROPE_RADIUS) < 0.004)
    assert (cols[:, 0] > 2 * cols[:, 1]).all() and (cols[:, 0] > 2 * cols[:, 2]).all()
    p2, c2 = rope.surface_samples()
    assert np.array_equal(pts, p2) and np.array_equal(cols, c2)


# ---------------------------------------------------------------- expert


def test_fit_circle_recovers_the_correspondence_in_either_direction():
    pts = circle_points(64).astype(np.float64)[:, :2] + np.array([0.05, -0.02])
    fwd = fit_circle(np.roll(pts, 5, axis=0), np.array([0.05, -0.02]))
    assert fwd.direction == 1 and fwd.deviation.max() < 1e-6
    rev = fit_circle(pts[::-1], np.array([0.05, -0.02]))
    assert rev.direction == -1 and rev.deviation.max() < 1e-6
    assert np.linalg.norm(fwd.targets - fwd.centre, axis=1) == pytest.approx(ROPE_CIRCLE_RADIUS)


def test_expert_returns_k_plus_one_distinct_valid_actions():
    cell = make_cell("rope", 0)
    expert = make_expert("rope", vetted=False)
    assert isinstance(expert, RopeExpert)
    for k in (9, 3):
        ann = expert.annotate(cell, k=k)
        acts = (ann.a0, *ann.auxiliary)
        assert len(acts) == k + 1
        x = cell.obj.state_arrays()["positions"]
        for a in acts:
            ROPE.validate_action(a)  # raises if outside the workspace
            assert np.min(np.linalg.norm(x - a.points[0], axis=1)) < 0.01  # picks the rope
        pts = np.stack([a.points for a in acts])
        for i in range(len(acts)):
            for j in range(i):
                assert np.abs(pts[i] - pts[j]).max() > 0.01
        # Genuinely different: several different stretches of rope are picked.
        picks = {int(np.argmin(np.linalg.norm(x - a.points[0], axis=1))) for a in acts}
        assert len(picks) >= min(k + 1, 5)


def test_expert_is_deterministic():
    cell = make_cell("rope", 1)
    expert = make_expert("rope", vetted=False)
    a = expert.annotate(cell)
    b = expert.annotate(cell, rng=np.random.default_rng(5))
    assert np.array_equal(a.a0.points, b.a0.points)


def test_expert_a0_moves_the_worst_stretch_towards_the_circle():
    rope = circle_rope()
    x = rope.x.copy()
    x[20:25, :2] *= 0.6  # dent one stretch inwards
    cell = SimCell(ROPE, Rope(ROPE, x), seed=0)
    a0 = make_expert("rope", vetted=False).annotate(cell).a0
    pick = int(np.argmin(np.linalg.norm(x - a0.points[0], axis=1)))
    assert 19 <= pick <= 25
    assert np.linalg.norm(a0.points[1][:2]) > np.linalg.norm(a0.points[0][:2]) + 0.04  # outwards


@pytest.mark.parametrize("seed", [0, 5])
def test_expert_untangles_and_improves_iou(seed):
    cell = make_cell("rope", seed)
    expert = make_expert("rope", vetted=False)
    start = cell.metrics(with_emd=False).iou
    ious = []
    for _ in range(10):
        ious.append(cell.step(expert.annotate(cell).a0, with_emd=False).metrics.iou)
    assert len(cell.obj.crossings()) == 0
    assert ious[-1] > start + 0.2
    assert max(ious) > 0.35
