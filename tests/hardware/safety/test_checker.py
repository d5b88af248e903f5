"""The safety checker: what it accepts, what it refuses and why, and what a plan guarantees."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.bench import planning_starts
from hardware.cell import cell_from_dict, load_cell
from hardware.errors import CellConfigError
from hardware.primitives import Action, PrimitiveKind
from hardware.safety import SafetyChecker, Verdict
from hardware.tasks import GRANULAR, ROPE, TSHIRT
from hardware.transforms import tool_down

SWEEP_OK = [[-0.2, -0.1, 0.0], [0.0, 0.2, 0.0]]
PICK_OK = [[0.15, -0.05, 0.01], [0.25, 0.15, 0.01]]
FLING_OK = [[-0.25, -0.15, 0.0], [0.25, -0.1, 0.0]]


def act(task, pts) -> Action:
    return Action(task.primitive, np.array(pts, dtype=float), task.params)


@pytest.mark.parametrize(("task", "pts", "arms"), [
    (GRANULAR, SWEEP_OK, ("left",)), (ROPE, PICK_OK, ("right",)), (TSHIRT, FLING_OK, ("left", "right"))])
def test_reachable_actions_get_a_safe_plan_from_home_to_home(checkers, task, pts, arms):
    ch = checkers(task.name)
    v = ch.check(act(task, pts))
    assert v.ok, v.summary()
    assert v.arms == arms and v.reasons == ()
    plan = v.plan
    assert np.allclose(plan.start, ch.world.home) and np.allclose(plan.end, ch.world.home)
    assert np.all(np.diff(plan.times) > 0) and plan.duration > 1.0
    assert plan.positions.shape == (len(plan.times), 14)
    assert not plan.positions.flags.writeable
    assert plan.segments[0].label == "approach" and plan.segments[-1].label == "home"
    assert v.timings.total_ms > 0 and v.timings.n_ik > 0 and v.timings.n_configs > 0
    # The certified clearances hold (lower bounds, metres).
    c = ch.cell.clearance
    assert v.clearance["arm_table"] >= c.arm_table_for(task.name) - 1e-9
    assert v.clearance["arm_arm"] >= c.arm_arm - 1e-9
    # Dense re-check: every sample of the executed trajectory, exactly.
    report = ch.recheck(plan, max_motion=0.01)
    assert report.violations == ()
    assert report.joint_excess <= 0 and report.velocity_ratio <= 1.0 + 1e-6
    assert report.min_distance["tool_table"] >= 0.0


def test_the_sweep_touches_down_at_contact_height(checkers):
    ch = checkers("granular")
    v = ch.check(act(GRANULAR, SWEEP_OK))
    seg = next(s for s in v.plan.segments if s.label == "sweep")
    ch.world.set_tool(ch.cell.tools["board"], GRANULAR.params.board_width, arms=(0,))
    for k in range(seg.start, seg.stop + 1):
        pos, rot = ch.world.tcp_pose(0, v.plan.positions[k])
        assert pos[2] == pytest.approx(GRANULAR.params.contact_height, abs=ch.cell.limits.ik_position_tolerance)
        assert rot[2, 2] < -0.999


@pytest.mark.parametrize(("pts", "check", "words"), [
    ([[0.9, 0.0, 0.0], [0.0, 0.0, 0.0]], "bounds", "off the table"),
    ([[0.0, 0.0, -0.2], [0.1, 0.0, 0.0]], "bounds", "below the table top"),
    ([[0.5, 0.0, 0.0], [0.0, 0.0, 0.0]], "workspace", "x=+0.500"),
])
def test_points_off_the_table_or_workspace_are_refused_before_any_kinematics(checkers, pts, check, words):
    v = checkers("granular").check(act(GRANULAR, pts))
    assert not v.ok and v.plan is None
    assert v.reasons[0].check == check and words in v.reasons[0].message
    assert v.timings.n_ik == 0


def test_an_unreachable_point_names_the_waypoint_and_the_residual(cell):
    ch = SafetyChecker(cell)  # no task: only the table and the arms' boxes apply
    v = ch.check(Action(PrimitiveKind.PICK_PLACE, [[0.0, 0.55, 0.0], [0.0, 0.5, 0.0]], ROPE.params))
    assert not v.ok
    r = v.reasons[0]
    assert r.check in ("ik", "reach", "joint_limits") and r.waypoint == "approach" and r.arm in ("left", "right")
    assert "mm" in r.message or "reach" in r.message
    assert {x.arm for x in v.reasons} == {"left", "right"}  # both arms were tried
    ch.close()


def test_fling_points_too_close_together_are_refused_by_the_precheck_before_pybullet(checkers):
    v = checkers("tshirt").check(act(TSHIRT, [[-0.02, 0.0, 0.0], [0.02, 0.0, 0.0]]))
    assert not v.ok and len(v.reasons) == 1
    r = v.reasons[0]
    assert r.check == "grasp_separation" and r.distance == pytest.approx(0.04, abs=1e-6) and r.limit == 0.15
    assert "4.0 cm apart" in r.message and "15 cm" in r.message
    far_in_y = checkers("tshirt").check(act(TSHIRT, [[0.0, -0.2, 0.0], [0.02, 0.2, 0.0]]))
    assert all(x.check != "grasp_separation" for x in far_in_y.reasons)  # 40 cm apart: for PyBullet to judge
    assert v.timings.n_ik == 0 and v.timings.n_configs == 0  # no IK, no collision query: geometry alone


def test_without_the_precheck_close_fling_points_fail_on_arm_to_arm_distance(cell):
    import dataclasses

    task = dataclasses.replace(TSHIRT, min_grasp_separation=0.0)
    ch = SafetyChecker(cell, task)
    v = ch.check(act(task, [[-0.02, 0.0, 0.0], [0.02, 0.0, 0.0]]))
    ch.close()
    assert not v.ok
    r = v.reasons[0]
    assert r.check == "arm_arm" and r.distance is not None and r.distance < 0.06
    assert "left/" in r.message and "right/" in r.message and "cm" in r.message and "6.0 cm" in r.message


def test_rope_keeps_six_centimetres_from_the_table(checkers, cell):
    assert checkers("rope").arm_table == 0.06 and checkers("granular").arm_table == 0.04


def test_a_straight_move_that_collides_is_planned_around_and_certified(checkers):
    ch = checkers("rope")
    a = act(ROPE, PICK_OK)
    v = ch.check(a)
    arm = ch.cell.arm_names.index(v.arms[0])
    approach = v.plan.positions[next(s for s in v.plan.segments if s.label == "approach").stop]
    starts = planning_starts(ch, arm, 1, seed=3, target=approach)
    assert starts, "no start needing a plan was found"
    v2 = ch.check(a, start=starts[0])
    assert v2.ok, v2.summary()
    assert v2.planned == ("approach",)
    assert v2.plan.segments[0].kind == "planned" and v2.timings.planning_ms > 0
    assert np.allclose(v2.plan.start, starts[0])
    assert ch.recheck(v2.plan, max_motion=0.01).violations == ()


def test_going_home_from_mid_motion_lifts_the_tool_first(checkers):
    ch = checkers("granular")
    v = ch.check(act(GRANULAR, SWEEP_OK))
    sweep = next(s for s in v.plan.segments if s.label == "sweep")
    mid = v.plan.positions[(sweep.start + sweep.stop) // 2]
    h = ch.plan_home(mid, tool="board")
    assert h.ok, h.summary()
    assert h.plan.segments[0].label == "lift" and h.plan.segments[0].kind == "linear"
    assert np.allclose(h.plan.end, ch.world.home)
    assert ch.recheck(h.plan).violations == ()


def in_the_table(ch) -> np.ndarray:
    """Home, but the left arm's fingers 2 cm into the table top."""
    w = ch.world
    w.set_tool(ch.cell.tools["gripper"], arms=(0,))
    res = w.ik(0, np.array([-0.25, 0.0, -0.02]), tool_down([1.0, 0.0]), [w.arms[0].home])
    assert res.ok
    q = w.home.copy()
    q[:7] = res.q
    return q


