"""The T-shirt simulator and its scripted expert: determinism, physics sanity, scores, expert."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.geometry import polygon_contains
from hardware.metrics import evaluate
from hardware.primitives import Action, PrimitiveKind
from hardware.sim.base import SimCell, SimObject
from hardware.sim.cloth import TShirt, build_mesh
from hardware.sim.cloth_expert import TShirtExpert
from hardware.sim.registry import make_cell, make_expert
from hardware.targets import TSHIRT_OUTLINE, polygon_area
from hardware.tasks import TABLE, TSHIRT


def _score(shirt: TShirt):
    return evaluate(shirt.object_points(), TSHIRT, rotation_tolerant=True, with_emd=False)


def _fling(shirt: TShirt, a: str, b: str) -> Action:
    pts = np.stack([shirt.landmark_position(a), shirt.landmark_position(b)])
    return TSHIRT.make_action(TSHIRT.clip_to_workspace(pts[np.argsort(pts[:, 0])]))


def _edge_ratio(shirt: TShirt) -> np.ndarray:
    m = shirt.mesh
    e = m.edges
    now = np.linalg.norm(shirt.x[e[:, 0]] - shirt.x[e[:, 1]], axis=1)
    return now / np.linalg.norm(m.rest[e[:, 0]] - m.rest[e[:, 1]], axis=1)


@pytest.fixture(scope="module")
def crumpled() -> TShirt:
    return TShirt.random(TSHIRT, seed=7)


@pytest.fixture(scope="module")
def flung(crumpled):
    """The crumpled shirt after a fling by both sleeve tips, with every step's positions."""
    shirt = crumpled.clone()
    shirt.trace = []
    info = shirt.apply(_fling(shirt, "sleeve_tip_left", "sleeve_tip_right"))
    return shirt, info


# ------------------------------------------------------------------------- mesh and flat shirt
def test_mesh_is_the_outline_with_enough_nodes():
    m = build_mesh()
    assert m.n_nodes >= 300
    assert m.tris.min() >= 0 and m.tris.max() < m.n_nodes
    assert len(np.unique(m.tris)) == m.n_nodes  # no orphan nodes
    e1 = m.rest[m.tris[:, 1]] - m.rest[m.tris[:, 0]]
    e2 = m.rest[m.tris[:, 2]] - m.rest[m.tris[:, 0]]
    signed = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    assert (signed > 0).all()  # consistently wound, no degenerate triangles
    assert signed.sum() == pytest.approx(polygon_area(TSHIRT_OUTLINE), rel=0.02)
    centroids = m.rest[m.tris].mean(axis=1)
    assert polygon_contains(TSHIRT_OUTLINE, centroids).all()
    for name in ("shoulder_left", "sleeve_tip_right", "hem_left", "cuff_bottom_right"):
        assert 0 <= m.landmarks[name] < m.n_nodes


@pytest.mark.parametrize("angle", [0.0, 1.1])
def test_flat_shirt_scores_full_coverage(angle):
    shirt = TShirt.flat(TSHIRT, angle=angle, offset=(0.05, -0.03))
    m = _score(shirt)
    assert 0.97 <= m.coverage <= 1.03
    if angle == 0.0:  # the metric's target rotations are multiples of 90 degrees
        assert m.iou >= 0.9


def test_is_a_sim_object_built_by_the_registry():
    cell = make_cell("tshirt", 3)
    assert isinstance(cell.obj, TShirt)
    assert isinstance(cell.obj, SimObject)
    assert isinstance(make_expert("tshirt", vetted=False), TShirtExpert)
    assert isinstance(make_expert("tshirt").inner, TShirtExpert)


# ------------------------------------------------------------------------- crumpled initial states
def test_random_states_are_crumpled_and_varied():
    covs, shapes = [], []
    for seed in range(5):
        s = TShirt.random(TSHIRT, seed)
        covs.append(_score(s).coverage)
        shapes.append(s.object_points())
        assert np.isfinite(s.x).all()
        assert (s.x[:, 2] >= s.params.thickness - 1e-9).all()
    assert max(covs) < 0.8 and np.mean(covs) < 0.6
    assert not np.allclose(shapes[0], shapes[1])


