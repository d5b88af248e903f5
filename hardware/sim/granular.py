"""A pile of nuts on the table, simulated as 2.5-D position-based granular dynamics.

Why this model: rigid spheres in PyBullet cost ~17 s per sweep, far too slow for a
console that previews candidate actions. Here each nut is a sphere of radius ``RADIUS``
with a table position (x, y) and a centre height z, and the pile is quasi-static: after
every change the particles are projected back towards rest by Jacobi passes over
neighbour pairs, with four rules:

* lateral contact: particles at about the same height that overlap push each other
  apart horizontally (this is how the board's push travels into the pile);
* support: a particle rests on the highest lower particle under it, or on the table,
  so squeezed particles climb on top of each other and piles have height;
* bracing: a raised particle whose contacts (below or beside it) leave an open side
  wider than a half turn plus a friction allowance rolls off towards that side;
* angle of repose: on a heap steeper than ``REPOSE_DEG`` surface particles slide downhill.

Particles on the table never slide by themselves, and a raised particle that has rocked
to rest keeps a small "mobility" until the board touches it, so whatever the board does
not reach stays put: the static friction of a real pile.

The sweep board is a kinematic constraint advanced in 1 cm sub-steps. The heap in front
of its face moves with it as one body (a wedge at the repose angle whose length follows
from the gathered volume), because the push travels through the packed heap faster than
nuts avalanche; whatever flows off the heap's sides past the board's ends is left behind.
After the board lifts, only the disturbed region (plus a margin) is relaxed.
"""

from __future__ import annotations

import copy
import json

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from hardware.errors import ConfigError
from hardware.primitives import Action, PrimitiveKind
from hardware.targets import in_letter_t
from hardware.tasks import TABLE, TaskSpec

RADIUS = 0.005  # m, one nut
DIAM = 2 * RADIUS
REPOSE_DEG = 35.0  # steepest heap slope that stands (nuts: 35-40 degrees)
FRICTION_DEG = 15.0  # how far past a half turn a particle's open side may be and still hold
LEVEL_EPS = 0.5 * RADIUS  # pairs closer than this in height touch side by side
CLIMB_DIST = 1.5 * RADIUS  # side-by-side pairs squeezed closer than this stack instead
SLIDE_STEP = 0.3 * RADIUS  # horizontal distance an unstable particle moves per pass
MIN_SLIDE = 0.02 * RADIUS  # a particle whose step has halved below this is at rest
MAX_FLOW = 4.0  # steep slopes slide up to this many steps a pass
SUPPORT_TOL = 0.05 * RADIUS  # contact tolerance on centre distance
LATERAL_GAIN = 0.6  # under-relaxation of the Jacobi lateral push (stability)
LATERAL_TOL = 0.02 * RADIUS  # overlap left unresolved
SUBSTEP = 2.0 * RADIUS  # board advance per sub-step (the push test is swept: no tunnelling)
SUBSTEP_ITERS = 2
FINAL_ITERS = 80
INIT_ITERS = 300

_TAN_REPOSE = float(np.tan(np.deg2rad(REPOSE_DEG)))
_MAX_GAP = np.pi + 2 * np.deg2rad(FRICTION_DEG)
_XY_LO = np.array(TABLE.lo[:2]) + RADIUS
_XY_HI = np.array(TABLE.hi[:2]) - RADIUS
_CELL = RADIUS  # heightfield cell of the repose test
_SMOOTH = 2.0  # cells: slopes are judged on the pile thickness smoothed over ~1 cm
_PARTICLE_VOLUME = 4.0 / 3.0 * np.pi * RADIUS**3 / 0.6  # m^3 of pile per nut (packing 0.6)
_THICK = _PARTICLE_VOLUME / _CELL**2  # m of pile per particle in a cell

# Nut-brown palette the per-particle colours are drawn around (RGB 0-255).
_BROWNS = np.array([[139, 90, 43], [160, 110, 60], [120, 75, 35], [181, 130, 80], [101, 67, 33]], dtype=float)


