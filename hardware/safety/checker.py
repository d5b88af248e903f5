"""The safety checker: every action is checked, and planned, before any driver sees it.

``SafetyChecker.check(action)`` runs, in order, stopping at the first failure of a candidate
arm assignment (and trying the next assignment, if any):

1. the action's points lie on the table and in the task's workspace and the arm's box;
2. the primitive's waypoints (``hardware.waypoints``) have IK solutions within the cell's
   position/orientation tolerance and joint limits less a margin; straight-line moves are
   sampled every ``cartesian_step`` and solved continuously;
3. every straight joint move between consecutive configurations is *certified*: arm–table,
   tool–table, arm–arm and self clearances hold on the whole continuous move, not only at
   samples. A move between two samples displaces no point by more than L (the motion bound
   of ``CellWorld``), so distances ≥ limit + L/2 at both ends prove the move; otherwise it is
   bisected until proved or a sample is found below the limit;
4. a free move that fails (3) is planned around with OMPL RRTConnect and certified again;
5. the path is time-parameterised (trapezoidal, joint velocity/acceleration limits, TCP speed
   on contact moves) and sealed into a ``Plan``: the only thing a robot will execute.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from hardware.cell import CellConfig, load_cell
from hardware.errors import CellConfigError, InvalidActionError
from hardware.primitives import Action
from hardware.safety.constraints import KIND_NAMES, ConstraintSet
from hardware.safety.constraints import Limits as CLimits
from hardware.safety.jointstate import JointProblem, joint_state_problems
from hardware.safety.planner import JointPlanner
from hardware.safety.precheck import precheck
from hardware.safety.types import CheckFailure, Plan, PlanSegment, Timings, Verdict, _issue
from hardware.safety.world import CellWorld
from hardware.tasks import TaskSpec, get_task
from hardware.transforms import matrix_from_quat, quat_angle, quat_from_matrix
from hardware.waypoints import Move, WaypointPlan, assign_arms, primitive_waypoints

MAX_JUMP = 0.5  # rad a joint may change per cartesian_step of a straight move
LINE_COARSE = 0.10  # m between IK solutions solved in sequence along a straight move
EXACT_CAP = 0.12  # m beyond a limit up to which exact PyBullet distances are asked for
LIFT_CLEAR = 0.10  # m: plan_home first lifts a low tool straight up to this height
_CANNED_SEEDS = (
    (0.0, 0.3, 0.0, -2.0, 0.0, 2.3, 0.785),
    (0.0, 0.8, 0.0, -1.5, 0.0, 2.3, 0.785),
    (0.0, -0.3, 0.0, -2.4, 0.0, 2.1, 0.785),
    (0.0, 0.2, 0.0, -1.2, 0.0, 1.4, 0.785),
    (0.0, 0.5, 0.0, -2.8, 0.0, 3.3, 0.785),
    (0.0, -0.2, 0.0, -2.9, 0.0, 2.7, 0.785),
)
_CLEARANCE_CHECKS = {"arm_table", "tool_table", "arm_arm", "self_collision"}
_LABELS = {"arm_table": "arm–table clearance", "tool_table": "tool–table clearance",
           "arm_arm": "arm–arm clearance", "self": "self-collision"}


@dataclass(frozen=True)
class RecheckReport:
    """A dense re-check of a plan: ``violations`` (empty = safe), the smallest distance found
    per category (m; exact below the limit, else a lower bound from link AABBs), samples
    taken, the largest joint-limit excess (rad, <= 0 is within) and the largest joint
    velocity as a fraction of the limit."""

    violations: tuple[str, ...]
    min_distance: dict[str, float]
    samples: int
    joint_excess: float
    velocity_ratio: float


class _Fail(Exception):
    def __init__(self, failure: CheckFailure):
        super().__init__(failure.message)
        self.failure = failure


def _slerp(qa: np.ndarray, qb: np.ndarray, f: float) -> np.ndarray:
    qa, qb = np.asarray(qa, dtype=np.float64), np.asarray(qb, dtype=np.float64)
    d = float(qa @ qb)
    if d < 0:
        qb, d = -qb, -d
    if d > 0.9995:
        q = qa + f * (qb - qa)
        return q / np.linalg.norm(q)
    th = np.arccos(d)
    return (np.sin((1 - f) * th) * qa + np.sin(f * th) * qb) / np.sin(th)


class SafetyChecker:
    """Checks and plans actions for one cell (and optionally one task, whose workspace and
    arm–table clearance then apply). Owns a PyBullet DIRECT client; not thread-safe."""

    def __init__(self, cell: CellConfig | None = None, task: TaskSpec | str | None = None):
        self.cell = cell if cell is not None else load_cell()
        self.task = get_task(task) if isinstance(task, str) else task
        self.world = CellWorld(self.cell)
        w = self.world
        margin = self.cell.limits.joint_margin
        self.lower, self.upper = w.lower + margin, w.upper - margin
        self.planner = JointPlanner(self.cell.planner, self.lower, self.upper)
        self.clearance = self.cell.clearance
        self.arm_table = self.clearance.arm_table_for(self.task.name if self.task else None)
        self._stats = {"ik_ms": 0.0, "col_ms": 0.0, "plan_ms": 0.0, "n_ik": 0}
        self._csets: dict[tuple, ConstraintSet] = {}
        self._probes0 = self._exact0 = 0
        self._last_clear: dict[str, float] = {}
        home_problems = self._config_problems(w.home, (0, 1), "at home", contact=False)
        if home_problems:
            raise CellConfigError("cell file: the home configuration is not safe: " + "; ".join(home_problems))

    # -- public -----------------------------------------------------------------------------
    def check(self, action: Action, start: np.ndarray | None = None) -> Verdict:
        """The verdict for ``action`` starting (and ending) at ``start`` (default: home)."""
        t0 = time.perf_counter()
        self._reset_stats()
        bad = () if start is None else self._joint_state_problems(start, "start")
        if bad:  # a broken joint reading never gets a plan
            return self._verdict(False, action, bad, t0)
        q0 = self.world.home.copy() if start is None else np.asarray(start, dtype=np.float64).reshape(14)
        reasons = self._bounds(action)
        if reasons:
            return self._verdict(False, action, reasons, t0)
        all_reasons: list[CheckFailure] = []
        first_arms: tuple[str, ...] = ()
        for assignment in assign_arms(action, self.cell):
            wp = primitive_waypoints(action, self.cell, assignment)
            first_arms = first_arms or wp.arms
            try:
                plan, planned, clear = self._plan_primitive(wp, q0)
            except _Fail as f:
                all_reasons.append(f.failure)
                continue
            return self._verdict(True, action, (), t0, plan=plan, arms=wp.arms, planned=planned, clearance=clear)
        return self._verdict(False, action, tuple(all_reasons), t0, arms=first_arms)

    def plan_home(self, current: np.ndarray, tool: str | None = None) -> Verdict:
        """A plan from ``current`` (14,) back to home: a low tool is first lifted straight up,
        then a free (planned if needed) move home. Used by ``Robot.home``."""
        t0 = time.perf_counter()
        self._reset_stats()
        w = self.world
        bad = self._joint_state_problems(current, "current")
        if bad:
            return self._verdict(False, None, bad, t0)
        q = np.asarray(current, dtype=np.float64).reshape(14)
        tool_cfg = self.cell.tools[tool] if tool else self.cell.tool_for(next(iter(self.cell.primitive_tools)))
        moving = tuple(i for i in range(2) if not np.allclose(q[7 * i:7 * i + 7], w.home[7 * i:7 * i + 7], atol=1e-9))
        w.set_tool(tool_cfg, arms=moving or (0, 1))
        if not moving:
            plan = self._seal(None, [q, w.home.copy()], [("home", "free", 0, 1, ())], tool_cfg.name, 0.25,
                              tool_arms=(0, 1))
            return self._verdict(True, None, (), t0, plan=plan, arms=())
        try:
            rows = [q]
            segs = []
            targets = {}
            for i in moving:
                pos, rot = w.tcp_pose(i, q)
                if pos[2] < self.cell.table.top_z + LIFT_CLEAR:
                    up = pos.copy()
                    up[2] = self.cell.table.top_z + LIFT_CLEAR
                    targets[i] = ((pos, quat_from_matrix(rot)), (up, quat_from_matrix(rot)))
            if targets:
                lin = self._linear_rows(q, targets, "lift")
                self._certify_rows([q] + lin, moving, "lift", contact=True)
                segs.append(("lift", "linear", 0, len(lin), moving))
                rows += lin
            home_rows, kind = self._free_move(rows[-1], w.home.copy(), moving, "home")
            segs.append(("home", kind, len(rows) - 1, len(rows) - 1 + len(home_rows), moving))
            rows += home_rows
            clear = self._last_clear
            plan = self._seal(None, rows, segs, tool_cfg.name, 0.25, tool_arms=moving)
        except _Fail as f:
            return self._verdict(False, None, (f.failure,), t0)
        planned = tuple(s[0] for s in segs if s[1] == "planned")
        return self._verdict(True, None, (), t0, plan=plan, arms=tuple(self.cell.arm_names[i] for i in moving),
                             planned=planned, clearance=clear)

    def recheck(self, plan: Plan, max_motion: float = 0.01, measured: bool = False) -> RecheckReport:
        """Re-check ``plan`` densely, independently of the certification: sample every straight
        piece of the executed joint path, measure every clearance at each sample against the
        same limits (exactly wherever link AABBs come closer than a limit), and check joint
        limits and velocities. For tests and audits.

        Spacing: by default no point can move more than ``max_motion`` (m) between samples (the
        motion bound). ``measured=True`` is the cheap path: pieces are bisected until no part's
        AABB corner is seen to move more than ``max_motion`` between neighbouring samples
        (typically 2-3x fewer samples)."""
        w = self.world
        tool_cfg = self.cell.tools[plan.tool]
        moving = tuple(self.cell.arm_names.index(a) for a in plan.moving_arms()) or (0, 1)
        holders = tuple(self.cell.arm_names.index(a) for a in plan.tool_arms)
        w.set_tool(tool_cfg, board_width=plan.action.params.board_width if plan.action else None, arms=holders)
        violations: list[str] = []
        for seg in plan.segments:
            for k in _moved_arms(plan.positions[seg.start:seg.stop + 1], ()):
                if self.cell.arm_names[k] not in seg.arms:
                    violations.append(f"{seg.label}: moves the {self.cell.arm_names[k]} arm without naming it")
        mins: dict[str, float] = {}
        n = 0
        for seg in plan.segments:
            cs = self._constraints(moving, seg.kind == "linear")
            for k in range(seg.start, seg.stop):
                qa, qb = plan.positions[k], plan.positions[k + 1]
                dq = qb - qa
                if measured:
                    fracs = self._measured_fractions(cs, qa, qb, max_motion)
                else:
                    motion = max(w.motion_bound(0, dq[:7]), w.motion_bound(1, dq[7:]))
                    m = max(1, int(np.ceil(motion / max_motion)))
                    fracs = np.arange(m + 1) / m
                if k < seg.stop - 1:
                    fracs = fracs[:-1]
                m = len(fracs)
                for j, f in enumerate(fracs):
                    q = qa + dq * f
                    n += 1
                    d = cs.distances(q, cs.limit)
                    for kind in range(4):
                        sel = cs.kind == kind
                        if sel.any():
                            mins[KIND_NAMES[kind]] = min(mins.get(KIND_NAMES[kind], np.inf), float(d[sel].min()))
                    bad = np.flatnonzero(~(d >= cs.limit - 1e-6))  # NaN is a violation
                    if len(bad):
                        r = int(bad[np.argmin(d[bad])])
                        a_, b_ = cs.names(r)
                        violations.append(f"{seg.label} sample {k}+{j}/{m}: {_LABELS[cs.kind_name(r)]} {a_}–{b_} "
                                          f"{d[r] * 100:.2f} cm < {cs.limit[r] * 100:.1f} cm")
                w.clear_cache()
                cs.clear()
        excess = float(np.max(np.concatenate([self.lower - plan.positions, plan.positions - self.upper])))
        if not excess <= 1e-9:
            violations.append(f"joint limit exceeded by {excess:.4f} rad (margin included)")
        dt = np.diff(plan.times)
        vel = np.abs(np.diff(plan.positions, axis=0)) / np.maximum(dt, 1e-12)[:, None]
        vmax = w.vmax * self.cell.limits.velocity_scale
        ratio = float(np.max(vel / vmax)) if len(vel) else 0.0
        if not ratio <= 1.0 + 1e-6:
            violations.append(f"joint velocity {ratio:.2f} x the limit")
        return RecheckReport(tuple(violations), mins, n, excess, ratio)

    def close(self) -> None:
        self.world.close()

    @staticmethod
    def _measured_fractions(cs: ConstraintSet, qa: np.ndarray, qb: np.ndarray, step: float) -> np.ndarray:
        """Fractions in [0, 1] along qa → qb such that no part AABB corner moves more than
        ``step`` between neighbours (bisecting where it does)."""
        dq = qb - qa
        out = [0.0]
        stack = [(0.0, 1.0)]
        while stack:
            a, b = stack.pop()
            lo_a, hi_a = cs.boxes(qa + dq * a)
            lo_b, hi_b = cs.boxes(qa + dq * b)
            moved = max(float(np.abs(lo_b - lo_a).max()), float(np.abs(hi_b - hi_a).max()))
            if moved > step and b - a > 1e-4:
                m = (a + b) / 2
                stack.append((m, b))
                stack.append((a, m))
            else:
                out.append(b)
        return np.array(out)

    # -- stages -----------------------------------------------------------------------------
    def _reset_stats(self) -> None:
        self.world.clear_cache()
        for cs in self._csets.values():
            cs.clear()
        self._stats = {"ik_ms": 0.0, "col_ms": 0.0, "plan_ms": 0.0, "n_ik": 0}
        self._probes0 = self.world.n_probes
        self._exact0 = self.world.n_exact
        self._last_clear: dict[str, float] = {}

    def joint_state_problems(self, q, what: str = "joint reading") -> tuple[JointProblem, ...]:
        """Why ``q`` is not a configuration these arms can be in (wrong length, NaN/inf, beyond
        the URDF limits by more than ``LIMIT_TOLERANCE``); () when it is one."""
        return joint_state_problems(q, self.world.joint_names, self.world.lower, self.world.upper, what)

    def _joint_state_problems(self, q, what: str) -> tuple[CheckFailure, ...]:
        """A ``joint_state`` refusal for every problem of ``q`` (naming the joint and its value)."""
        return tuple(CheckFailure("joint_state", p.message, arm=p.arm)
                     for p in self.joint_state_problems(q, f"{what} configuration"))

    def _verdict(self, ok: bool, action, reasons, t0, plan=None, arms=(), planned=(), clearance=None) -> Verdict:
        s = self._stats
        timings = Timings(total_ms=(time.perf_counter() - t0) * 1e3, ik_ms=s["ik_ms"], collision_ms=s["col_ms"],
                          planning_ms=s["plan_ms"], n_ik=s["n_ik"], n_configs=self.world.n_probes - self._probes0,
                          n_exact=self.world.n_exact - self._exact0)
        self.world.clear_cache()
        return Verdict(ok, action, tuple(reasons), plan, tuple(arms), tuple(planned), dict(clearance or {}), timings)

    def _bounds(self, action: Action) -> tuple[CheckFailure, ...]:
        out = []
        t = self.cell.table
        hx, hy = t.size[0] / 2, t.size[1] / 2
        for i, role in enumerate(action.primitive.roles):
            p = action.points[i]
            if not (-hx <= p[0] <= hx and -hy <= p[1] <= hy):
                out.append(CheckFailure("bounds", f"point '{role}' ({p[0]:+.3f}, {p[1]:+.3f}) m is off the table "
                                        f"(x in ±{hx:.2f}, y in ±{hy:.2f})", waypoint=role))
            elif not p[2] >= t.top_z - 0.02:
                out.append(CheckFailure("bounds", f"point '{role}' z={p[2]:+.3f} m is below the table top", waypoint=role))
        if self.task is not None and not out:
            try:
                self.task.validate_action(action)
            except InvalidActionError as exc:
                out.append(CheckFailure("workspace", str(exc)))
        if self.task is not None and not out:
            out.extend(precheck(action, self.task))
        return tuple(out)

    def _plan_primitive(self, wp: WaypointPlan, q0: np.ndarray) -> tuple[Plan, tuple[str, ...], dict[str, float]]:
        w = self.world
        cell = self.cell
        moving = tuple(cell.arm_names.index(a) for a in wp.arms)
        w.set_tool(wp.tool, board_width=wp.action.params.board_width, arms=moving)
        # Every waypoint inside its arm's box.
        for k in moving:
            box = cell.arms[k].workspace
            for x in wp.waypoints:
                pos = x.poses[cell.arm_names[k]].position
                if not box.contains(pos, tol=1e-6):
                    raise _Fail(CheckFailure(
                        "workspace", f"{cell.arm_names[k]} arm: waypoint '{x.label}' at ({pos[0]:+.3f}, {pos[1]:+.3f}, "
                        f"{pos[2]:+.3f}) m is outside its workspace box {box.lo}..{box.hi}",
                        arm=cell.arm_names[k], waypoint=x.label))
                self._reach_precheck(k, pos, x.label)
        problems = self._config_problems(q0, (0, 1), "at the start", contact=True)
        if problems:
            raise _Fail(CheckFailure("bounds", "the start configuration is not safe: " + "; ".join(problems)))
        rows: list[np.ndarray] = [q0]
        segs: list[tuple] = []
        prev_poses = None
        for x in wp.waypoints:
            if x.move is Move.LINEAR:
                targets = {k: ((prev_poses[k].position, prev_poses[k].quaternion),
                               (x.poses[cell.arm_names[k]].position, x.poses[cell.arm_names[k]].quaternion))
                           for k in moving}
                new = self._linear_rows(rows[-1], targets, x.label)
            else:
                q = rows[-1].copy()
                for k in moving:
                    pose = x.poses[cell.arm_names[k]]
                    q[7 * k:7 * k + 7] = self._solve(k, pose.position, matrix_from_quat(pose.quaternion),
                                                     [rows[-1][7 * k:7 * k + 7]], x.label)
                new = [q]
            kind = x.move.value
            segs.append([x.label, kind, len(rows) - 1, len(rows) - 1 + len(new), moving,
                         {cell.arm_names[k]: x.gripper.get(cell.arm_names[k], "open") for k in moving}])
            rows += new
            prev_poses = {k: x.poses[cell.arm_names[k]] for k in moving}
        # Home at the end: for every arm away from home, the idle one too (it started elsewhere),
        # so the way home is declared and certified (table, self, arm-arm) with each arm it moves.
        rows.append(w.home.copy())
        segs.append(["home", "free", len(rows) - 2, len(rows) - 1, _moved_arms(rows[-2:], moving), {}])
        # Certify segment by segment; free segments that collide are planned around.
        out_rows: list[np.ndarray] = [rows[0]]
        out_segs: list[tuple] = []
        planned: list[str] = []
        clear: dict[str, float] = {}
        for label, kind, a, b, arms, grip in segs:
            seg_rows = rows[a:b + 1]
            if kind == "free":
                new_rows, kind = self._free_move(seg_rows[0], seg_rows[-1], arms, label, gripper=grip)
            else:
                self._certify_rows(seg_rows, arms, label, contact=(kind == "linear"))
                new_rows = seg_rows[1:]
            for key, v in self._last_clear.items():
                clear[key] = min(clear.get(key, np.inf), v)
            if kind == "planned":
                planned.append(label)
            out_segs.append((label, kind, len(out_rows) - 1, len(out_rows) - 1 + len(new_rows), arms, grip))
            out_rows += list(new_rows)
        plan = self._seal(wp.action, out_rows, out_segs, wp.tool.name, wp.action.params.speed, tool_arms=moving)
        return plan, tuple(planned), clear

    def _reach_precheck(self, k: int, pos: np.ndarray, label: str) -> None:
        a = self.world.arms[k]
        d = float(np.linalg.norm(pos - a.axis1_origin))
        if not d <= a.reach:
            raise _Fail(CheckFailure("reach", f"{a.name} arm cannot reach waypoint '{label}': {d:.2f} m from its "
                                     f"first joint, beyond its {a.reach:.2f} m reach", arm=a.name, waypoint=label))

    def _solve(self, k: int, pos: np.ndarray, rot: np.ndarray, seeds: list[np.ndarray], label: str,
               extra_seeds: bool = True) -> np.ndarray:
        w = self.world
        t0 = time.perf_counter()
        cand = list(seeds)
        if extra_seeds:
            cand += [w.arms[k].home] + [np.asarray(s) for s in _CANNED_SEEDS]
        res = w.ik(k, pos, rot, cand)
        self._stats["ik_ms"] += (time.perf_counter() - t0) * 1e3
        self._stats["n_ik"] += 1
        if not res.ok:
            check = "joint_limits" if "limit" in res.why else "ik"
            raise _Fail(CheckFailure(check, f"{w.arms[k].name} arm, waypoint '{label}' at ({pos[0]:+.3f}, "
                                     f"{pos[1]:+.3f}, {pos[2]:+.3f}) m: {res.why}", arm=w.arms[k].name,
                                     waypoint=label, distance=res.position_error,
                                     limit=self.cell.limits.ik_position_tolerance))
        return res.q

    def _linear_rows(self, q_start: np.ndarray, targets: dict, label: str) -> list[np.ndarray]:
        """Rows along straight TCP lines (all moving arms in step).

        IK is solved in sequence every ``LINE_COARSE`` metres (each seeded by the last, for
        continuity), then each piece is bisected, solving IK at the middle, until the joint-space
        straight move between rows keeps the TCP within the IK tolerance of the line at its
        middle and the piece is at most ``cartesian_step`` long. The certification afterwards
        proves the executed (joint-interpolated) path safe whatever its shape."""
        lim = self.cell.limits
        n = 1
        length = 0.0
        for (pa, qa), (pb, qb) in targets.values():
            d = float(np.linalg.norm(np.asarray(pb) - pa))
            length = max(length, d)
            n = max(n, int(np.ceil(d / LINE_COARSE)), int(np.ceil(quat_angle(qa, qb) / 0.3)))

        def pose(k: int, f: float):
            (pa, qa), (pb, qb) = targets[k]
            return np.asarray(pa) + f * (np.asarray(pb) - np.asarray(pa)), matrix_from_quat(_slerp(qa, qb, f))

        def solve(q_seed: np.ndarray, f: float, tag: str, max_jump: float) -> np.ndarray:
            q = q_seed.copy()
            for k in targets:
                pos, rot = pose(k, f)
                prev = q_seed[7 * k:7 * k + 7]
                qk = self._solve(k, pos, rot, [prev], f"{label} ({tag})", extra_seeds=False)
                jump = float(np.max(np.abs(qk - prev)))
                if not jump <= max_jump:
                    raise _Fail(CheckFailure("ik", f"{self.world.arms[k].name} arm cannot follow the straight line "
                                             f"to '{label}': the joints jump {jump:.2f} rad at {tag} "
                                             f"(near a singularity or a joint limit)", arm=self.world.arms[k].name,
                                             waypoint=label))
                q[7 * k:7 * k + 7] = qk
            return q

        def straight_enough(qa: np.ndarray, qb: np.ndarray, fm: float) -> bool:
            qm = (qa + qb) / 2
            for k in targets:
                pos, rot = pose(k, fm)
                got, grot = self.world.tcp_pose(k, qm)
                if not np.linalg.norm(got - pos) <= lim.ik_position_tolerance:
                    return False
                if not quat_angle(quat_from_matrix(grot), quat_from_matrix(rot)) <= lim.ik_orientation_tolerance:
                    return False
            return True

        # A jump of more than 0.5 rad per 3 cm of line is a branch flip (singularity, limit).
        per_metre = MAX_JUMP / lim.cartesian_step
        # Coarse solutions in sequence; a step that does not converge from the last solution is
        # halved (down to cartesian_step) before the line is declared out of reach.
        coarse = [(0.0, np.asarray(q_start, dtype=np.float64))]
        step = 1.0 / n
        min_step = min(1.0, lim.cartesian_step / max(length, 1e-9))
        while coarse[-1][0] < 1.0 - 1e-12:
            f0, q0 = coarse[-1]
            f1 = min(1.0, f0 + step)
            try:
                coarse.append((f1, solve(q0, f1, f"{100 * f1:.0f}%", max(MAX_JUMP, per_metre * length * (f1 - f0)))))
            except _Fail:
                if step <= min_step + 1e-12:
                    raise
                step = max(step / 2, min_step)
        rows: list[np.ndarray] = []
        max_frac = LINE_COARSE / max(length, 1e-9)
        for (fa, qa), (fb, qb) in zip(coarse[:-1], coarse[1:], strict=True):
            stack = [(fa, qa, fb, qb)]
            while stack:
                f0, q0, f1, q1 = stack.pop()
                fm = (f0 + f1) / 2
                if (f1 - f0) <= max_frac + 1e-12 and straight_enough(q0, q1, fm) or f1 - f0 < 1e-3:
                    jump = float(np.max(np.abs(q1 - q0)))
                    if not jump <= max(MAX_JUMP, per_metre * length * (f1 - f0)):
                        raise _Fail(CheckFailure("ik", f"the arms cannot follow the straight line to '{label}': the "
                                                 f"joints jump {jump:.2f} rad at {100 * f1:.0f}% (near a singularity "
                                                 f"or a joint limit)", waypoint=label))
                    rows.append(q1)
                    continue
                qm = solve((q0 + q1) / 2, fm, f"{100 * fm:.0f}%", max(MAX_JUMP, per_metre * length * (f1 - f0)))
                stack.append((fm, qm, f1, q1))
                stack.append((f0, q0, fm, qm))
        return rows

    def _free_move(self, qa: np.ndarray, qb: np.ndarray, arms: tuple[int, ...], label: str,
                   gripper: dict | None = None) -> tuple[list[np.ndarray], str]:
        """A certified free move: straight in joint space if that is safe, else OMPL."""
        try:
            self._certify_rows([qa, qb], arms, label, contact=False)
            return [qb], "free"
        except _Fail as first:
            if first.failure.check not in _CLEARANCE_CHECKS:
                raise
            # An end that is itself unsafe cannot be planned around.
            for q, where in ((qa, "the start"), (qb, "the end")):
                problems = self._config_problems(q, arms, f"at {where} of '{label}'", contact=False)
                if problems:
                    raise _Fail(CheckFailure(first.failure.check, "; ".join(problems), waypoint=label,
                                             arm=first.failure.arm, link=first.failure.link,
                                             distance=first.failure.distance, limit=first.failure.limit)) from None
            cols = np.concatenate([np.arange(7 * k, 7 * k + 7) for k in arms])
            # The planner keeps a margin over the limits, but never more than the ends have
            # (OMPL cannot start or finish in a state its own validity checker rejects).
            base = self._constraints(arms, False)
            slack = min(float(np.min(base.distances(q, base.limit + 0.05) - base.limit)) for q in (qa, qb))
            margin = self.cell.planner.validity_margin
            last = first.failure
            for attempt in range(self.cell.planner.attempts):
                m = round(max(0.0, min(margin * (2 ** attempt), 0.8 * slack)), 4)
                cs = self._constraints(arms, False, m)

                def valid(q, cs=cs) -> bool:
                    t = time.perf_counter()
                    ok = bool(np.all(cs.distances(q, cs.limit) >= cs.limit))
                    self._stats["col_ms"] += (time.perf_counter() - t) * 1e3
                    return ok

                path = self.planner.plan(qa, qb, cols, valid)
                self._stats["plan_ms"] += self.planner.last_ms
                if path is None:
                    last = CheckFailure("planning", f"'{label}': the straight move fails ({first.failure.message}) and "
                                        f"RRTConnect found no path ({self.planner.stop_reason})",
                                        waypoint=label)
                    break  # a wider margin would only make it harder
                try:
                    self._certify_rows(list(path), arms, label, contact=False)
                except _Fail as again:
                    last = CheckFailure("planning", f"'{label}': the planned path did not certify "
                                        f"({again.failure.message})", waypoint=label)
                    continue
                return list(path[1:]), "planned"
            raise _Fail(last) from None

    # -- certification -----------------------------------------------------------------------
    def _constraints(self, arms: tuple[int, ...], contact: bool, margin: float = 0.0) -> ConstraintSet:
        """The row set for moving ``arms`` (cached until the mounted tools change)."""
        key = (tuple(arms), contact, margin, tuple(a.tool_key for a in self.world.arms))
        cs = self._csets.get(key)
        if cs is None:
            c = self.clearance
            cs = ConstraintSet(self.world, tuple(arms), CLimits(
                arm_table=self.arm_table + margin,
                tool_table=(c.tool_table_contact if contact else c.tool_table_free) + margin,
                self_collision=c.self_collision + margin, arm_arm=c.arm_arm + margin))
            if len(self._csets) > 32:
                self._csets.clear()
            self._csets[key] = cs
        return cs

    def _config_problems(self, q: np.ndarray, arms: tuple[int, ...], where: str, contact: bool) -> list[str]:
        cs = self._constraints(arms, contact)
        d = cs.distances(np.asarray(q, dtype=np.float64), cs.limit)
        bad = np.flatnonzero(~(d >= cs.limit))  # NaN is a violation
        out, seen = [], set()
        for r in bad[np.argsort(d[bad])]:
            kind = cs.kind_name(r)
            if kind in seen:
                continue
            seen.add(kind)
            out.append(self._describe(kind, cs.names(r), float(d[r]), float(cs.limit[r]), where))
        return out

    @staticmethod
    def _describe(kind: str, names: tuple[str, str], dist: float, limit: float, where: str) -> str:
        a, b = names
        rel = f"{abs(dist) * 100:.1f} cm into" if dist < 0 else f"{dist * 100:.1f} cm from"
        return f"{_LABELS[kind]}: {a} is {rel} {b} {where} (needs >= {limit * 100:.1f} cm)"

    def _certify_rows(self, rows: list[np.ndarray], arms: tuple[int, ...], label: str, contact: bool) -> None:
        """Certify every straight piece between consecutive rows; raise _Fail on the first
        sample found below a limit. Records the smallest distance seen per category."""
        t0 = time.perf_counter()
        cs = self._constraints(arms, contact)
        lim = cs.limit
        low_seen = np.full(len(cs), np.inf)
        n = len(rows) - 1
        try:
            for i in range(n):
                all_rows = np.arange(len(cs))
                stack = [(np.asarray(rows[i], dtype=np.float64), np.asarray(rows[i + 1], dtype=np.float64),
                          i / max(n, 1), (i + 1) / max(n, 1), all_rows)]
                while stack:
                    qa, qb, ta, tb, idx = stack.pop()
                    bound = cs.bounds(qa, qb, idx)
                    need = lim[idx] + bound
                    # Exact queries only up to a small radius: a far-reaching query on a long
                    # piece costs more than splitting it, and the halves need less anyway.
                    radius = np.minimum(need, lim[idx] + EXACT_CAP)
                    da = cs.distances(qa, radius, idx)
                    db = cs.distances(qb, radius, idx)
                    low = np.minimum(da, db)
                    np.minimum.at(low_seen, idx, low)
                    open_ = ~(low >= need)  # NaN stays open, and is refused below
                    if not open_.any():
                        continue
                    bad = ~(da >= lim[idx]) | ~(db >= lim[idx]) | (open_ & ~(bound >= 1e-5))
                    if bad.any():
                        j = int(np.flatnonzero(bad)[np.argmin(low[bad])])
                        r = int(idx[j])
                        use_a = da[j] <= db[j]
                        dist, t = (float(da[j]), ta) if use_a else (float(db[j]), tb)
                        kind = cs.kind_name(r)
                        names = cs.names(r)
                        arm = names[0].split("/")[0]
                        raise _Fail(CheckFailure(kind if kind != "self" else "self_collision",
                                                 self._describe(kind, names, dist, float(lim[r]),
                                                                f"at {100 * t:.0f}% of '{label}'"),
                                                 arm=arm, waypoint=label, link=names[0], distance=dist,
                                                 limit=float(lim[r])))
                    sub = idx[open_]
                    qm, tm = (qa + qb) / 2, (ta + tb) / 2
                    stack.append((qm, qb, tm, tb, sub))
                    stack.append((qa, qm, ta, tm, sub))
        finally:
            self._stats["col_ms"] += (time.perf_counter() - t0) * 1e3
        clear: dict[str, float] = {}
        for kind in range(4):
            m = cs.kind == kind
            if m.any() and np.isfinite(low_seen[m]).any():
                clear[KIND_NAMES[kind]] = float(low_seen[m].min())
        self._last_clear = clear

    # -- time parameterisation and sealing -------------------------------------------------------
    def _seal(self, action, rows, segs, tool: str, tcp_speed: float, tool_arms: tuple[int, ...]) -> Plan:
        """Time-parameterise (trapezoidal along each segment, at rest between segments) and seal.
        Refuses a segment that moves an arm it does not name (it was not certified for it)."""
        w = self.world
        lim = self.cell.limits
        vmax = w.vmax * lim.velocity_scale
        acc_s = lim.acceleration / float(vmax.max())
        pos = np.array(rows, dtype=np.float64)
        times = np.zeros(len(pos))
        segments = []
        t_now = 0.0
        for seg in segs:
            label, kind, a, b, arms = seg[:5]
            grip = seg[5] if len(seg) > 5 else {}
            unnamed = set(_moved_arms(pos[a:b + 1], ())) - set(arms)
            if unnamed:
                names = ", ".join(self.cell.arm_names[k] for k in sorted(unnamed))
                raise _Fail(CheckFailure("planning", f"'{label}' moves the {names} arm, which it was not certified "
                                         "for: refused", waypoint=label))
            d = np.diff(pos[a:b + 1], axis=0)
            tau = np.max(np.abs(d) / vmax, axis=1) if len(d) else np.zeros(0)
            if kind == "linear" and len(d):
                cart = np.zeros(len(d))
                for k in arms:
                    for j in range(len(d)):
                        pa, _ = w.tcp_pose(k, pos[a + j])
                        pb, _ = w.tcp_pose(k, pos[a + j + 1])
                        cart[j] = max(cart[j], float(np.linalg.norm(pb - pa)))
                tau = np.maximum(tau, cart / max(tcp_speed, 1e-6))
            s = np.concatenate([[0.0], np.cumsum(tau)])
            total = float(s[-1])
            for j in range(1, len(s)):
                times[a + j] = t_now + _trapezoid_time(float(s[j]), total, acc_s)
            t_now = times[b] if b > a else t_now
            segments.append(PlanSegment(label, kind, a, b, tuple(self.cell.arm_names[k] for k in arms), dict(grip)))
        # Strictly increasing times (a zero-length piece still takes a tick).
        for j in range(1, len(times)):
            if times[j] <= times[j - 1]:
                times[j] = times[j - 1] + 1e-3
        return _issue(action=action, arms=self.cell.arm_names, joint_names=w.joint_names, positions=pos,
                      times=times, segments=tuple(segments), tool=tool,
                      tool_arms=tuple(self.cell.arm_names[k] for k in tool_arms))


def _moved_arms(rows, declared: tuple[int, ...]) -> tuple[int, ...]:
    """``declared`` plus every arm (index) whose joints change anywhere in ``rows`` (T, 14)."""
    r = np.asarray(rows, dtype=np.float64)
    return tuple(k for k in range(r.shape[1] // 7)
                 if k in declared or not np.all(r[:, 7 * k:7 * k + 7] == r[0, 7 * k:7 * k + 7]))


def _trapezoid_time(s: float, total: float, acc: float) -> float:
    """Time to cover arc ``s`` of ``total`` with unit top speed and acceleration ``acc``,
    starting and ending at rest (triangular when too short to reach top speed)."""
    if total <= 0:
        return 0.0
    if total >= 1.0 / acc:  # reaches top speed 1
        ta = 1.0 / acc
        sa = 0.5 * acc * ta * ta
        if s <= sa:
            return float(np.sqrt(2 * s / acc))
        if s <= total - sa:
            return ta + (s - sa)
        T = 2 * ta + (total - 2 * sa)
        return T - float(np.sqrt(max(2 * (total - s) / acc, 0.0)))
    vpk = np.sqrt(acc * total)
    th = vpk / acc
    if s <= total / 2:
        return float(np.sqrt(2 * s / acc))
    return 2 * th - float(np.sqrt(max(2 * (total - s) / acc, 0.0)))


class LabelFeasibility:
    """A predicate for labels: True when ``precheck`` finds nothing and the full safety check of ``cell``
    (the default cell file when None; built on first use) accepts the action from home. Labels must be
    executable; the pre-check alone is deliberately permissive (it only refuses what never passes).

    It pickles without its PyBullet world, so the stage-1 lookahead pool's workers can run it: each
    process builds its own checker once (``cache_key`` says which checkers are interchangeable)."""

    def __init__(self, task: TaskSpec, cell=None):
        self.task = task
        self.cell = cell
        self._checker: SafetyChecker | None = None

    def __call__(self, action) -> bool:
        if precheck(action, self.task):
            return False
        if self._checker is None:
            self._checker = SafetyChecker(self.cell or load_cell(), self.task)
        return bool(self._checker.check(action).ok)

    def cache_key(self) -> tuple:
        return ("label-feasibility", self.task.name, repr(self.cell))

    def __getstate__(self) -> dict:
        return {"task": self.task, "cell": self.cell, "_checker": None}


def feasible(task: TaskSpec, cell=None) -> LabelFeasibility:
    """The labels' feasibility predicate for ``task`` in ``cell`` (see ``LabelFeasibility``)."""
    return LabelFeasibility(task, cell)
