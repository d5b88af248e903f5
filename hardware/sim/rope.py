"""A closed rope loop on the table: position-based dynamics in numpy.

The rope is a ring of particles joined by stretch constraints, with a bending
limit, gravity, table contact with Coulomb friction, and particle-particle
contact so that crossings stack instead of passing through. Pick-and-place moves
one particle kinematically (lift, carry, lower, release) and lets the rest follow.

Why position-based dynamics: it is stable at the large steps that a budget of
about 0.1 s per action allows, and its hard constraints keep the length honest.
Everything is deterministic: no randomness after construction, fixed iteration
counts, and the only early exit depends on the state alone.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from hardware.errors import ConfigError
from hardware.primitives import Action
from hardware.targets import ROPE_LENGTH
from hardware.tasks import TABLE, TaskSpec

ROPE_RADIUS = 0.01  # metres; the rope is about 2 cm thick
ROPE_COLOR = (200, 28, 32)


@dataclass(frozen=True)
class RopePhysics:
    """Tunable constants of the simulation (SI units).

    dt: substep (s); the gripper moves ``speed * dt`` per substep, small next to the radius.
    iterations: constraint sweeps per substep.
    static_slip: sliding (m per substep) below which a resting particle stays put.
    mu_kinetic: Coulomb coefficient against the table and rope-on-rope.
    resting_inv_mass: inverse mass of a resting particle relative to a free one (friction
    as inertia in the constraint solve, see ``_substep``).
    damping: fraction of velocity lost per substep (air drag, keeps motion quasi-static).
    max_turn_deg: sharpest allowed turn between consecutive segments (bending limit).
    bend_stiffness / bend_stiffness_air: per-sweep pull of a second-neighbour pair towards
    straight, for a joint lying on a support / hanging in the air. Hanging rope is stiff
    enough to leave the gripper at an angle (so it lays down instead of piling up),
    while a lying rope keeps its shape under static friction.
    settle_time / settle_speed: after release, simulate up to ``settle_time`` seconds,
    stopping early once no particle moves faster than ``settle_speed`` (m/s, averaged
    over a few substeps).
    """

    dt: float = 0.01
    iterations: int = 4
    gravity: float = 9.81
    static_slip: float = 2e-4
    mu_kinetic: float = 0.45
    damping: float = 0.06
    max_turn_deg: float = 70.0
    bend_stiffness: float = 0.02
    bend_stiffness_air: float = 0.5
    resting_inv_mass: float = 0.25
    settle_time: float = 0.8
    settle_speed: float = 0.02


@dataclass(frozen=True)
class _Topology:
    """Index structure that depends only on the particle count (cached, shared by clones)."""

    stretch_groups: tuple[tuple[np.ndarray, np.ndarray], ...]
    bend_groups: tuple[tuple[np.ndarray, np.ndarray], ...]
    bend_mids: tuple[np.ndarray, ...]  # the middle particle of each bend pair
    collide_mask: np.ndarray  # (N, N) bool: pairs that may collide (index gap >= 2, i < j)
    collide_sym: np.ndarray  # the same, both orders
    ring_gap: np.ndarray  # (N, N) int: cyclic index distance


def _colour_edges(edges: list[tuple[int, int]]) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Greedy edge colouring: within a group no particle appears twice, so a group
    can be projected in one vectorised (Gauss-Seidel-exact) update."""
    groups: list[list[tuple[int, int]]] = []
    used: list[set[int]] = []
    for a, b in edges:
        for g, u in zip(groups, used, strict=True):
            if a not in u and b not in u:
                g.append((a, b))
                u.update((a, b))
                break
        else:
            groups.append([(a, b)])
            used.append({a, b})
    return tuple((np.array([e[0] for e in g]), np.array([e[1] for e in g])) for g in groups)


@lru_cache(maxsize=8)
def _topology(n: int) -> _Topology:
    idx = np.arange(n)
    gap = np.abs(idx[:, None] - idx[None, :])
    gap = np.minimum(gap, n - gap)
    mask = np.triu(gap >= 2, k=1)
    stretch = _colour_edges([(i, (i + 1) % n) for i in range(n)])
    bend = _colour_edges([(i, (i + 2) % n) for i in range(n)])
    mids = tuple((a + 1) % n for a, _ in bend)
    return _Topology(stretch, bend, mids, mask, mask | mask.T, gap)