def _settle(xy, z, movable, iters, step, board=None, rng=None, active=None):
    """Project a subset of particles towards rest, in place, for at most ``iters`` passes.

    ``movable`` marks particles that may change; the others are fixed neighbours that
    still push and support. ``step`` holds each particle's slide step (its mobility,
    kept between calls). ``board`` is re-imposed after every move so nothing passes
    through it. After the first pass only particles that moved, and their neighbours,
    are revisited (the rest of a pile is at rest), so the cost follows the activity.
    ``active`` (default: all movable) says which particles the first pass visits.
    Stops once a pass changes nothing (confirmed by a pass over all of them when
    ``active`` was not given). Returns the particles still active at the end (those
    that moved in the last pass and their neighbours).
    """
    n = len(xy)
    if n == 0:
        return np.zeros(0, bool)
    last_dir = np.zeros((n, 2))
    verify = active is None  # a full settle ends with a pass over everything
    active = movable.copy() if active is None else active & movable
    for _ in range(iters):
        if not active.any():
            break
        xy0, z0 = xy.copy(), z.copy()
        tree = cKDTree(xy)
        if active.all():
            pairs = tree.query_pairs(DIAM, output_type="ndarray")
            i, j = pairs[:, 0], pairs[:, 1]
        else:
            sub = np.flatnonzero(active)
            sm = cKDTree(xy[sub]).sparse_distance_matrix(tree, DIAM, output_type="ndarray")
            i, j = sub[sm["i"]], sm["j"].astype(np.int64)
            keep = (i != j) & (~active[j] | (i < j))
            i, j = i[keep], j[keep]
        full_pass = bool(active.sum() == movable.sum())
        upd = active & movable  # particles whose neighbour lists are complete this pass
        dv = xy[i] - xy[j]
        d = np.sqrt(np.einsum("ij,ij->i", dv, dv))
        dz = z[i] - z[j]
        lateral = (np.abs(dz) < LEVEL_EPS) & (d >= CLIMB_DIST)

        # 1) lateral contact: push side-by-side overlapping particles apart horizontally
        # (overlaps below a tenth of a millimetre are left: chasing them never ends).
        shove = lateral & (d < DIAM - LATERAL_TOL)
        if shove.any():
            li, lj, ld = i[shove], j[shove], d[shove]
            dirn = dv[shove] / ld[:, None]
            mi, mj = movable[li], movable[lj]
            ov = (DIAM - ld) * LATERAL_GAIN
            wi = ov * mi * np.where(mj, 0.5, 1.0)
            wj = ov * mj * np.where(mi, 0.5, 1.0)
            disp = np.empty((n, 2))
            for k in range(2):
                disp[:, k] = np.bincount(li, dirn[:, k] * wi, n) - np.bincount(lj, dirn[:, k] * wj, n)
            mag = np.sqrt(np.einsum("ij,ij->i", disp, disp))
            big = mag > 0.5 * RADIUS
            if big.any():
                disp[big] *= (0.5 * RADIUS / mag[big])[:, None]
            if mag.max() > 1e-7:
                xy += disp
            if board is not None:
                board.impose(xy, movable, rng, step)
            dv = xy[i] - xy[j]
            d = np.sqrt(np.einsum("ij,ij->i", dv, dv))

        # 2) support: each particle rests on the highest lower neighbour, or the table.
        sup = ~lateral & (d < DIAM)
        si, sj, sd, sdz = i[sup], j[sup], d[sup], dz[sup]
        i_up = (sdz > 0) | ((sdz == 0) & (si > sj))
        up = np.where(i_up, si, sj)
        lo = np.where(i_up, sj, si)
        cand = z[lo] + np.sqrt(np.maximum(DIAM * DIAM - sd * sd, 0.0))
        z_new = np.where(upd, RADIUS, z)
        ok = upd[up]
        np.maximum.at(z_new, up[ok], cand[ok])
        z[:] = z_new

        # 3) bracing: contacts below or beside a raised particle must surround it.
        dzn = z[i] - z[j]
        d3 = np.sqrt(d * d + dzn * dzn)
        con = d3 <= DIAM + SUPPORT_TOL
        ci_ok = con & (dzn >= -LEVEL_EPS)  # j holds i from below or beside
        cj_ok = con & (dzn <= LEVEL_EPS)  # i holds j
        owner = np.concatenate([i[ci_ok], j[cj_ok]])
        toward = np.concatenate([-dv[ci_ok], dv[cj_ok]])
        if board is not None:  # the board's face braces what leans on it
            lean = board.leaning(xy) & upd
            owner = np.concatenate([owner, np.flatnonzero(lean)])
            toward = np.concatenate([toward, np.broadcast_to(-board.u, (int(lean.sum()), 2))])
        loaded = np.zeros(n, bool)  # something rests on it: not at the surface
        loaded[j[con & (dzn >= LEVEL_EPS)]] = True
        loaded[i[con & (dzn <= -LEVEL_EPS)]] = True
        raised = upd & (z > RADIUS + 1e-12)
        slide = np.zeros(n, bool)
        slide_dir = np.zeros((n, 2))
        keep = raised[owner]
        if keep.any():
            gdir, gown, gsize = _widest_gap(owner[keep], toward[keep])
            open_side = gsize > _MAX_GAP
            slide[gown[open_side]] = True
            slide_dir[gown[open_side]] = gdir[open_side]

        # 4) angle of repose: surface particles slide down slopes steeper than it.
        fast = np.ones(n)
        rep = _repose_dir(xy, raised & ~loaded & ~slide)
        if rep is not None:
            slide[rep[0]] = True
            slide_dir[rep[0]] = rep[1]
            fast[rep[0]] = rep[2]

        if slide.any():
            idx = np.flatnonzero(slide)
            dirn = slide_dir[idx]
            # A particle rocking between two supports overshoots the pocket bottom;
            # halving its step on each reversal brings it to rest there.
            back = np.einsum("ij,ij->i", dirn, last_dir[idx]) < 0
            step[idx[back]] *= 0.5
            go = step[idx] >= MIN_SLIDE
            idx, dirn = idx[go], dirn[go]
            if len(idx):
                last_dir[idx] = dirn
                xy[idx] += dirn * (step[idx] * fast[idx])[:, None]
                if board is not None:
                    board.impose(xy, movable, rng, step)
        np.clip(xy, _XY_LO, _XY_HI, out=xy)
        moved = np.any(xy != xy0, axis=1) | (z != z0)
        # Next pass: what moved, and whatever it touched (it may have lost a support).
        active = moved.copy()
        active[j[moved[i]]] = True
        active[i[moved[j]]] = True
        active &= movable
        if not active.any() and verify and not full_pass:
            # The repose test looks ~2 cm around a particle, beyond its contacts: one
            # full pass confirms that the whole subset is at rest before stopping.
            active = movable.copy()
    return active