def test_a_start_in_collision_is_refused(checkers):
    ch = checkers("granular")
    v = ch.check(act(GRANULAR, SWEEP_OK), start=in_the_table(ch))
    assert not v.ok and "start configuration is not safe" in v.reasons[0].message
    assert "into the table" in v.reasons[0].message


def test_verdict_has_a_plan_exactly_when_ok():
    with pytest.raises(ValueError):
        Verdict(ok=True, action=None)
    with pytest.raises(ValueError):
        Verdict(ok=False, action=None)


def test_an_unsafe_home_is_a_cell_error(checkers):
    d = load_cell().to_dict()
    d["arms"][0]["home"] = [float(v) for v in in_the_table(checkers("rope"))[:7]]
    with pytest.raises(CellConfigError, match="home configuration is not safe"):
        SafetyChecker(cell_from_dict(d))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("joint", [0, 3, 7, 13])
def test_a_non_finite_joint_reading_never_gets_a_plan(checkers, bad, joint):
    ch = checkers("rope")
    q = ch.world.home.copy()
    q[joint] = bad
    v = ch.check(act(ROPE, PICK_OK), start=q)
    assert not v.ok and v.plan is None and v.reasons[0].check == "joint_state"
    assert "not a finite angle" in v.reasons[0].message and str(bad) in v.reasons[0].message
    h = ch.plan_home(q)
    assert not h.ok and h.plan is None and h.reasons[0].check == "joint_state"


@pytest.mark.parametrize("n", [0, 7, 13, 15, 28])
def test_a_start_of_the_wrong_length_is_refused_not_a_traceback(checkers, n):
    ch = checkers("rope")
    q = np.resize(ch.world.home, n)
    v = ch.check(act(ROPE, PICK_OK), start=q)
    assert not v.ok and v.reasons[0].check == "joint_state"
    assert f"has {n} values" in v.reasons[0].message and "14 joints" in v.reasons[0].message
    h = ch.plan_home(q)
    assert not h.ok and h.reasons[0].check == "joint_state"