def polyline_length(points: np.ndarray) -> float:
    """Length (m) of the closed polyline through ``points`` (N, 3)."""
    p = np.asarray(points, dtype=np.float64)
    return float(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1).sum())


def xy_crossings(points: np.ndarray) -> list[tuple[int, int, float, float]]:
    """Self-crossings of the closed polyline seen from above.

    Returns (upper_segment, lower_segment, s_upper, s_lower): segment k joins particles
    k and k+1; s is the crossing's fraction along each segment. Which strand is on top
    is decided by the interpolated heights at the crossing.
    """
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    a = p[:, :2]
    d = np.roll(a, -1, axis=0) - a
    # Solve a_i + s d_i = a_j + t d_j for all pairs at once.
    cross = d[:, None, 0] * d[None, :, 1] - d[:, None, 1] * d[None, :, 0]
    r = a[None, :, :] - a[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (r[..., 0] * d[None, :, 1] - r[..., 1] * d[None, :, 0]) / cross
        t = (r[..., 0] * d[:, None, 1] - r[..., 1] * d[:, None, 0]) / cross
    idx = np.arange(n)
    gap = np.abs(idx[:, None] - idx[None, :])
    gap = np.minimum(gap, n - gap)
    hit = (gap >= 2) & (np.abs(cross) > 1e-12) & (s >= 0) & (s < 1) & (t >= 0) & (t < 1)
    hit = np.triu(hit, k=1)
    out = []
    z = p[:, 2]
    for i, j in zip(*np.nonzero(hit), strict=True):
        si, tj = float(s[i, j]), float(t[i, j])
        zi = z[i] + si * (z[(i + 1) % n] - z[i])
        zj = z[j] + tj * (z[(j + 1) % n] - z[j])
        out.append((int(i), int(j), si, tj) if zi >= zj else (int(j), int(i), tj, si))
    return out


class Rope:
    """A closed rope loop of rest length ``ROPE_LENGTH`` (see module docstring).

    State: particle positions and velocities (float64 (N, 3), metres, m/s) and the
    generator that built it. ``apply`` runs a pick-and-place with the task's primitive
    parameters (lift height, speed).
    """

    radius = ROPE_RADIUS

    def __init__(
        self,
        task: TaskSpec,
        positions: np.ndarray,
        velocities: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
        physics: RopePhysics | None = None,
    ):
        pos = np.array(positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3 or not 40 <= len(pos) <= 80:
            raise ValueError(f"rope positions must have shape (N, 3) with 40 <= N <= 80, got {pos.shape}")
        if not np.isfinite(pos).all():
            raise ValueError("rope positions contain NaN or infinite values")
        self.task = task
        self.physics = physics or RopePhysics()
        self.x = pos
        self.v = np.zeros_like(pos) if velocities is None else np.array(velocities, dtype=np.float64)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.n = len(pos)
        self.rest = ROPE_LENGTH / self.n
        self._topo = _topology(self.n)
        ang = np.deg2rad(self.physics.max_turn_deg)
        self._bend_min = 2.0 * self.rest * np.cos(ang / 2.0)
        lo = np.asarray(TABLE.lo, dtype=np.float64)
        hi = np.asarray(TABLE.hi, dtype=np.float64)
        self._xy_lo = lo[:2] + ROPE_RADIUS
        self._xy_hi = hi[:2] - ROPE_RADIUS
        self._z_min = lo[2] + ROPE_RADIUS

    # ------------------------------------------------------------------ construction
    @classmethod
    def random(cls, task: TaskSpec, seed: int, n_particles: int = 64) -> Rope:
        """A seeded random tangled loop: a smooth random closed curve with 1-3
        self-crossings, resampled to rest length, given an unknotted over/under
        pattern and relaxed under gravity and contact."""
        if not 40 <= n_particles <= 80:
            raise ConfigError(f"n_particles must be in [40, 80], got {n_particles}")
        rng = np.random.default_rng(seed)
        ws_lo = np.asarray(task.workspace.lo)[:2]
        ws_hi = np.asarray(task.workspace.hi)[:2]
        for _ in range(200):
            cand = _random_closed_curve(rng, n_particles)
            cand = cand - cand.mean(axis=0)
            ang = rng.uniform(0, 2 * np.pi)
            c, s = np.cos(ang), np.sin(ang)
            cand = cand @ np.array([[c, -s], [s, c]]).T
            cand = cand + rng.uniform(-0.06, 0.06, size=2)
            ncross = len(xy_crossings(np.column_stack([cand, np.full(n_particles, ROPE_RADIUS)])))
            margin = 0.03
            if not (1 <= ncross <= 3 and (cand.min(0) > ws_lo + margin).all() and (cand.max(0) < ws_hi - margin).all()):
                continue
            rope = cls(task, np.column_stack([cand, _descending_heights(cand, rng)]), rng=rng)
            rope._settle(max_time=1.5)
            if rope.crossings():  # relaxation can pull a near-touching strand apart
                return rope
        raise RuntimeError(f"could not draw a rope shape for seed {seed}")  # pragma: no cover

    # ------------------------------------------------------------------ protocol
    def apply(self, action: Action) -> dict:
        """Pick the particle nearest (3-D) to ``action.points[0]``, lift it to the task's
        lift height, carry it above ``action.points[1]``, lower, release and settle."""
        prm = self.task.params
        pick = np.asarray(action.points[0], dtype=np.float64)
        place = np.asarray(action.points[1], dtype=np.float64)
        g = int(np.argmin(np.linalg.norm(self.x - pick, axis=1)))
        grasp_dist = float(np.linalg.norm(self.x[g] - pick))
        lift_z = max(float(prm.lift_height), self._z_min)
        place_xy = np.clip(place[:2], self._xy_lo, self._xy_hi)
        place_z = float(np.clip(place[2], self._z_min, max(lift_z, self._z_min)))
        start = self.x[g].copy()
        waypoints = [
            start,
            np.array([start[0], start[1], max(lift_z, start[2])]),
            np.array([place_xy[0], place_xy[1], lift_z]),
            np.array([place_xy[0], place_xy[1], place_z]),
        ]
        step = max(float(prm.speed), 0.05) * self.physics.dt
        path = _polyline_path(waypoints, step)
        tether = self._topo.ring_gap[g] * self.rest
        peak = float(start[2])
        for q in path[1:]:
            self._substep(g, q, tether)
            peak = max(peak, float(self.x[g, 2]))
        released = self.x[g].copy()
        settle_steps = self._settle(self.physics.settle_time)
        self._relax_length()
        final = self.x[g]
        return {
            "grasp_index": g,
            "grasp_distance": grasp_dist,
            "peak_height": peak,
            "release_point": released.tolist(),
            "place_error_xy": float(np.linalg.norm(final[:2] - place_xy)),
            "substeps": len(path) - 1 + settle_steps,
            "length": polyline_length(self.x),
        }

    def clone(self) -> Rope:
        """Independent deep copy (positions, velocities and generator state)."""
        other = copy.copy(self)
        other.x = self.x.copy()
        other.v = self.v.copy()
        other.rng = copy.deepcopy(self.rng)
        return other

    def object_points(self, spacing: float = 0.005) -> np.ndarray:
        """Samples along the closed centre line, about ``spacing`` apart: (M, 3) float32.
        This is what the metrics score (each point a disc of the task's radius)."""
        per = max(1, int(round(self.rest / spacing)))
        f = (np.arange(per) / per)[None, :, None]
        a = self.x[:, None, :]
        b = np.roll(self.x, -1, axis=0)[:, None, :]
        return (a + f * (b - a)).reshape(-1, 3).astype(np.float32)

    def surface_samples(self, spacing: float = 0.004, around: int = 16) -> tuple[np.ndarray, np.ndarray]:
        """Points on the rope's tube surface and their colours, for the fake camera.

        Returns (points (M, 3) float32, colours (M, 3) uint8): the upper part of a
        2 cm red tube, with a faint helical lay pattern so that motion shows in renders.
        """
        centre = self.object_points(spacing).astype(np.float64)
        m = len(centre)
        tang = np.roll(centre, -1, axis=0) - np.roll(centre, 1, axis=0)
        tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-12)
        up = np.tile([0.0, 0.0, 1.0], (m, 1))
        side = np.cross(tang, up)
        bad = np.linalg.norm(side, axis=1) < 1e-6
        side[bad] = np.cross(tang[bad], [1.0, 0.0, 0.0])
        side /= np.linalg.norm(side, axis=1, keepdims=True)
        nrm = np.cross(side, tang)
        phi = 2 * np.pi * np.arange(around) / around
        ring = np.cos(phi)[None, :, None] * side[:, None, :] + np.sin(phi)[None, :, None] * nrm[:, None, :]
        pts = centre[:, None, :] + ROPE_RADIUS * ring
        arc = np.arange(m) * (ROPE_LENGTH / m)
        lay = 0.5 + 0.5 * np.cos(phi[None, :] * 3 - arc[:, None] * (2 * np.pi / 0.03))
        shade = 0.7 + 0.15 * np.clip(ring[..., 2], -1, 1) + 0.15 * lay
        col = np.asarray(ROPE_COLOR, dtype=np.float64)[None, None, :] * shade[..., None]
        # The underside faces the table and is never seen; leaving it out keeps the
        # cloud off the table plane that segmentation removes.
        seen = (ring[..., 2] > -0.5).reshape(-1)
        pts = pts.reshape(-1, 3)[seen].astype(np.float32)
        return pts, np.clip(col, 0, 255).reshape(-1, 3)[seen].astype(np.uint8)

    def state_arrays(self) -> dict[str, np.ndarray]:
        """Positions and velocities (float64 (N, 3)) and the generator's state
        (``rng_state``: its integers as little-endian uint64 words), so a bitwise
        comparison also covers what later random draws would give."""
        return {
            "positions": self.x.copy(),
            "velocities": self.v.copy(),
            "rng_state": _state_words(self.rng.bit_generator.state),
        }

    # ------------------------------------------------------------------ conveniences
    @property
    def positions(self) -> np.ndarray:
        """Particle centres, a copy (N, 3) float64, metres."""
        return self.x.copy()

    def length(self) -> float:
        return polyline_length(self.x)

    def crossings(self) -> list[tuple[int, int, float, float]]:
        return xy_crossings(self.x)

    # ------------------------------------------------------------------ physics
    def _settle(self, max_time: float) -> int:
        """Free substeps until everything is (nearly) at rest; returns how many ran.

        Rest is judged on displacement over a window of substeps, not on the last
        velocity, so the millimetre contact jitter of a strand lying across another
        does not keep the loop running."""
        ph = self.physics
        n_max = int(round(max_time / ph.dt))
        window = 5
        ref = self.x.copy()
        for k in range(1, n_max + 1):
            self._substep(None, None, None)
            if k % window == 0:
                moved = float(np.abs(self.x - ref).max())
                if k > window and moved < ph.settle_speed * window * ph.dt:
                    return k
                ref = self.x.copy()
        return n_max

    def _relax_length(self, sweeps: int = 6) -> None:
        """Take up the stretch that friction froze into the resting rope (a rope is
        practically inextensible): stretch and contact sweeps with no friction, which
        move particles by millimetres at most."""
        topo, diam = self._topo, 2.0 * ROPE_RADIUS
        p = self.x
        w = np.ones(self.n)
        solves = [_pair_solve(w, a, b, self.rest, 1.0, 0.0) for a, b in topo.stretch_groups]
        diff = p[:, None, :] - p[None, :, :]
        ci, cj = np.nonzero(topo.collide_mask & (np.einsum("ijk,ijk->ij", diff, diff) < (diam + 0.005) ** 2))
        for _ in range(sweeps):
            for sv in solves:
                _project_pairs(p, *sv)
            if len(ci):
                _project_contacts(p, w, ci, cj, diam)
            np.maximum(p[:, 2], self._z_min, out=p[:, 2])
        p[:, :2] = np.clip(p[:, :2], self._xy_lo, self._xy_hi)

    def _substep(self, g: int | None, target: np.ndarray | None, tether: np.ndarray | None) -> None:
        ph, topo = self.physics, self._topo
        dt = ph.dt
        v = self.v * (1.0 - ph.damping)
        v[:, 2] -= ph.gravity * dt
        x0 = self.x
        p = x0 + v * dt
        if g is not None:
            p[g] = target
        # Contact candidates for this substep, with a margin for motion within it.
        diam = 2.0 * ROPE_RADIUS
        diff = p[:, None, :] - p[None, :, :]
        dist2 = np.einsum("ijk,ijk->ij", diff, diff)
        near = topo.collide_mask & (dist2 < (diam + 0.01) ** 2)
        ci, cj = np.nonzero(near)
        # Resting particles (on the table or on another strand) are heavier in the
        # constraint solve: friction makes rope that lies still harder to drag than
        # rope in the air, so lifting a point peels rope up instead of reeling it in.
        rests_on_rope = (topo.collide_sym & (dist2 < (diam + 2e-3) ** 2) & (diff[..., 2] > 0.5 * diam)).any(axis=1)
        resting = (x0[:, 2] <= self._z_min + 1e-3) | rests_on_rope
        w = np.where(resting, ph.resting_inv_mass, 1.0)
        if g is not None:
            w[g] = 0.0
        supported = np.zeros(self.n, dtype=bool)
        # Per-group solver data, fixed for the substep: (a, b, w_a, w_b, 1/(w_a+w_b), rest, k, min).
        solves = []
        for a, b in topo.stretch_groups:
            solves.append(_pair_solve(w, a, b, self.rest, 1.0, 0.0))
        for (a, b), mid in zip(topo.bend_groups, topo.bend_mids, strict=True):
            k = np.where(resting[mid], ph.bend_stiffness, ph.bend_stiffness_air)
            solves.append(_pair_solve(w, a, b, 2.0 * self.rest, k, self._bend_min))
        for _ in range(ph.iterations):
            for sv in solves:
                _project_pairs(p, *sv)
            if tether is not None:
                d = p - p[g]
                dist = np.linalg.norm(d, axis=1)
                over = dist > tether + 1e-9
                if over.any():
                    k = ((dist[over] - tether[over]) / dist[over])[:, None]
                    p[over] -= k * d[over] * w[over, None]
            if len(ci):
                supported |= _project_contacts(p, w, ci, cj, diam)
            np.maximum(p[:, 2], self._z_min, out=p[:, 2])
        # Friction for particles resting on the table or on another strand: static
        # friction cancels creep (sliding below ``static_slip`` per substep, left by the
        # solver's residuals), kinetic friction brakes sliding velocity (Coulomb).
        on_table = p[:, 2] <= self._z_min + 1e-3
        touch = (on_table | supported) & (w > 0)
        if touch.any():
            slide = p[touch, :2] - x0[touch, :2]
            stuck = np.einsum("ij,ij->i", slide, slide) < ph.static_slip**2
            idx = np.flatnonzero(touch)[stuck]
            p[idx, :2] = x0[idx, :2]
        p[:, :2] = np.clip(p[:, :2], self._xy_lo, self._xy_hi)
        np.maximum(p[:, 2], self._z_min, out=p[:, 2])
        v = (p - x0) / dt
        if touch.any():
            vt = v[touch, :2]
            sp = np.sqrt(np.einsum("ij,ij->i", vt, vt))
            v[touch, :2] = vt * np.maximum(0.0, 1.0 - ph.mu_kinetic * ph.gravity * dt / np.maximum(sp, 1e-12))[:, None]
        self.v = v
        self.x = p


def _state_words(state) -> np.ndarray:
    """Every integer in a bit generator's state dict, in key order, as uint64 words."""
    words: list[int] = []

    def walk(v) -> None:
        if isinstance(v, dict):
            for key in sorted(v):
                walk(v[key])
        elif isinstance(v, (bool, int, np.integer)):
            v = int(v)
            words.append(v & 0xFFFFFFFFFFFFFFFF)
            words.append((v >> 64) & 0xFFFFFFFFFFFFFFFF)
        elif isinstance(v, np.ndarray):
            words.extend(int(u) for u in v.astype(np.uint64).ravel())

    walk(state)
    return np.array(words, dtype=np.uint64)


def _pair_solve(w, a, b, rest, stiffness, minimum):
    """Solver data for one group of disjoint particle pairs (see ``_project_pairs``)."""
    wa, wb = w[a], w[b]
    inv = 1.0 / np.maximum(wa + wb, 1e-12)
    return a, b, wa[:, None], wb[:, None], inv, rest, stiffness, minimum


def _project_pairs(p, a, b, wa, wb, inv, rest, stiffness, minimum) -> None:
    """Project distance constraints between disjoint particle pairs (a[k], b[k]) in place:
    pull towards ``rest`` by ``stiffness``, and hard-push apart to at least ``minimum``."""
    d = p[b] - p[a]
    dist = np.maximum(np.sqrt(np.einsum("ij,ij->i", d, d)), 1e-12)
    c = stiffness * (dist - rest)
    if minimum > 0.0:
        c = np.where(dist < minimum, dist - minimum, c)
    corr = (c * inv / dist)[:, None] * d
    p[a] += wa * corr
    p[b] -= wb * corr


def _project_contacts(p, w, ci, cj, diam) -> np.ndarray:
    """Push overlapping particle pairs apart (Jacobi, averaged per particle).
    Returns which particles rest on another strand (contact normal mostly upward)."""
    n = len(p)
    d = p[ci] - p[cj]
    dist = np.sqrt(np.einsum("ij,ij->i", d, d))
    pen = diam - dist
    hit = pen > 0
    supported = np.zeros(n, dtype=bool)
    if not hit.any():
        return supported
    ci, cj, d, dist, pen = ci[hit], cj[hit], d[hit], dist[hit], pen[hit]
    nrm = d / np.maximum(dist, 1e-9)[:, None]
    # Exactly coincident centres: separate vertically, deterministic.
    nrm[dist < 1e-9] = (0.0, 0.0, 1.0)
    ws = w[ci] + w[cj]
    ok = ws > 0
    s = np.where(ok, pen / np.where(ok, ws, 1.0), 0.0)
    di = (s * w[ci])[:, None] * nrm
    dj = -(s * w[cj])[:, None] * nrm
    acc = np.zeros((n, 3))
    cnt = np.zeros(n)
    for k in range(3):
        acc[:, k] = np.bincount(ci, di[:, k], n) + np.bincount(cj, dj[:, k], n)
    cnt = np.bincount(ci, minlength=n) + np.bincount(cj, minlength=n)
    moved = cnt > 0
    p[moved] += acc[moved] / np.sqrt(cnt[moved])[:, None]
    supported[ci[nrm[:, 2] > 0.5]] = True
    supported[cj[nrm[:, 2] < -0.5]] = True
    return supported


def _polyline_path(waypoints: list[np.ndarray], step: float) -> list[np.ndarray]:
    """Points along the gripper's path, ``step`` apart on each leg (legs keep their ends)."""
    out = [np.asarray(waypoints[0], dtype=np.float64)]
    for a, b in zip(waypoints[:-1], waypoints[1:], strict=True):
        length = float(np.linalg.norm(b - a))
        k = max(1, int(np.ceil(length / step))) if length > 1e-9 else 0
        for i in range(1, k + 1):
            out.append(a + (b - a) * (i / k))
    return out


def _random_closed_curve(rng: np.random.Generator, n: int) -> np.ndarray:
    """A smooth random closed curve of length ROPE_LENGTH, ``n`` points equally spaced.

    Low-order Fourier series with decaying random coefficients; sometimes a strong
    second harmonic, which makes figure-eights and twisted loops.
    """
    t = np.linspace(0, 2 * np.pi, 2048, endpoint=False)
    xy = np.zeros((len(t), 2))
    for k in range(1, 5):
        amp = rng.normal(0.0, 1.0, size=(2, 2)) / k**1.2
        xy[:, 0] += amp[0, 0] * np.cos(k * t) + amp[0, 1] * np.sin(k * t)
        xy[:, 1] += amp[1, 0] * np.cos(k * t) + amp[1, 1] * np.sin(k * t)
    if rng.random() < 0.4:  # figure-eight component
        xy[:, 0] += 1.5 * np.sin(t)
        xy[:, 1] += 1.2 * np.sin(2 * t)
    seg = np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1)
    xy *= ROPE_LENGTH / seg.sum()
    return _resample_closed(xy, n)