def _widest_gap(owner, toward):
    """Per particle in ``owner`` (one row per contact; ``toward`` is the xy vector to the
    contact): the unit bisector of the widest angular gap between its contacts, seen
    from above, and that gap. A single contact leaves a full turn open."""
    ang = np.arctan2(toward[:, 1], toward[:, 0])
    order = np.lexsort((ang, owner))
    own, ang = owner[order], ang[order]
    start = np.r_[True, own[1:] != own[:-1]]
    gid = np.cumsum(start) - 1
    first = ang[start][gid]
    last = np.r_[own[1:] != own[:-1], True]
    nxt = np.r_[ang[1:], 0.0]
    gap = np.where(last, first + 2 * np.pi - ang, nxt - ang)
    best = np.lexsort((gap, gid))
    ends = best[np.r_[gid[best][1:] != gid[best][:-1], True]]
    mid = ang[ends] + 0.5 * gap[ends]
    return np.column_stack([np.cos(mid), np.sin(mid)]), own[ends], gap[ends]


def _repose_dir(xy, cand):
    """Downhill unit directions for the ``cand`` particles that stand on a slope steeper
    than the angle of repose, as (indices, directions, step multipliers), or None.

    The slope is the gradient of the pile's smoothed thickness (particle volume per
    area), not of single particle tops: a loose monolayer has holes, and judging those
    as cliffs would flatten every heap to one layer."""
    if not cand.any():
        return None
    pad = 6
    origin = xy.min(axis=0) - pad * _CELL
    ij = np.floor((xy - origin) / _CELL).astype(np.int64)
    shape = tuple(ij.max(axis=0) + pad + 1)
    counts = np.zeros(shape)
    np.add.at(counts, (ij[:, 0], ij[:, 1]), 1.0)
    thick = ndimage.gaussian_filter(counts, _SMOOTH, truncate=2.5) * _THICK
    gx, gy = np.gradient(thick, _CELL)
    ci = np.flatnonzero(cand)
    c = ij[ci]
    g = np.column_stack([gx[c[:, 0], c[:, 1]], gy[c[:, 0], c[:, 1]]])
    gn = np.hypot(g[:, 0], g[:, 1])
    steep = gn > _TAN_REPOSE
    if not steep.any():
        return None
    # Steeper slopes flow faster (up to a few steps a pass), so a heap pushed by the
    # board spreads ahead of it at about the repose angle instead of walling up.
    speed = np.minimum(gn[steep] / _TAN_REPOSE, MAX_FLOW)
    return ci[steep], -g[steep] / gn[steep, None], speed


