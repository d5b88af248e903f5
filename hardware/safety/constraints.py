"""Every clearance the checker keeps, as one vectorised list of constraint rows.

A row is a pair of collision parts that must stay at least ``limit`` apart: an arm link or
the tool against the table, two parts of one arm (self-collision), or a part of each arm.
Evaluating all rows of a configuration is a few numpy operations on link AABBs (a free
lower bound) plus exact PyBullet queries for the few pairs whose AABBs are close, which
keeps certifying a trajectory at tens of microseconds per configuration and row set.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hardware.safety.world import CellWorld, box_gap

KIND_NAMES = ("arm_table", "tool_table", "self", "arm_arm")
ARM_TABLE, TOOL_TABLE, SELF, ARM_ARM = range(4)


@dataclass(frozen=True)
class Limits:
    """The clearances (m) a row set enforces."""

    arm_table: float
    tool_table: float
    self_collision: float
    arm_arm: float


class ConstraintSet:
    """Rows for a motion of ``moving`` arms (indices) under ``limits``, for the world's
    currently mounted tools. Parts of arms that do not move only take part in arm-arm rows."""

    def __init__(self, world: CellWorld, moving: tuple[int, ...], limits: Limits):
        self.world = w = world
        self.moving = tuple(moving)
        parts, offsets = [], []
        for a in w.arms:
            offsets.append(len(parts))
            parts += a.parts
        self.parts = parts + [w.table_part]
        self.table_index = len(parts)
        self.offsets = offsets
        n_total = len(parts)
        A, B, kind, limit = [], [], [], []
        for k in self.moving:
            a, off = w.arms[k], offsets[k]
            for i in np.flatnonzero(a.arm_mask):
                A.append(off + i), B.append(self.table_index), kind.append(ARM_TABLE), limit.append(limits.arm_table)
            for i in np.flatnonzero(a.tool_mask):
                A.append(off + i), B.append(self.table_index), kind.append(TOOL_TABLE), limit.append(limits.tool_table)
        self_rows = []
        for k in self.moving:
            a, off = w.arms[k], offsets[k]
            for p in range(len(a.pair_a)):
                self_rows.append(len(A))
                A.append(off + a.pair_a[p]), B.append(off + a.pair_b[p]), kind.append(SELF)
                limit.append(limits.self_collision)
        nl = len(w.arms[0].parts)
        for i in range(nl):
            for j in range(len(w.arms[1].parts)):
                A.append(i), B.append(offsets[1] + j), kind.append(ARM_ARM), limit.append(limits.arm_arm)
        self.A = np.array(A, dtype=np.int64)
        self.B = np.array(B, dtype=np.int64)
        self.kind = np.array(kind, dtype=np.int64)
        self.limit = np.array(limit, dtype=np.float64)
        self.is_table = (self.kind == ARM_TABLE) | (self.kind == TOOL_TABLE)
        self.is_self = self.kind == SELF
        self.is_arm_arm = self.kind == ARM_ARM
        # Motion bounds: L = R14 @ v, Q = R14 @ u (see CellWorld._init_lipschitz), per part.
        R14 = np.zeros((n_total, 14))
        for k, a in enumerate(w.arms):
            R14[offsets[k]:offsets[k] + len(a.parts), 7 * k:7 * k + 7] = a.R
        self.R14 = R14
        # Self rows: only the joints between the two parts move one relative to the other.
        W = np.zeros((len(self_rows), 14))
        for r, row in enumerate(self_rows):
            k = next(k for k in self.moving if offsets[k] <= self.A[row] < offsets[k] + len(w.arms[k].parts))
            a, off = w.arms[k], offsets[k]
            ia, ib = self.A[row] - off, self.B[row] - off
            between = (np.arange(7) > a.drive[ia]) & (np.arange(7) <= a.drive[ib])
            W[r, 7 * k:7 * k + 7] = a.R[ib] * between
        self.W_self = W
        self.self_rows = np.array(self_rows, dtype=np.int64)
        self.self_pos = np.full(len(self.A), -1, dtype=np.int64)
        self.self_pos[self.self_rows] = np.arange(len(self_rows))
        self._all = np.arange(len(self.A))
        self._L = np.zeros(n_total + 1)
        self._boxes: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        self._gaps: dict[bytes, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.A)

    # -- evaluation -------------------------------------------------------------------------
    def boxes(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """AABBs (P + 1, 3) lo and hi of every part at ``q``, the table last; cached."""
        key = q.tobytes()
        hit = self._boxes.get(key)
        if hit is not None:
            return hit
        if len(self._boxes) > 4096:
            self._boxes.clear()
        w = self.world
        lo0, hi0 = w.aabbs(0, q)
        lo1, hi1 = w.aabbs(1, q)
        hit = (np.concatenate([lo0, lo1, w.table_lo[None]]), np.concatenate([hi0, hi1, w.table_hi[None]]))
        self._boxes[key] = hit
        return hit

    def clear(self) -> None:
        self._boxes.clear()
        self._gaps.clear()

    def bounds(self, qa: np.ndarray, qb: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Per row (all, or ``rows``): how much its distance can drop anywhere inside the
        straight move qa → qb.

        Table rows: the top is a plane, so a part that stays over it dips at most Q/8 below
        the straight line between its end heights (else, near an edge, L/2). Self rows: the
        relative motion of the two parts over 2. Arm-arm rows: (L_a + L_b) / 2."""
        rows = self._all if rows is None else rows
        v = np.abs(qb - qa)
        L = self._L
        L[:-1] = self.R14 @ v
        A, B, kind = self.A[rows], self.B[rows], self.kind[rows]
        out = (L[A] + L[B]) * 0.5  # arm-arm (and the default)
        t = kind <= TOOL_TABLE
        if t.any():
            v2 = v.reshape(2, 7)
            prefix = np.cumsum(v2, axis=1) - v2
            u = (v2 * (v2 + 2.0 * prefix)).ravel()
            Q = self.R14 @ u
            lo_a, hi_a = self.boxes(qa)
            lo_b, hi_b = self.boxes(qb)
            At = A[t]
            m = L[At][:, None]
            tlo, thi = self.world.table_lo[:2] + m, self.world.table_hi[:2] - m
            over = (np.all(lo_a[At, :2] >= tlo, axis=1) & np.all(hi_a[At, :2] <= thi, axis=1)
                    & np.all(lo_b[At, :2] >= tlo, axis=1) & np.all(hi_b[At, :2] <= thi, axis=1))
            out[t] = np.where(over, Q[At] / 8.0, L[At] / 2.0)
        sr = kind == SELF
        if sr.any():
            out[sr] = (self.W_self[self.self_pos[rows[sr]]] @ v) / 2.0
        return out

    def distances(self, q: np.ndarray, radius, rows: np.ndarray | None = None) -> np.ndarray:
        """Per row (all, or ``rows``): a lower bound on the distance at ``q``, exact where it is
        below ``radius`` (AABB gaps first; PyBullet only for rows whose AABBs are closer)."""
        key = q.tobytes()
        all_gaps = self._gaps.get(key)
        if all_gaps is None:
            if len(self._gaps) > 4096:
                self._gaps.clear()
            lo, hi = self.boxes(q)
            all_gaps = box_gap(lo[self.A], hi[self.A], lo[self.B], hi[self.B])
            self._gaps[key] = all_gaps
        if rows is None:
            rows = self._all
            gaps = all_gaps.copy()
        else:
            gaps = all_gaps[rows]
        if not (isinstance(radius, np.ndarray) and radius.shape == gaps.shape):
            radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), gaps.shape)
        close = np.flatnonzero(gaps <= radius)  # touching AABBs (gap 0) may hide a penetration
        if len(close):
            A, B = self.A[rows], self.B[rows]
            w = self.world
            parts = self.parts
            for r in close:
                gaps[r] = w.exact(q, parts[A[r]], parts[B[r]], float(radius[r]))
        return gaps

    def names(self, row: int) -> tuple[str, str]:
        a, b = self.parts[self.A[row]], self.parts[self.B[row]]
        return a.name, ("the table" if self.B[row] == self.table_index else b.name)

    def kind_name(self, row: int) -> str:
        return KIND_NAMES[int(self.kind[row])]