# ------------------------------------------------------------------------- determinism and cloning
def test_same_seed_and_actions_are_bitwise_identical():
    a, b = TShirt.random(TSHIRT, 11), TShirt.random(TSHIRT, 11)
    for k, v in a.state_arrays().items():
        np.testing.assert_array_equal(v, b.state_arrays()[k])
    act = _fling(a, "hem_left", "hem_right")
    a.apply(act)
    b.apply(act)
    sa, sb = a.state_arrays(), b.state_arrays()
    assert set(sa) >= {"positions", "velocities", "rng_state"}
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k])
    assert not np.array_equal(TShirt.random(TSHIRT, 12).state_arrays()["positions"], sa["positions"])


def test_clone_is_independent(crumpled, flung):
    before = crumpled.state_arrays()
    clone = crumpled.clone()
    clone.rng.random(5)  # the clone's generator is its own
    clone.x[0, 0] += 1.0
    after = crumpled.state_arrays()
    for k in before:
        np.testing.assert_array_equal(before[k], after[k])
    # The fixture flung a clone of `crumpled`; a fresh clone flung the same way agrees with it.
    again = crumpled.clone()
    again.apply(_fling(again, "sleeve_tip_left", "sleeve_tip_right"))
    np.testing.assert_array_equal(again.state_arrays()["positions"], flung[0].state_arrays()["positions"])


# ------------------------------------------------------------------------- physics sanity
def test_fling_physics_stays_sane(flung):
    shirt, info = flung
    trace = np.stack(shirt.trace)
    assert np.isfinite(trace).all()
    assert trace[:, :, 2].min() >= shirt.params.thickness - 1e-9  # never below the table
    assert trace[:, :, 2].max() > 0.4  # it was really lifted
    lo, hi = np.asarray(TABLE.lo[:2]), np.asarray(TABLE.hi[:2])
    assert ((trace[:, :, :2] >= lo) & (trace[:, :, :2] <= hi)).all()  # stays on the table
    r = _edge_ratio(shirt)
    assert r.min() > 0.25 and r.max() < 1.6  # a crease may crush one edge; nothing tears
    assert np.percentile(r, 2) > 0.7 and np.percentile(r, 98) < 1.3
    assert 0.95 < np.median(r) < 1.05
    assert np.abs(shirt.v).max() < 0.05  # settled
    assert info["grasped_nodes"] == [shirt.landmark("sleeve_tip_left"), shirt.landmark("sleeve_tip_right")]
    assert info["grasp_width_m"] <= TSHIRT.params.max_grasp_distance


def test_fling_result_depends_on_the_grasp(crumpled, flung):
    good = _score(flung[0]).coverage
    start = _score(crumpled).coverage
    one = crumpled.clone()
    p = one.landmark_position("shoulder_left")
    one.apply(TSHIRT.make_action(TSHIRT.clip_to_workspace(np.stack([p, p]))))
    near = crumpled.clone()
    near.apply(_fling(near, "neck_left", "neck_right"))
    assert good > 0.85 and good > start + 0.3
    assert _score(one).coverage < good - 0.3
    assert _score(near).coverage < good - 0.2


def test_fling_plan_follows_the_task_parameters(crumpled):
    prm = TSHIRT.params
    wide = crumpled.fling_plan(_fling(crumpled, "sleeve_tip_left", "sleeve_tip_right"))
    narrow = crumpled.fling_plan(_fling(crumpled, "neck_left", "neck_right"))
    for plan in (wide, narrow):
        wp = plan["waypoints"]
        assert wp["lift"][:, 2] == pytest.approx([prm.lift_height] * 2)
        assert wp["ready"][:, 0] == pytest.approx([-plan["width"] / 2, plan["width"] / 2])
        assert (wp["throw"] - wp["ready"])[:, 1] == pytest.approx([prm.fling_distance] * 2)
        assert (wp["throw"] - wp["lay"])[:, 1] == pytest.approx([prm.lay_distance] * 2)
        xy = np.concatenate(list(wp.values()))[:, :2]
        assert ((xy >= np.asarray(TABLE.lo[:2])) & (xy <= np.asarray(TABLE.hi[:2]))).all()
    assert wide["width"] == pytest.approx(min(0.672, prm.max_grasp_distance), abs=0.01)
    assert narrow["width"] < 0.15
    before = crumpled.x.copy()
    crumpled.fling_plan(_fling(crumpled, "hem_left", "hem_right"))
    np.testing.assert_array_equal(crumpled.x, before)  # planning moves nothing