class _Board:
    """The sweep board at one instant: a segment of half-width ``hw`` perpendicular to
    the motion ``u``, at distance ``s`` along the path from ``start``. ``s_prev`` is where
    it was one sub-step ago, so the push covers everything the board swept over."""

    def __init__(self, start, u, hw, n):
        self.start = start
        self.u = u
        self.v = np.array([-u[1], u[0]])
        self.hw = hw
        self.s_prev = 0.0
        self.s = 0.0
        self.touched = np.zeros(n, bool)  # over the whole pile, set through ``index``
        self.index = np.arange(n)  # pile indices of the subset being settled

    def leaning(self, xy):
        """Particles touching the board's face (within its width), which it braces."""
        rel = xy - self.start
        a = rel @ self.u - self.s
        return (np.abs(rel @ self.v) < self.hw) & (a > 0) & (a < RADIUS * 1.35)

    def impose(self, xy, movable, rng, step):
        """Move particles out of the board: those it passed go in front of its face,
        those at its ends round them (this is where a carried heap spills)."""
        rel = xy - self.start
        a = rel @ self.u
        b = rel @ self.v
        s, hw = self.s, self.hw
        near = movable & (a > self.s_prev - 2 * RADIUS) & (a < s + RADIUS) & (np.abs(b) < hw + RADIUS)
        if not near.any():
            return
        idx = np.flatnonzero(near)
        a_n, b_n = a[idx], b[idx]
        new_a, new_b = a_n.copy(), b_n.copy()
        face = np.abs(b_n) < hw
        ahead = face & (a_n >= self.s_prev - 1e-12)
        behind = face & ~ahead & (a_n > s - RADIUS)
        if ahead.any():
            # Nuts are irregular: a pushed nut ends a little in front of the face, not on a line.
            jit = rng.uniform(0.0, 0.3 * RADIUS, int(ahead.sum())) if rng is not None else 0.0
            new_a[ahead] = s + RADIUS + jit
        new_a[behind] = s - RADIUS
        cap = np.flatnonzero(~face)  # round ends of the particle's radius
        if len(cap):
            sign = np.sign(b_n[cap])
            da = a_n[cap] - s
            db = b_n[cap] - sign * hw
            dist = np.hypot(da, db)
            passed = da <= 0  # the end went past it: shove it sideways
            new_b[cap[passed]] = sign[passed] * (hw + RADIUS)
            front = ~passed & (dist < RADIUS)
            if front.any():
                scale = RADIUS / np.maximum(dist[front], 1e-12)
                new_a[cap[front]] = s + da[front] * scale
                new_b[cap[front]] = sign[front] * hw + db[front] * scale
        hit = (new_a != a_n) | (new_b != b_n)
        if not hit.any():
            return
        idx, new_a, new_b = idx[hit], new_a[hit], new_b[hit]
        xy[idx] = self.start + new_a[:, None] * self.u + new_b[:, None] * self.v
        step[idx] = SLIDE_STEP
        self.touched[self.index[idx]] = True