def _resample_closed(xy: np.ndarray, n: int) -> np.ndarray:
    """Resample a dense closed curve to ``n`` points at equal arc length, scaled so the
    n-gon's perimeter is exactly ROPE_LENGTH (its chords are then at rest length)."""
    closed = np.vstack([xy, xy[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    u = np.linspace(0, s[-1], n, endpoint=False)
    out = np.column_stack([np.interp(u, s, closed[:, 0]), np.interp(u, s, closed[:, 1])])
    per = np.linalg.norm(np.roll(out, -1, axis=0) - out, axis=1).sum()
    c = out.mean(axis=0)
    return c + (out - c) * (ROPE_LENGTH / per)


def _descending_heights(xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Particle heights that give each crossing an over/under with the strand met first
    (from a random start) on top: a descending diagram, which is always an unknot, so
    the loop can in principle be opened into a circle."""
    n = len(xy)
    z = np.full(n, ROPE_RADIUS)
    pts = np.column_stack([xy, z])
    base = int(rng.integers(n))
    for up, lo, _, _ in xy_crossings(pts):
        first = up if (up - base) % n < (lo - base) % n else lo
        for off, h in ((-2, 1.0), (-1, 2.0), (0, 2.2), (1, 2.2), (2, 2.0), (3, 1.0)):
            i = (first + off) % n
            z[i] = max(z[i], ROPE_RADIUS * (1.0 + h))
    return z