def test_grippers_on_bare_table_hold_nothing(crumpled):
    corners = np.array([[-0.49, 0.44, 0.0], [0.49, 0.44, 0.0]])
    assert np.linalg.norm(crumpled.x[:, None, :2] - corners[None, :, :2], axis=-1).min() > 0.05
    shirt = crumpled.clone()
    info = shirt.apply(TSHIRT.make_action(corners))
    assert info["grasped_nodes"] == [None, None]
    np.testing.assert_array_equal(shirt.x, crumpled.x)
    # One gripper on the cloth, one on the table: the same as both on that one point.
    p = crumpled.landmark_position("hem_left")
    one = crumpled.clone()
    one.apply(TSHIRT.make_action(np.stack([p, corners[1]])))
    twice = crumpled.clone()
    twice.apply(TSHIRT.make_action(np.stack([p, p])))
    np.testing.assert_array_equal(one.x, twice.x)
    assert not np.array_equal(one.x, crumpled.x)


def test_apply_refuses_other_primitives(crumpled):
    sweep = Action(PrimitiveKind.SWEEP, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="fling"):
        crumpled.clone().apply(sweep)


# ------------------------------------------------------------------------- rendering samples
def test_surface_samples_are_dense_blue_and_deterministic(crumpled):
    pts, cols = crumpled.surface_samples()
    pts2, cols2 = crumpled.surface_samples()
    np.testing.assert_array_equal(pts, pts2)
    np.testing.assert_array_equal(cols, cols2)
    assert pts.dtype == np.float32 and pts.shape[1] == 3
    assert cols.dtype == np.uint8 and cols.shape == pts.shape
    assert 0.6 < len(pts) * 0.005**2 / polygon_area(TSHIRT_OUTLINE) < 1.6  # about 5 mm apart
    assert (cols[:, 2] > cols[:, 0]).all()  # blue
    flat_pts, _ = TShirt.flat(TSHIRT).surface_samples()
    from scipy.spatial import cKDTree

    d, _ = cKDTree(flat_pts).query(flat_pts, k=2)
    assert 0.002 < np.median(d[:, 1]) < 0.007


# ------------------------------------------------------------------------- expert
@pytest.mark.parametrize("k", [0, 9, 20])
def test_expert_returns_distinct_valid_actions(k):
    cell = make_cell("tshirt", 5)
    ann = TShirtExpert(TSHIRT).annotate(cell, k=k, rng=np.random.default_rng(0))
    acts = [ann.a0, *ann.auxiliary]
    assert len(acts) == k + 1
    for a in acts:
        TSHIRT.validate_action(a)
        assert a.primitive is PrimitiveKind.FLING
        assert a.points[0, 0] <= a.points[1, 0]  # left first
        assert np.linalg.norm(a.points[0, :2] - a.points[1, :2]) > 0.03
    for i in range(len(acts)):
        for j in range(i):
            same = np.abs(acts[i].points - acts[j].points).max() < 1e-3
            swapped = np.abs(acts[i].points[::-1] - acts[j].points).max() < 1e-3
            assert not (same or swapped)


def test_expert_auxiliary_pairs_grasp_different_parts():
    cell = make_cell("tshirt", 9)
    ann = TShirtExpert(TSHIRT).annotate(cell, k=9)
    grasped = {tuple(sorted(cell.obj.nearest_node(p) for p in a.points)) for a in [ann.a0, *ann.auxiliary]}
    assert len(grasped) == 10


def test_expert_fling_unfolds_on_average():
    expert = TShirtExpert(TSHIRT)
    gains, after = [], []
    for seed in (21, 22, 23):
        cell = SimCell(TSHIRT, TShirt.random(TSHIRT, seed), seed)
        before = cell.metrics(with_emd=False).coverage
        step = cell.step(expert.annotate(cell, k=0).a0, with_emd=False)
        gains.append(step.metrics.coverage - before)
        after.append(step.metrics.coverage)
    assert np.mean(gains) > 0.3
    assert min(after) > 0.8