class GranularPile:
    """A pile of ``N`` nuts on the table (implements ``hardware.sim.base.SimObject``).

    State (metres, float64): ``xy`` (N, 2) and ``z`` (N,) particle centres; ``mobility``
    (N,) each particle's current slide step (small once it has rocked to rest);
    ``colours`` (N, 3) uint8; and ``rng``, which models the nuts' irregular contacts.
    """

    radius = RADIUS

    def __init__(self, task: TaskSpec, xy: np.ndarray, z: np.ndarray, colours: np.ndarray,
                 rng: np.random.Generator, mobility: np.ndarray | None = None):
        self.task = task
        self.xy = np.array(xy, dtype=np.float64)
        self.z = np.array(z, dtype=np.float64)
        self.colours = np.array(colours, dtype=np.uint8)
        self.rng = rng
        self.mobility = (np.full(len(self.xy), SLIDE_STEP) if mobility is None
                         else np.array(mobility, dtype=np.float64))

    # ------------------------------------------------------------------ construction
    @classmethod
    def random(cls, task: TaskSpec, seed: int, n_particles: int = 1200) -> GranularPile:
        """A disordered initial pile: two to four heaps of random mass and footprint in
        the workspace, each placed where little of it lies inside the letter T."""
        if n_particles < 1:
            raise ConfigError(f"a pile needs at least one particle, got {n_particles}")
        rng = np.random.default_rng(seed)
        ws_lo, ws_hi = np.asarray(task.workspace.lo[:2]), np.asarray(task.workspace.hi[:2])
        n_blobs = int(rng.integers(2, 5))
        counts = rng.multinomial(n_particles, rng.dirichlet(np.full(n_blobs, 3.0)))
        parts = []
        for count in counts:
            if count == 0:
                continue
            # Footprint about 2.5 layers deep before settling, elongated and turned at random.
            area = count * 0.35e-4 * rng.uniform(0.8, 1.3)
            aspect = rng.uniform(0.5, 2.0)
            ra, rb = np.sqrt(area / np.pi * aspect), np.sqrt(area / np.pi / aspect)
            ang = rng.uniform(0, np.pi)
            rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
            th = rng.uniform(0, 2 * np.pi, count)
            rad = np.sqrt(rng.uniform(0, 1, count))
            local = np.column_stack([ra * rad * np.cos(th), rb * rad * np.sin(th)]) @ rot.T
            reach = np.abs(local).max(axis=0) + 0.05  # settled heaps spread a few cm
            lo, hi = ws_lo + reach, ws_hi - reach
            lo, hi = np.minimum(lo, 0.0), np.maximum(hi, 0.0)
            best, best_in = None, 2.0
            for _ in range(40):
                c = rng.uniform(lo, hi)
                frac = float(in_letter_t(local[::5] + c).mean())
                if frac < best_in:
                    best, best_in = c, frac
                if frac < 0.1:
                    break
            parts.append(local + best)
        xy = np.clip(np.concatenate(parts), ws_lo, ws_hi)
        z = _deposit(xy, rng)
        shade = _BROWNS[rng.integers(0, len(_BROWNS), n_particles)] * rng.uniform(0.85, 1.15, (n_particles, 1))
        colours = np.clip(shade, 0, 255).astype(np.uint8)
        pile = cls(task, xy, z, colours, rng)
        pile._settle_subset(np.ones(n_particles, bool), np.ones(n_particles, bool), INIT_ITERS, None)
        return pile

    # ------------------------------------------------------------------ protocol
    def apply(self, action: Action) -> dict:
        """Sweep the board from ``points[0]`` to ``points[1]`` (xy; z is ignored), held
        perpendicular to the motion, then let the disturbed part of the pile settle.

        Returns ``path_length`` (m), ``touched`` (particles the board itself moved) and
        ``moved`` (particles displaced by more than 1 mm)."""
        if action.primitive is not PrimitiveKind.SWEEP:
            raise ValueError(f"a granular pile is swept, got a '{action.primitive.value}' action")
        p0 = np.asarray(action.points[0, :2], dtype=np.float64)
        p1 = np.asarray(action.points[1, :2], dtype=np.float64)
        length = float(np.hypot(*(p1 - p0)))
        if length < 1e-6:
            return {"path_length": 0.0, "touched": 0, "moved": 0}
        before = self.xy.copy()
        hw = 0.5 * float(action.params.board_width)
        u = (p1 - p0) / length
        board = _Board(p0, u, hw, len(self.xy))
        n_sub = max(1, int(np.ceil(length / SUBSTEP)))
        carry = 2 * RADIUS  # length of the heap the board is pushing
        awake = np.zeros(len(self.xy), bool)
        for k in range(n_sub + 1):
            board.s_prev = board.s
            board.s = length * k / n_sub
            rel = self.xy - p0
            a = rel @ u
            b = np.abs(rel @ board.v)
            # The heap in front of the face moves with the board as one body (the push
            # travels through it); what flows off its sides is left behind.
            ds = board.s - board.s_prev
            held = (b < hw) & (a >= board.s_prev - 1e-12) & (a < board.s_prev + RADIUS + carry)
            if ds > 0 and held.any():
                self.xy[held] += ds * u
                a[held] += ds
                board.touched[held] = True
                self.mobility[held] = SLIDE_STEP
            # Only the board's neighbourhood changes in a sub-step; a ring of fixed
            # neighbours around it still pushes and supports. Moving the held heap as a
            # whole changes nothing inside it, so only its rim (face, front, sides) and
            # what was still moving need a visit.
            reach = board.s + carry + 0.04
            ring = (a > board.s - 0.05) & (a < reach + 0.02) & (b < hw + 0.06)
            if ring.any():
                mov = (a > board.s - 0.03) & (a < reach) & (b < hw + 0.04)
                rim = ~held | (a < board.s + 3 * RADIUS) | (a > board.s + carry - 2 * RADIUS) | (b > hw - 3 * RADIUS)
                awake = self._settle_subset(ring, mov[ring], SUBSTEP_ITERS, board, awake | rim)
            # Heap length from its volume: a wedge at the repose angle across the board.
            rel = self.xy - p0
            a = rel @ u
            front = (np.abs(rel @ board.v) < hw) & (a >= board.s) & (a < board.s + RADIUS + carry + DIAM)
            area = front.sum() * _PARTICLE_VOLUME / (2 * hw)
            carry = max(2 * RADIUS, float(np.sqrt(2 * area / _TAN_REPOSE)))
        # Board lifted: the disturbed region relaxes (heaps avalanche, also backwards).
        disturbed = np.any(self.xy != before, axis=1)
        region = _around(self.xy, disturbed, 0.03)
        ring = _around(self.xy, region, 0.02)
        self._settle_subset(ring, region[ring], FINAL_ITERS, None)
        np.clip(self.xy, _XY_LO, _XY_HI, out=self.xy)
        moved = int(np.sum(np.hypot(*(self.xy - before).T) > 1e-3))
        return {"path_length": length, "touched": int(board.touched.sum()), "moved": moved}

    def _settle_subset(self, sel, movable, iters, board, active=None):
        """Settle the particles ``sel`` of which ``movable`` (over ``sel``) may move;
        returns the pile-wide mask of those still active afterwards."""
        idx = np.flatnonzero(sel)
        xy, z, step = self.xy[idx], self.z[idx], self.mobility[idx]
        if board is not None:
            board.index = idx
        still = _settle(xy, z, movable, iters, step, board, self.rng,
                        None if active is None else active[idx])
        self.xy[idx] = xy
        self.z[idx] = z
        self.mobility[idx] = step
        out = np.zeros(len(self.xy), bool)
        out[idx] = still
        return out

    def clone(self) -> GranularPile:
        return GranularPile(self.task, self.xy, self.z, self.colours, copy.deepcopy(self.rng), self.mobility)

    def object_points(self) -> np.ndarray:
        """Particle centres (N, 3) float32."""
        return np.column_stack([self.xy, self.z]).astype(np.float32)

    def surface_samples(self) -> tuple[np.ndarray, np.ndarray]:
        """Seven points per nut on its upper half (top and a ring), the ring darker than
        the top; a fixed pattern, so rendering is deterministic."""
        n = len(self.xy)
        ang = np.arange(6) * (np.pi / 3) + (np.arange(n) % 6)[:, None] * 0.17
        ring_r = 0.8 * RADIUS
        offs_xy = np.concatenate([np.zeros((n, 1, 2)),
                                  np.stack([ring_r * np.cos(ang), ring_r * np.sin(ang)], -1)], axis=1)
        offs_z = np.concatenate([np.full((n, 1), RADIUS), np.full((n, 6), 0.6 * RADIUS)], axis=1)
        pts = np.empty((n, 7, 3), dtype=np.float32)
        pts[..., :2] = self.xy[:, None, :] + offs_xy
        pts[..., 2] = self.z[:, None] + offs_z
        shade = np.array([1.0] + [0.8] * 6)
        cols = np.clip(self.colours[:, None, :].astype(float) * shade[None, :, None], 0, 255).astype(np.uint8)
        return pts.reshape(-1, 3), cols.reshape(-1, 3)

    def state_arrays(self) -> dict[str, np.ndarray]:
        """Everything that decides the future: positions, mobility, colours and the
        generator's state (as JSON bytes), so equal arrays mean equal futures."""
        rng_state = np.frombuffer(json.dumps(self.rng.bit_generator.state, sort_keys=True).encode(), dtype=np.uint8).copy()
        return {"xy": self.xy.copy(), "z": self.z.copy(), "mobility": self.mobility.copy(),
                "colours": self.colours.copy(), "rng_state": rng_state}

    def __len__(self) -> int:
        return len(self.xy)


def _deposit(xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Heights from raining the particles down one at a time in random order: each lands
    on the highest already-placed particle under it, so random footprints become heaps."""
    n = len(xy)
    z = np.zeros(n)
    neigh = cKDTree(xy).query_ball_point(xy, DIAM - 1e-9)
    placed = np.zeros(n, bool)
    for i in rng.permutation(n):
        nb = np.asarray(neigh[i], dtype=np.int64)
        nb = nb[placed[nb]]
        z[i] = RADIUS
        if len(nb):
            dd = xy[nb] - xy[i]
            h = np.sqrt(np.maximum(DIAM * DIAM - np.einsum("ij,ij->i", dd, dd), 0.0))
            z[i] = max(RADIUS, float(np.max(z[nb] + h)))
        placed[i] = True
    return z


def _around(xy: np.ndarray, mask: np.ndarray, dist: float) -> np.ndarray:
    """Particles within ``dist`` (xy) of any particle in ``mask``, those included."""
    if not mask.any():
        return mask.copy()
    return np.isfinite(cKDTree(xy[mask]).query(xy, k=1, distance_upper_bound=dist)[0])