@pytest.mark.parametrize(("joint", "side"), [(0, -1), (3, +1), (8, +1), (13, -1)])
def test_a_start_beyond_a_joint_limit_is_refused_naming_the_joint_and_value(checkers, joint, side):
    from hardware.safety.jointstate import LIMIT_TOLERANCE

    ch = checkers("rope")
    w = ch.world
    q = w.home.copy()
    q[joint] = (w.upper[joint] if side > 0 else w.lower[joint]) + side * 3 * LIMIT_TOLERANCE
    for v in (ch.check(act(ROPE, PICK_OK), start=q), ch.plan_home(q)):
        assert not v.ok and v.plan is None
        (r,) = v.reasons
        assert r.check == "joint_state" and r.arm == w.joint_names[joint].split("/")[0]
        assert w.joint_names[joint] in r.message and f"{q[joint]:+.4f}" in r.message and "beyond its limits" in r.message
    # Within the tolerance of a limit is a reading the arms can give (at a hard stop): not refused as a state.
    q[joint] = (w.upper[joint] if side > 0 else w.lower[joint]) + side * LIMIT_TOLERANCE / 2
    assert all(r.check != "joint_state" for r in ch.check(act(ROPE, PICK_OK), start=q).reasons)


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")
def test_nan_fails_every_clearance_comparison(checkers):
    """A NaN distance (a broken geometry query) is a violation, never a pass."""
    ch = checkers("rope")
    cs = ch._constraints((0, 1), False)
    real = cs.distances

    def nan_distances(q, radius, rows=None):
        d = real(q, radius, rows)
        d[0] = np.nan
        return d
    cs.distances = nan_distances
    try:
        assert ch._config_problems(ch.world.home, (0, 1), "at home", contact=False)
        q = ch.world.home.copy()
        q[1] += 0.05
        with pytest.raises(Exception, match="clearance|collision"):
            ch._certify_rows([ch.world.home, q], (0, 1), "probe", contact=False)
    finally:
        del cs.distances


def test_an_idle_arm_away_from_home_is_named_and_certified_on_its_way_home(checkers):
    """The arm that does not act starts elsewhere; the final home segment brings it home too, so that
    segment names it and certifies its motion (table, self, arm-arm): a straight way home that is not
    safe for it is planned around or refused, never accepted unchecked."""
    ch = checkers("rope")
    w = ch.world
    (q,) = planning_starts(ch, 0, 1, seed=1)  # the left arm: safe where it is, not on the straight way home
    v = ch.check(act(ROPE, PICK_OK), start=q)
    assert v.ok and v.arms == ("right",), v.summary()
    plan = v.plan
    home = plan.segments[-1]
    assert home.label == "home" and set(home.arms) == {"left", "right"}
    assert home.kind == "planned"  # the straight move does not certify for the left arm
    for s in plan.segments:  # every arm whose joints change in a segment is named in it
        for k, arm in enumerate(plan.arms):
            if not np.all(plan.positions[s.start:s.stop + 1, 7 * k:7 * k + 7] == plan.positions[s.start, 7 * k:7 * k + 7]):
                assert arm in s.arms, (s.label, arm)
    assert plan.tool_arms == ("right",) and set(plan.moving_arms()) == {"left", "right"}
    assert np.allclose(plan.end, w.home)
    assert ch.recheck(plan, max_motion=0.01).violations == ()


def test_the_exact_query_radius_changes_how_much_a_check_certifies_never_its_verdict(checkers, monkeypatch):
    """Decision 0100: below EXACT_CAP a distance is exact, beyond it a lower bound, and a piece closes only on
    lower bounds, so the cap may change the work (pieces certified), never the verdict or the plan."""
    import hardware.safety.checker as checker_module
    from hardware.bench import random_action

    rng = np.random.default_rng(7)
    cases = [(task, act(task, pts)) for task, pts in ((ROPE, PICK_OK), (TSHIRT, FLING_OK))]
    cases += [(task, random_action(task, rng)) for task in (ROPE, TSHIRT) for _ in range(3)]

    def outcome(cap: float):
        monkeypatch.setattr(checker_module, "EXACT_CAP", cap)
        got, probes = [], 0
        for task, a in cases:
            v = checkers(task.name).check(a)
            got.append((v.ok, v.reasons[0].check if v.reasons else None,
                        None if v.plan is None else v.plan.positions.tobytes()))
            probes += v.timings.n_configs
        return got, probes

    narrow, narrow_probes = outcome(0.03)
    wide, wide_probes = outcome(0.12)
    assert wide == narrow
    assert any(ok for ok, _, _ in wide) and not all(ok for ok, _, _ in wide)  # both kinds of verdict compared
    assert wide_probes < narrow_probes  # what the wider radius is for: fewer pieces to certify
