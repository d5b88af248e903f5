"""The cell as PyBullet sees it (DIRECT mode): table, two arms, the sweeping board.

This module answers three questions about a joint configuration, fast enough to ask them
thousands of times per action: where is the tool (FK), which joints reach a tool pose (IK,
iterated until the residual is below tolerance), and how far apart are things (distances).

Distances come in two grades: part AABBs (``aabbs``, cached per configuration) give free
lower bounds, and ``exact`` asks PyBullet's ``getClosestPoints`` for one pair up to a radius.
``hardware.safety.constraints`` combines them so that only the few pairs whose AABBs are
close get exact queries: that is what makes certifying a whole trajectory affordable on
two CPU cores. ``_init_lipschitz`` gives the motion bounds the certification needs.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass

import numpy as np
import pybullet_data

from hardware.cell import ArmConfig, CellConfig, ToolConfig
from hardware.errors import CellConfigError
from hardware.safety._pybullet import pb
from hardware.transforms import matrix_from_quat, quat_angle, quat_from_matrix

BOARD = -100  # pseudo link index of the board, a separate body that follows the hand


@dataclass(frozen=True)
class Part:
    """A piece of collision geometry: (body, link) plus a readable name."""

    body: int
    link: int
    name: str


@dataclass(frozen=True)
class IKResult:
    """An IK answer: joints (7,) rad; residuals in metres and radians; ``ok`` when within
    tolerance and joint limits (with margin); ``why`` says what failed."""

    q: np.ndarray
    position_error: float
    orientation_error: float
    ok: bool
    why: str = ""


def resolve_urdf(urdf: str) -> str:
    """An absolute URDF path: as given if it exists, else under pybullet_data."""
    if os.path.isabs(urdf) and os.path.exists(urdf):
        return urdf
    path = os.path.join(pybullet_data.getDataPath(), urdf)
    if not os.path.exists(path):
        raise CellConfigError(f"cell file: URDF {urdf!r} not found (looked in pybullet_data: {path})")
    return path


def box_gap(lo_a: np.ndarray, hi_a: np.ndarray, lo_b: np.ndarray, hi_b: np.ndarray) -> np.ndarray:
    """Euclidean distance between axis-aligned boxes (0 when they overlap); broadcasts."""
    gap = np.maximum(0.0, np.maximum(lo_b - hi_a, lo_a - hi_b))
    return np.sqrt(np.sum(gap * gap, axis=-1))


_MODEL_FIELDS = ("R", "drive", "arm_mask", "tool_mask", "lipschitz", "axis1_origin", "reach",
                 "pair_a", "pair_b", "self_pairs")


class ArmModel:
    """One arm loaded in the world: joint indices, limits, collision parts and the constants
    that bound how far any point of it can move for a joint step (``lipschitz``)."""

    def __init__(self, world: CellWorld, index: int, cfg: ArmConfig):
        c = world.cid
        self.index = index
        self.cfg = cfg
        self.name = cfg.name
        self.body = pb.loadURDF(resolve_urdf(cfg.urdf), cfg.base_xyz, cfg.base_quaternion,
                                useFixedBase=True, physicsClientId=c)
        n = pb.getNumJoints(self.body, physicsClientId=c)
        info = [pb.getJointInfo(self.body, j, physicsClientId=c) for j in range(n)]
        by_joint = {i[1].decode(): i for i in info}
        by_link = {i[12].decode(): i[0] for i in info}
        missing = [j for j in cfg.joints + cfg.fingers if j not in by_joint]
        if missing:
            raise CellConfigError(f"cell file: arm '{cfg.name}': joints {missing} not in {cfg.urdf}")
        if cfg.ee_link not in by_link:
            raise CellConfigError(f"cell file: arm '{cfg.name}': ee_link {cfg.ee_link!r} not in {cfg.urdf}")
        if len(cfg.joints) != 7:
            raise CellConfigError(f"cell file: arm '{cfg.name}' needs 7 arm joints, got {len(cfg.joints)}")
        self.joints = [by_joint[j][0] for j in cfg.joints]
        self.fingers = [by_joint[f][0] for f in cfg.fingers]
        self.ee = by_link[cfg.ee_link]
        self.movable = [i[0] for i in info if i[2] != pb.JOINT_FIXED]
        self.ik_columns = [self.movable.index(j) for j in self.joints]
        self.lower = np.array([by_joint[j][8] for j in cfg.joints])
        self.upper = np.array([by_joint[j][9] for j in cfg.joints])
        self.vmax = np.array([by_joint[j][11] for j in cfg.joints])
        self.joint_names = tuple(cfg.joints)
        self.home = np.array(cfg.home, dtype=np.float64)
        self.link_names = {-1: "base"} | {i[0]: i[12].decode() for i in info}
        parent = {i[0]: i[16] for i in info}
        has_geom = {lk: bool(pb.getCollisionShapeData(self.body, lk, physicsClientId=c)) for lk in range(-1, n)}
        # Which links belong to the tool: the end-effector link and everything below it.
        def under_ee(lk: int) -> bool:
            while lk != -1:
                if lk == self.ee:
                    return True
                lk = parent[lk]
            return False

        self.arm_parts = [Part(self.body, lk, f"{cfg.name}/{self.link_names[lk]}")
                          for lk in range(-1, n) if has_geom[lk] and not under_ee(lk)]
        self.gripper_parts = [Part(self.body, lk, f"{cfg.name}/{self.link_names[lk]}")
                              for lk in range(n) if has_geom[lk] and under_ee(lk)]
        # Geometry-tree parents (skipping links without geometry), for adjacency.
        self._geom_parent: dict[int, int] = {}
        for lk in range(n):
            if not has_geom[lk]:
                continue
            p = parent[lk]
            while p != -1 and not has_geom[p]:
                p = parent[p]
            self._geom_parent[lk] = p
        self._geom_parent[BOARD] = self.ee
        self.board: int | None = None  # board body while the board tool is mounted
        self.board_size = (0.0, 0.0, 0.0)
        self.tool: ToolConfig | None = None
        self.finger_opening = 0.04
        self.tool_key: tuple | None = None
        self.self_pairs: list[tuple[Part, Part]] = []
        self.pair_a = np.zeros(0, dtype=np.int64)
        self.pair_b = np.zeros(0, dtype=np.int64)
        self.R = np.zeros((0, 7))
        self.drive = np.zeros(0, dtype=np.int64)
        self.arm_mask = np.zeros(0, dtype=bool)
        self.tool_mask = np.zeros(0, dtype=bool)
        self.lipschitz = np.zeros(7)
        self.axis1_origin = np.zeros(3)
        self.reach = 0.0

    # -- geometry helpers -----------------------------------------------------------------
    def chain_distance(self, a: int, b: int) -> int:
        def ancestors(x: int) -> list[int]:
            out = [x]
            while x != -1:
                x = self._geom_parent.get(x, -1)
                out.append(x)
            return out

        aa, bb = ancestors(a), ancestors(b)
        common = next(x for x in aa if x in bb)
        return aa.index(common) + bb.index(common)

    @property
    def tool_parts(self) -> list[Part]:
        parts = list(self.gripper_parts)
        if self.board is not None:
            parts.append(Part(self.board, -1, f"{self.name}/board"))
        return parts

    @property
    def parts(self) -> list[Part]:
        return self.arm_parts + self.tool_parts

    def link_of(self, part: Part) -> int:
        return BOARD if part.body != self.body else part.link


class CellWorld:
    """A PyBullet DIRECT client holding the cell. Configurations are (14,) arrays: the left
    arm's seven joints, then the right arm's (the order of ``cell.arms``)."""

    def __init__(self, cell: CellConfig):
        self.cell = cell
        self.cid = pb.connect(pb.DIRECT)
        c = self.cid
        t = cell.table
        half = [t.size[0] / 2, t.size[1] / 2, t.thickness / 2]
        shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        self.table = pb.createMultiBody(0, shape, basePosition=[0, 0, t.top_z - t.thickness / 2], physicsClientId=c)
        self.table_lo = np.array([-half[0], -half[1], t.top_z - t.thickness])
        self.table_hi = np.array([half[0], half[1], t.top_z])
        self.arms = [ArmModel(self, i, a) for i, a in enumerate(cell.arms)]
        self._boards: dict[tuple[float, float, float], list[int]] = {}
        self._tool_models: dict[tuple, dict] = {}
        self.table_part = Part(self.table, -1, "table")
        self._q = np.full(14, np.nan)
        self._q_key = b""
        self._cache: dict[tuple, tuple[float, float]] = {}
        self._aabb_cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self.home = np.concatenate([a.home for a in self.arms])
        self.lower = np.concatenate([a.lower for a in self.arms])
        self.upper = np.concatenate([a.upper for a in self.arms])
        self.vmax = np.concatenate([a.vmax for a in self.arms])
        self.joint_names = tuple(f"{a.name}/{j}" for a in self.arms for j in a.joint_names)
        self.n_probes = 0
        self.n_exact = 0
        self.set_tool(cell.tools[cell.primitive_tools[next(iter(cell.primitive_tools))]])
        self.set(self.home)

    def close(self) -> None:
        if self.cid >= 0:
            with contextlib.suppress(pb.error):
                pb.disconnect(self.cid)
            self.cid = -1

    def __del__(self) -> None:  # a DIRECT client is a small C++ world; free it with the checker
        with contextlib.suppress(Exception):
            self.close()

    # -- configuration --------------------------------------------------------------------
    def set(self, q: np.ndarray) -> None:
        """Put both arms at ``q`` (14,) and the board (if mounted) in the hand."""
        q = np.asarray(q, dtype=np.float64)
        key = q.tobytes()
        if key == self._q_key:
            return
        for k, a in enumerate(self.arms):
            qa = q[7 * k:7 * k + 7]
            if qa.tobytes() != self._q[7 * k:7 * k + 7].tobytes():
                pb.resetJointStatesMultiDof(a.body, a.joints, qa.reshape(7, 1).tolist(), physicsClientId=self.cid)
                if a.board is not None:
                    self._place_board(a)
        self._q = q.copy()
        self._q_key = key
        self.n_probes += 1

    def set_tool(self, tool: ToolConfig, board_width: float | None = None, arms: tuple[int, ...] = (0, 1)) -> None:
        """Mount ``tool`` on the given arms (the others keep an open gripper). A board's width is
        the task's ``board_width`` when given."""
        for a in self.arms:
            mounted = a.index in arms
            a.tool = tool if mounted else None
            use_board = mounted and tool.kind == "board"
            opening = (tool.size[1] / 2 if use_board else 0.04)
            if use_board:
                size = (float(board_width or tool.size[0]), float(tool.size[1]), float(tool.size[2]))
                bodies = self._boards.get(size)
                if bodies is None:
                    he = [size[0] / 2, size[1] / 2, size[2] / 2]
                    shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=he, physicsClientId=self.cid)
                    bodies = [pb.createMultiBody(0, shape, basePosition=[0, 0, -10 - 2 * i], physicsClientId=self.cid)
                              for i in range(len(self.arms))]
                    self._boards[size] = bodies
                if a.board is not None and a.board != bodies[a.index]:
                    self._park(a.board)
                a.board = bodies[a.index]
                a.board_size = size
                self._place_board(a)
            elif a.board is not None:
                self._park(a.board)
                a.board = None
            key = (tool.name if mounted else None, a.board, opening)
            if key == a.tool_key:
                continue
            a.tool_key = key
            a.finger_opening = opening
            for f in a.fingers:
                pb.resetJointState(a.body, f, opening, physicsClientId=self.cid)
            self.clear_cache()
            cached = self._tool_models.get((a.index, key))
            if cached is None:
                self._init_lipschitz(a)
                self._init_self_pairs(a)
                self._tool_models[(a.index, key)] = {n: getattr(a, n) for n in _MODEL_FIELDS}
            else:
                for n, v in cached.items():
                    setattr(a, n, v)
        self.clear_cache()

    def _park(self, body: int) -> None:
        pb.resetBasePositionAndOrientation(body, [0, 0, -10], [0, 0, 0, 1], physicsClientId=self.cid)

    def _place_board(self, a: ArmModel) -> None:
        pos, rot = self.hand_pose(a)
        tool = a.tool
        assert tool is not None
        centre = pos + rot[:, 2] * (tool.tcp_offset - a.board_size[2] / 2)
        pb.resetBasePositionAndOrientation(a.board, centre, quat_from_matrix(rot), physicsClientId=self.cid)

    def hand_pose(self, a: ArmModel) -> tuple[np.ndarray, np.ndarray]:
        st = pb.getLinkState(a.body, a.ee, computeForwardKinematics=True, physicsClientId=self.cid)
        return np.array(st[4]), matrix_from_quat(st[5])

    def tcp_pose(self, arm: int, q: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (3,) and rotation (3, 3) of an arm, at ``q`` or the current configuration."""
        if q is not None:
            self.set(q)
        a = self.arms[arm]
        pos, rot = self.hand_pose(a)
        off = a.tool.tcp_offset if a.tool is not None else self.cell.tools[self.cell.primitive_tools[
            next(iter(self.cell.primitive_tools))]].tcp_offset
        return pos + rot[:, 2] * off, rot

    # -- bounds on motion -----------------------------------------------------------------
    def _init_lipschitz(self, a: ArmModel) -> None:
        """Per part k and arm joint i, R[k, i] >= the distance from joint i's axis to any point
        of part k (0 when joint i does not move it): frame-origin offsets along the chain
        (triangle inequality) plus the part's radius about its own frame (AABB corners).

        Along a straight joint move with |dq| = v, a point of part k then moves at most
        L_k = sum_i R[k, i] v_i, and its path bends away from the straight line between its
        end positions by at most Q_k / 8, Q_k = sum_ij R[k, max(i, j)] v_i v_j (each second
        derivative of a revolute chain is bounded by the distance to the later axis)."""
        c = self.cid
        saved = self._q.copy()
        pb.resetJointStatesMultiDof(a.body, a.joints, [[v] for v in a.home], physicsClientId=c)
        if a.board is not None:
            self._place_board(a)
        n = pb.getNumJoints(a.body, physicsClientId=c)
        origin = {lk: np.array(pb.getLinkState(a.body, lk, computeForwardKinematics=True, physicsClientId=c)[4])
                  for lk in range(n)}
        origin[-1] = np.array(pb.getBasePositionAndOrientation(a.body, physicsClientId=c)[0])
        parent = {lk: pb.getJointInfo(a.body, lk, physicsClientId=c)[16] for lk in range(n)}

        def chain(from_link: int, to_link: int) -> float | None:
            total, x = 0.0, to_link
            while x != from_link:
                if x == -1:
                    return None
                total += float(np.linalg.norm(origin[x] - origin[parent[x]]))
                x = parent[x]
            return total

        parts = a.parts
        R = np.zeros((len(parts), 7))
        drive = np.full(len(parts), -1, dtype=np.int64)
        for k, part in enumerate(parts):
            lk = a.link_of(part)
            ref_link = a.ee if lk == BOARD else lk
            lo, hi = (np.array(v) for v in pb.getAABB(part.body, part.link, physicsClientId=c))
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            rho = float(np.linalg.norm(corners - origin[ref_link], axis=1).max())
            for i, j in enumerate(a.joints):
                d = chain(j, ref_link) if ref_link != -1 else None
                if d is not None:
                    R[k, i] = (d + rho) * 1.02 + 1e-3
                    drive[k] = i
        a.R = R
        a.drive = drive
        a.arm_mask = np.array([p.link != -1 and p.body == a.body and p in a.arm_parts for p in parts])
        a.tool_mask = np.array([p in a.tool_parts for p in parts])
        a.lipschitz = R.max(axis=0)
        a.axis1_origin = origin[a.joints[0]]
        # No TCP is farther from the first joint's origin than this (a rigorous reach bound).
        a.reach = float(a.lipschitz[0])
        if np.all(np.isfinite(saved)):
            pb.resetJointStatesMultiDof(a.body, a.joints, [[v] for v in saved[7 * a.index:7 * a.index + 7]],
                                        physicsClientId=c)
            if a.board is not None:
                self._place_board(a)

    def motion_bound(self, arm: int, dq: np.ndarray) -> float:
        """Metres any point of ``arm`` can move along the straight joint step ``dq`` (7,)."""
        return float(self.arms[arm].lipschitz @ np.abs(dq))

    def _init_self_pairs(self, a: ArmModel) -> None:
        """Pairs of one arm's parts to keep apart: not adjacent or next-but-one in the chain,
        and not already within the self clearance at home (structural contact)."""
        saved = self._q.copy()
        self.clear_cache()
        self.set(self.home)
        parts = a.parts
        first, second = [], []
        for i in range(len(parts)):
            for k in range(i + 1, len(parts)):
                if a.chain_distance(a.link_of(parts[i]), a.link_of(parts[k])) <= 2:
                    continue
                if self._exact_now(parts[i], parts[k], 0.05) < self.cell.clearance.self_collision + 0.01:
                    continue
                x, y = (i, k) if a.drive[i] <= a.drive[k] else (k, i)
                first.append(x)
                second.append(y)
        a.pair_a = np.array(first, dtype=np.int64)
        a.pair_b = np.array(second, dtype=np.int64)
        a.self_pairs = [(parts[x], parts[y]) for x, y in zip(first, second, strict=True)]
        self.clear_cache()
        if np.all(np.isfinite(saved)):
            self.set(saved)

    # -- distances --------------------------------------------------------------------------
    def clear_cache(self) -> None:
        """Forget cached AABBs and exact distances (the tools changed, or a check ended)."""
        self._cache.clear()
        self._aabb_cache.clear()

    def aabbs(self, arm: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Part AABBs (n, 3) lo and hi of ``arm`` at ``q`` (14,), cached by that arm's joints."""
        key = (arm, q[7 * arm:7 * arm + 7].tobytes())
        box = self._aabb_cache.get(key)
        if box is None:
            if len(self._aabb_cache) > 8192:
                self._aabb_cache.clear()
            self.set(q)
            parts = self.arms[arm].parts
            lo = np.empty((len(parts), 3))
            hi = np.empty((len(parts), 3))
            for i, p in enumerate(parts):
                lo[i], hi[i] = pb.getAABB(p.body, p.link, physicsClientId=self.cid)
            box = (lo, hi)
            self._aabb_cache[key] = box
        return box

    def _exact_now(self, a: Part, b: Part, radius: float) -> float:
        self.n_exact += 1
        pts = pb.getClosestPoints(a.body, b.body, radius, linkIndexA=a.link, linkIndexB=b.link, physicsClientId=self.cid)
        return float(min((pt[8] for pt in pts), default=radius))

    def exact(self, q: np.ndarray, a: Part, b: Part, radius: float) -> float:
        """Exact distance (m, negative = penetration) between two parts at ``q``, or ``radius``
        when they are at least that far apart. Cached per configuration."""
        key = (q.tobytes(), a.body, a.link, b.body, b.link)
        hit = self._cache.get(key)
        if hit is not None and (hit[0] < hit[1] or hit[1] >= radius):
            return hit[0]
        if len(self._cache) > 65536:
            self._cache.clear()
        self.set(q)
        d = self._exact_now(a, b, radius)
        self._cache[key] = (d, float(radius))
        return d

    # -- inverse kinematics -----------------------------------------------------------------
    def ik(self, arm: int, position: np.ndarray, rotation: np.ndarray, seeds: list[np.ndarray],
           rounds: int = 8) -> IKResult:
        """Joints that put ``arm``'s TCP at the pose, trying each seed in turn.

        PyBullet's solver is re-run from its own answer until the TCP residual is below the
        cell's tolerance (one call can be centimetres off); each answer is wrapped by 2 pi and
        kept within the joint limits less the cell's margin where a 2 pi turn allows. Seeds
        are tried as given, then through PyBullet's null-space solver (which respects limits
        but is inaccurate) as a start. The answer is ``ok`` within tolerance and limits;
        otherwise the best attempt is returned with the reason.
        """
        a = self.arms[arm]
        lim = self.cell.limits
        assert a.tool is not None, "mount a tool before IK"
        hand_pos = np.asarray(position, dtype=np.float64) - rotation[:, 2] * a.tool.tcp_offset
        quat = quat_from_matrix(rotation)
        best: IKResult | None = None
        lo_m, hi_m = a.lower + lim.joint_margin, a.upper - lim.joint_margin
        q_other = self._q.copy()
        two_pi = 2 * np.pi
        n_mov = len(a.movable)
        ll, ul, jr, rest = [0.0] * n_mov, [0.0] * n_mov, [0.0] * n_mov, [0.0] * n_mov
        for col, lo_j, hi_j in zip(a.ik_columns, lo_m, hi_m, strict=True):
            ll[col], ul[col], jr[col] = float(lo_j), float(hi_j), float(hi_j - lo_j)
        for f in a.fingers:
            col = a.movable.index(f)
            ll[col], ul[col], jr[col], rest[col] = 0.0, 0.04, 0.04, a.finger_opening
        attempts = [(s_, False) for s_ in seeds] + [(s_, True) for s_ in seeds[:2]]
        for seed, null_space in attempts:
            q = np.clip(np.asarray(seed, dtype=np.float64), lo_m, hi_m)
            pos_err = ang_err = np.inf
            clamped: int | None = None
            if null_space:
                # PyBullet's null-space solver keeps to the limits but stops centimetres off:
                # use its answer only as the start for the accurate rounds below.
                for col, v in zip(a.ik_columns, q, strict=True):
                    rest[col] = float(v)
                pb.resetJointStatesMultiDof(a.body, a.joints, [[v] for v in q], physicsClientId=self.cid)
                sol = pb.calculateInverseKinematics(a.body, a.ee, hand_pos.tolist(), quat.tolist(),
                                                    lowerLimits=ll, upperLimits=ul, jointRanges=jr, restPoses=rest,
                                                    maxNumIterations=100, residualThreshold=1e-6,
                                                    physicsClientId=self.cid)
                q = np.clip(np.array([sol[col] for col in a.ik_columns]), lo_m, hi_m)
            prev_err = np.inf
            for r_ in range(rounds):
                pb.resetJointStatesMultiDof(a.body, a.joints, [[v] for v in q], physicsClientId=self.cid)
                sol = pb.calculateInverseKinematics(a.body, a.ee, hand_pos.tolist(), quat.tolist(),
                                                    maxNumIterations=60, residualThreshold=1e-6,
                                                    physicsClientId=self.cid)
                q = np.array([sol[col] for col in a.ik_columns])
                q = np.where(q > hi_m, q - two_pi * np.ceil((q - hi_m) / two_pi), q)
                q = np.where(q < lo_m, q + two_pi * np.ceil((lo_m - q) / two_pi), q)
                over = np.maximum(lo_m - q, q - hi_m)
                clamped = None if over.max() <= 0 else int(np.argmax(np.where(np.isnan(over), np.inf, over)))
                pb.resetJointStatesMultiDof(a.body, a.joints, [[v] for v in q], physicsClientId=self.cid)
                st = pb.getLinkState(a.body, a.ee, computeForwardKinematics=True, physicsClientId=self.cid)
                pos_err = float(np.linalg.norm(np.array(st[4]) - hand_pos))
                ang_err = quat_angle(st[5], quat)
                if pos_err < lim.ik_position_tolerance / 4 and ang_err < lim.ik_orientation_tolerance / 4:
                    break
                if clamped is not None:
                    break  # left the limits: a null-space start may do better
                if r_ >= 2 and pos_err > 0.05 and pos_err > 0.9 * prev_err:
                    break  # not converging (any more) from this seed
                prev_err = pos_err
            self._q[7 * arm:7 * arm + 7] = q
            self._q_key = b""
            within = pos_err <= lim.ik_position_tolerance and ang_err <= lim.ik_orientation_tolerance
            in_lim = clamped is None
            why = ""
            if not within:
                why = (f"best IK residual {pos_err * 1e3:.1f} mm / {np.degrees(ang_err):.1f} deg "
                       f"(tolerance {lim.ik_position_tolerance * 1e3:.1f} mm / "
                       f"{np.degrees(lim.ik_orientation_tolerance):.1f} deg)")
            elif not in_lim:
                j = int(clamped)
                why = (f"IK solution puts {a.joint_names[j]} at {q[j]:+.3f} rad, outside "
                       f"[{a.lower[j]:+.3f}, {a.upper[j]:+.3f}] less the {lim.joint_margin:.2f} rad margin")
            res = IKResult(q, pos_err, ang_err, within and in_lim, why)
            if res.ok:
                if a.board is not None:
                    self._place_board(a)
                return res
            if best is None or (within and not (best.position_error <= lim.ik_position_tolerance)) or \
                    pos_err < best.position_error:
                best = res
        self.set(q_other if np.all(np.isfinite(q_other)) else self.home)
        assert best is not None
        return best

