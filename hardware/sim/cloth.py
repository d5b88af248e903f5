"""A T-shirt as a position-based-dynamics cloth, and the fling primitive that unfolds it.

The mesh is the flat ``TSHIRT_OUTLINE`` (body and short sleeves) triangulated from a grid
plus boundary samples, so the simulator scores against exactly the outline the metrics use.
Physics is vectorised numpy: distance constraints (stretch on mesh edges, shear across
each edge's two triangles, bend between nearly collinear 2-ring neighbours) projected
Jacobi-style, long-range tethers from grasped nodes (so a hanging cloth does not sag like
rubber with few iterations), gravity, a linear aerodynamic drag on triangle normals (what
makes a flung cloth float down flat), and a table with Coulomb friction. There is no
self-collision: folded layers overlap in the same plane, which a top-down metric cannot
tell from stacked layers.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import Delaunay

from hardware.geometry import polygon_contains
from hardware.primitives import Action, PrimitiveKind
from hardware.targets import TSHIRT_OUTLINE
from hardware.tasks import TABLE, TaskSpec

# Canonical landmarks on the flat outline (metres, rest frame: neck towards +y). The expert
# grasps these; ``TShirt.landmark`` maps each to its mesh node.
_O = TSHIRT_OUTLINE
LANDMARKS: dict[str, tuple[float, float]] = {
    "hem_left": tuple(_O[0]),
    "hem_right": tuple(_O[1]),
    "armpit_right": tuple(_O[2]),
    "cuff_bottom_right": tuple(_O[3]),
    "sleeve_tip_right": tuple(_O[4]),
    "shoulder_right": tuple(_O[5]),
    "neck_right": tuple(_O[6]),
    "neck_front": tuple(_O[7]),
    "neck_left": tuple(_O[8]),
    "shoulder_left": tuple(_O[9]),
    "sleeve_tip_left": tuple(_O[10]),
    "cuff_bottom_left": tuple(_O[11]),
    "armpit_left": tuple(_O[12]),
    "hem_centre": (0.0, float(_O[0, 1])),
    "side_left": (float(_O[0, 0]), float(0.5 * (_O[0, 1] + _O[12, 1]))),
    "side_right": (float(_O[1, 0]), float(0.5 * (_O[1, 1] + _O[2, 1]))),
}


@dataclass(frozen=True)
class ClothParams:
    """Physical and numerical constants of the cloth (SI units).

    spacing: mesh grid spacing (m); 0.025 gives ~380 nodes, dense enough that 2 cm
        metric discs fill a flat shirt.
    thickness: the lowest z a node may take (m): the table surface plus half the cloth.
    friction: Coulomb coefficient cloth-on-table.
    drag: linear aerodynamic drag on the normal velocity (1/s, per unit areal mass).
    damping: internal damping (1/s) of motion relative to the grippers (a carried cloth keeps
        its velocity, its swing decays); settle_damping is used once released.
    k_*: (extension, compression) stiffness of each constraint family, per iteration.
    fling_time / lay_time: durations (s) of the forward throw (accelerating all the way, rising
        by fling_rise) and of the backward, downward lay; the grippers open at release_height.
        A fast, whip-like throw is what makes the hanging cloth fly out flat before it lands.
    grasp_reach: a gripper closing farther than this (m, in xy) from every node holds nothing.
    """

    spacing: float = 0.025
    dt: float = 0.02
    iterations: int = 8
    omega: float = 1.5
    gravity: float = 9.81
    thickness: float = 0.002
    friction: float = 0.6
    drag: float = 0.5
    damping: float = 0.3
    settle_damping: float = 4.0
    k_stretch: tuple[float, float] = (1.0, 1.0)
    k_shear: tuple[float, float] = (0.7, 0.2)
    k_bend: tuple[float, float] = (0.0, 0.1)
    fling_time: float = 0.2
    lay_time: float = 0.7
    fling_rise: float = 0.1
    release_height: float = 0.02
    grasp_reach: float = 0.03


@dataclass(frozen=True, eq=False)
class ClothMesh:
    """The canonical flat shirt mesh and everything derived from it that never changes.

    rest: (N, 2) rest xy; tris: (T, 3) counter-clockwise in the rest frame;
    edges: (E, 2) stretch edges; cons_*: all distance constraints (stretch, shear, bend);
    geodesic: (N, N) rest distances along the mesh graph, the long-range tether lengths;
    gather: (C, N) sparse, row c gives x_i - x_j of constraint c (faster than fancy indexing);
    landmarks: name -> node index.
    """

    rest: np.ndarray
    tris: np.ndarray
    edges: np.ndarray
    cons_i: np.ndarray
    cons_j: np.ndarray
    cons_rest: np.ndarray
    cons_k_ext: np.ndarray
    cons_k_comp: np.ndarray
    n_stretch: int
    n_shear: int
    degree: np.ndarray
    geodesic: np.ndarray
    gather: sparse.csr_matrix
    tri_to_node: sparse.csr_matrix
    sample_tri: np.ndarray
    sample_bary: sparse.csr_matrix
    landmarks: dict

    @property
    def n_nodes(self) -> int:
        return len(self.rest)


def _dist_to_polygon(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.clip(((p[:, None, :] - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    q = a + t[..., None] * ab
    return np.linalg.norm(p[:, None, :] - q, axis=-1).min(axis=1)


def _sample_pattern(m: int) -> np.ndarray:
    """Barycentric (u, v) of the centroids of the m*m sub-triangles of a triangle: an even,
    duplicate-free sampling pattern (neighbouring triangles share no samples)."""
    out = []
    for i in range(m):
        for j in range(m - i):
            out.append(((i + 1 / 3) / m, (j + 1 / 3) / m))
            if i + j <= m - 2:
                out.append(((i + 2 / 3) / m, (j + 2 / 3) / m))
    return np.asarray(out)


@lru_cache(maxsize=4)
def build_mesh(
    spacing: float = 0.025, params: ClothParams | None = None, sample_spacing: float = 0.005
) -> ClothMesh:
    """Triangulate the outline (cached: every shirt shares one mesh)."""
    p = params or ClothParams()
    poly = np.asarray(TSHIRT_OUTLINE, dtype=np.float64)
    h = spacing
    bnd = []
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / h)))
        bnd.append(a + (np.arange(n) / n)[:, None] * (b - a))
    boundary = np.concatenate(bnd)
    # A grid aligned with the body's sides and hem, minus points too close to the outline.
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    x_side, y_hem = poly[0, 0], poly[0, 1]
    x0 = x_side - h * np.ceil((x_side - lo[0]) / h)
    xs = np.arange(x0, hi[0] + 1e-9, h)
    ys = np.arange(y_hem, hi[1] + 1e-9, h)
    grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    grid = grid[polygon_contains(poly, grid) & (_dist_to_polygon(grid, poly) > 0.5 * h)]
    pts = np.concatenate([boundary, grid])
    tris = Delaunay(pts).simplices
    tris = tris[polygon_contains(poly, pts[tris].mean(axis=1))]
    used, tris = np.unique(tris, return_inverse=True)
    tris = tris.reshape(-1, 3)
    rest = pts[used]
    e1, e2 = rest[tris[:, 1]] - rest[tris[:, 0]], rest[tris[:, 2]] - rest[tris[:, 0]]
    signed = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    tris[signed < 0] = tris[signed < 0][:, [0, 2, 1]]
    areas = 0.5 * np.abs(signed)
    n = len(rest)

    # Stretch: unique triangle edges. Shear: the two vertices opposite each interior edge.
    half = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    opp = np.concatenate([tris[:, 2], tris[:, 0], tris[:, 1]])
    key = np.sort(half, axis=1)
    edges, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    first = np.searchsorted(inv[order], np.arange(len(edges)))
    interior = np.flatnonzero(counts == 2)
    shear = np.sort(np.stack([opp[order[first[interior]]], opp[order[first[interior] + 1]]], axis=1), axis=1)
    # Bend: i - m - k with a nearly straight angle at m (resists folding, not stretching).
    nbrs: list[list[int]] = [[] for _ in range(n)]
    for a, b in edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    bend = set()
    for m in range(n):
        nb = np.asarray(nbrs[m])
        d = rest[nb] - rest[m]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        cos = d @ d.T
        ii, kk = np.nonzero(np.triu(cos < -0.87, 1))
        for i, k in zip(nb[ii], nb[kk], strict=True):
            bend.add((min(i, k), max(i, k)))
    edge_set = {(int(a), int(b)) for a, b in edges}
    shear = np.unique(shear, axis=0)
    shear = shear[np.array([(int(a), int(b)) not in edge_set for a, b in shear], dtype=bool)].reshape(-1, 2)
    have = edge_set | {(int(a), int(b)) for a, b in shear}
    bend_arr = np.asarray(sorted(b for b in bend if b not in have), dtype=np.int64).reshape(-1, 2)
    cons = np.concatenate([edges, shear, bend_arr])
    kinds = np.repeat([0, 1, 2], [len(edges), len(shear), len(bend_arr)])
    k_ext = np.array([p.k_stretch[0], p.k_shear[0], p.k_bend[0]])[kinds]
    k_comp = np.array([p.k_stretch[1], p.k_shear[1], p.k_bend[1]])[kinds]
    cons_rest = np.linalg.norm(rest[cons[:, 0]] - rest[cons[:, 1]], axis=1)
    degree = np.bincount(edges.ravel(), minlength=n).astype(np.float64)

    # Tether lengths: shortest paths over stretch + shear edges (close to in-plane distance).
    g_edges = np.concatenate([edges, shear])
    w = np.linalg.norm(rest[g_edges[:, 0]] - rest[g_edges[:, 1]], axis=1)
    graph = sparse.coo_matrix((w, (g_edges[:, 0], g_edges[:, 1])), shape=(n, n)).tocsr()
    geodesic = csgraph.dijkstra(graph, directed=False)

    # Triangle -> node averaging weights (lumped by area), for drag.
    rows = tris.ravel()
    cols = np.repeat(np.arange(len(tris)), 3)
    vals = np.repeat(areas / 3.0, 3)
    node_area = np.bincount(rows, weights=vals, minlength=n)
    tri_to_node = sparse.csr_matrix((vals / node_area[rows], (rows, cols)), shape=(n, len(tris)))

    # Render samples: sub-triangle centroids, about sample_spacing apart.
    st, sb = [], []
    for t, area in enumerate(areas):
        uv = _sample_pattern(max(1, int(round(np.sqrt(area) / sample_spacing))))
        st.append(np.full(len(uv), t))
        sb.append(np.column_stack([1.0 - uv.sum(axis=1), uv]))
    sample_tri = np.concatenate(st)
    bary = np.concatenate(sb)
    m_rows = np.repeat(np.arange(len(sample_tri)), 3)
    sample_bary = sparse.csr_matrix(
        (bary.ravel(), (m_rows, tris[sample_tri].ravel())), shape=(len(sample_tri), n)
    )

    for arr in (rest, tris, edges, cons, cons_rest, k_ext, k_comp, degree, geodesic, sample_tri):
        arr.setflags(write=False)  # shared by every shirt
    lm = {
        name: int(np.argmin(np.linalg.norm(rest - np.asarray(xy), axis=1))) for name, xy in LANDMARKS.items()
    }
    return ClothMesh(
        rest=rest,
        tris=tris,
        edges=edges,
        cons_i=cons[:, 0],
        cons_j=cons[:, 1],
        cons_rest=cons_rest,
        cons_k_ext=k_ext,
        cons_k_comp=k_comp,
        n_stretch=len(edges),
        n_shear=len(shear),
        degree=degree,
        geodesic=geodesic,
        tri_to_node=tri_to_node,
        gather=sparse.csr_matrix(
            (
                np.r_[np.ones(len(cons)), -np.ones(len(cons))],
                (np.r_[np.arange(len(cons)), np.arange(len(cons))], np.r_[cons[:, 0], cons[:, 1]]),
            ),
            shape=(len(cons), n),
        ),
        sample_tri=sample_tri,
        sample_bary=sample_bary,
        landmarks=lm,
    )


def _min_jerk(s: np.ndarray | float) -> np.ndarray | float:
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def _ease(kind: str, s: float) -> float:
    if kind == "in":
        return s * s
    if kind == "out":
        return 1.0 - (1.0 - s) * (1.0 - s)
    return _min_jerk(s)


@dataclass(frozen=True)
class _Phase:
    """One segment of a gripper trajectory: both grippers move start -> end over duration."""

    duration: float
    start: np.ndarray  # (G, 3)
    end: np.ndarray  # (G, 3)
    damping: float | None = None
    drag: bool = True
    ease: str = "minjerk"  # "in": accelerate throughout and stop dead (the fling's whip)


class TShirt:
    """A T-shirt on the table (implements ``hardware.sim.base.SimObject``).

    State is node positions and velocities (float64) plus the generator that made the
    initial state; ``apply`` is a fling: grasp, lift, stretch, fling forward, lay down while
    pulling back, release, settle. Everything is deterministic given the seed and actions.
    """

    def __init__(
        self,
        task: TaskSpec,
        x: np.ndarray,
        v: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
        params: ClothParams | None = None,
    ):
        self.task = task
        self.params = params or ClothParams()
        self.mesh = build_mesh(self.params.spacing, self.params)
        if x.shape != (self.mesh.n_nodes, 3):
            raise ValueError(f"positions must have shape ({self.mesh.n_nodes}, 3), got {x.shape}")
        self.x = np.array(x, dtype=np.float64)
        self.v = np.zeros_like(self.x) if v is None else np.array(v, dtype=np.float64)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.sim_steps = 0
        self.trace: list[np.ndarray] | None = None  # a list records every step's positions

    # ----------------------------------------------------------------- construction
    @classmethod
    def flat(
        cls,
        task: TaskSpec,
        angle: float = 0.0,
        offset=(0.0, 0.0),
        seed: int = 0,
        params: ClothParams | None = None,
    ) -> TShirt:
        """A flat, unfolded shirt, rotated by ``angle`` about its centre and shifted by ``offset``."""
        p = params or ClothParams()
        mesh = build_mesh(p.spacing, p)
        xy = mesh.rest - mesh.rest.mean(axis=0)
        c, s = np.cos(angle), np.sin(angle)
        xy = xy @ np.array([[c, -s], [s, c]]).T + np.asarray(offset, dtype=np.float64)
        x = np.column_stack([xy, np.full(len(xy), p.thickness)])
        return cls(task, x, rng=np.random.default_rng(seed), params=p)

    @classmethod
    def random(
        cls,
        task: TaskSpec,
        seed: int,
        n_folds: int | None = None,
        drop: bool | None = None,
        params: ClothParams | None = None,
    ) -> TShirt:
        """A seeded crumpled shirt: flat at a random pose, 1-3 random folds, then either
        dropped from a random node held at a random height or randomly compressed, then settled."""
        rng = np.random.default_rng(seed)
        shirt = cls.flat(
            task,
            angle=rng.uniform(-np.pi, np.pi),
            offset=rng.uniform(-0.05, 0.05, 2),
            seed=seed,
            params=params,
        )
        shirt.rng = rng
        k = int(rng.integers(1, 4)) if n_folds is None else n_folds
        for _ in range(k):
            shirt._fold(rng)
        if drop if drop is not None else rng.random() < 0.6:
            shirt._drop(rng)
        else:
            shirt._compress(rng)
        shirt._keep_on_table()
        return shirt

    def _fold(self, rng: np.random.Generator) -> None:
        """Reflect the part of the cloth beyond a random line onto the rest (a flat fold)."""
        xy = self.x[:, :2]
        ang = rng.uniform(0, 2 * np.pi)
        nrm = np.array([np.cos(ang), np.sin(ang)])
        s = (xy - xy.mean(axis=0)) @ nrm
        c = np.quantile(s, rng.uniform(0.45, 0.8))
        side = s > c
        self.x[side, :2] -= 2.0 * (s[side] - c)[:, None] * nrm
        self.x[side, 2] = self.params.thickness + 0.004
        self.v[:] = 0.0
        self._simulate(
            [
                _Phase(
                    0.15, np.zeros((0, 3)), np.zeros((0, 3)), damping=self.params.settle_damping, drag=False
                )
            ],
            np.zeros(0, dtype=np.int64),
        )

    def _drop(self, rng: np.random.Generator) -> None:
        """Hold the cloth by one random node at a random height, swing it, let go."""
        node = int(rng.integers(self.mesh.n_nodes))
        p0 = self.x[node].copy()
        high = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08), rng.uniform(0.25, 0.5)])
        swing = high + np.array([*rng.uniform(-0.15, 0.15, 2), 0.0])
        g = np.array([node])
        self._simulate(
            [
                _Phase(0.5, p0[None], high[None]),
                _Phase(0.25, high[None], high[None]),
                _Phase(0.2, high[None], swing[None]),
            ],
            g,
        )
        self._settle(max_time=0.9)

    def _compress(self, rng: np.random.Generator) -> None:
        """Squeeze the cloth towards a random point and let it buckle into wrinkles."""
        xy = self.x[:, :2]
        c = xy.mean(axis=0) + rng.uniform(-0.05, 0.05, 2)
        f = rng.uniform(0.45, 0.7, 2)
        ang = rng.uniform(0, np.pi)
        r = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        loc = (xy - c) @ r
        loc *= f
        self.x[:, :2] = loc @ r.T + c + rng.normal(0.0, 0.004, (len(xy), 2))
        self.x[:, 2] = self.params.thickness + rng.uniform(0.0, 0.06, len(xy))
        self.v[:] = 0.0
        self._settle(max_time=0.9)

    # ----------------------------------------------------------------- physics
    def _simulate(self, phases: list[_Phase], grasped: np.ndarray) -> None:
        """Run gripper phases with ``grasped`` nodes pinned to the grippers (G grippers, G nodes)."""
        p = self.params
        m = self.mesh
        dt = p.dt
        n = m.n_nodes
        invm = np.ones(n)
        invm[grasped] = 0.0
        free = invm[:, None]
        wi, wj = invm[m.cons_i], invm[m.cons_j]
        wsum = wi + wj
        ai = np.divide(wi, wsum, out=np.zeros_like(wi), where=wsum > 0)
        aj = np.divide(wj, wsum, out=np.zeros_like(wj), where=wsum > 0)
        scale = p.omega / np.maximum(m.degree, 1.0)
        vals = np.concatenate([-ai * scale[m.cons_i], aj * scale[m.cons_j]])
        n_cons = len(m.cons_i)
        cols = np.concatenate([np.arange(n_cons), np.arange(n_cons)])
        scatter = sparse.csr_matrix((vals, (np.concatenate([m.cons_i, m.cons_j]), cols)), shape=(n, n_cons))
        gather = m.gather
        rest = m.cons_rest
        k_comp, k_gap = m.cons_k_comp, m.cons_k_ext - m.cons_k_comp
        # Long-range tethers: no node may be farther from a grasped node than along the cloth.
        tether_nodes = np.unique(grasped) if len(grasped) else None
        tether_len = m.geodesic[tether_nodes] if tether_nodes is not None else None
        t0, t1, t2 = m.tris[:, 0], m.tris[:, 1], m.tris[:, 2]
        lo_xy = np.asarray(TABLE.lo[:2]) + 0.01
        hi_xy = np.asarray(TABLE.hi[:2]) - 0.01
        x, v = self.x, self.v
        for ph in phases:
            steps = max(1, int(round(ph.duration / dt)))
            damp = p.damping if ph.damping is None else ph.damping
            prev = ph.start
            for s in range(1, steps + 1):
                v_ref = 0.0
                if len(grasped):
                    target = ph.start + (ph.end - ph.start) * _ease(ph.ease, s / steps)
                    v_ref = (target - prev).mean(axis=0) * (1.0 / dt)
                    prev = target
                v[:, 2] -= p.gravity * dt
                if ph.drag:
                    e1, e2 = x[t1] - x[t0], x[t2] - x[t0]
                    nrm = np.cross(e1, e2)
                    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
                    vt = (v[t0] + v[t1] + v[t2]) * (1.0 / 3.0)
                    vn = np.einsum("ij,ij->i", vt, nrm)
                    v -= m.tri_to_node @ (min(p.drag * dt, 0.9) * vn[:, None] * nrm)
                # Internal damping acts on motion relative to the grippers (a cloth carried
                # steadily keeps its velocity; its swing decays).
                v -= min(damp * dt, 1.0) * (v - v_ref)
                pred = x + v * dt
                pos = pred.copy()
                if len(grasped):
                    pos[grasped] = target
                for _ in range(p.iterations):
                    d = gather @ pos
                    length = np.sqrt(np.einsum("ij,ij->i", d, d))
                    length += 1e-12
                    err = length - rest
                    f = (k_comp + k_gap * (err > 0.0)) * err
                    f /= length
                    d *= f[:, None]
                    pos += scatter @ d
                    if tether_nodes is not None:
                        dg = pos[None, :, :] - pos[tether_nodes][:, None, :]
                        dist = np.sqrt(np.einsum("gij,gij->gi", dg, dg))
                        dist += 1e-12
                        over = np.maximum(dist - tether_len, 0.0)
                        over /= dist
                        pos -= np.einsum("gi,gij->ij", over, dg) * free
                    np.maximum(pos[:, 2], p.thickness, out=pos[:, 2])
                # Coulomb friction on the table: the normal push bounds the tangential correction.
                push = np.maximum(p.thickness - pred[:, 2], 0.0)
                contact = pos[:, 2] <= p.thickness + 1e-6
                if contact.any():
                    dxy = pos[contact, :2] - x[contact, :2]
                    slide = np.sqrt(np.einsum("ij,ij->i", dxy, dxy)) + 1e-12
                    keep = np.maximum(0.0, 1.0 - p.friction * (push[contact] + 1e-4 * dt) / slide)
                    pos[contact, :2] = x[contact, :2] + dxy * keep[:, None]
                np.clip(pos[:, :2], lo_xy, hi_xy, out=pos[:, :2])
                v[:] = (pos - x) * (1.0 / dt)
                x[:] = pos
                self.sim_steps += 1
                if self.trace is not None:
                    self.trace.append(x.copy())

    def _settle(self, max_time: float = 0.8, min_time: float = 0.2, tol: float = 0.01) -> None:
        """Let go and damp until everything is (nearly) still."""
        p = self.params
        none = np.zeros((0, 3))
        chunk = 0.1
        t = 0.0
        while t < max_time - 1e-9:
            self._simulate(
                [_Phase(chunk, none, none, damping=p.settle_damping, drag=False)], np.zeros(0, dtype=np.int64)
            )
            t += chunk
            if t >= min_time and np.abs(self.v).max() < tol:
                break
        self.v[:] = 0.0

    def _keep_on_table(self) -> None:
        lo = np.asarray(TABLE.lo[:2]) + 0.01
        hi = np.asarray(TABLE.hi[:2]) - 0.01
        np.clip(self.x[:, :2], lo, hi, out=self.x[:, :2])
        np.maximum(self.x[:, 2], self.params.thickness, out=self.x[:, 2])

    # ----------------------------------------------------------------- the primitive
    def nearest_node(self, point: np.ndarray, reach: float | None = None) -> int | None:
        """The node a gripper closing at ``point`` pinches: the nearest (in 3-D) of the nodes
        within ``reach`` (default ``params.grasp_reach``) of it in xy; None if there is none
        (the gripper closes on bare table)."""
        reach = self.params.grasp_reach if reach is None else reach
        d = self.x - np.asarray(point, dtype=np.float64)
        d2 = np.einsum("ij,ij->i", d, d)
        within = np.einsum("ij,ij->i", d[:, :2], d[:, :2]) <= reach * reach
        if not within.any():
            return None
        return int(np.flatnonzero(within)[np.argmin(d2[within])])

    def fling_plan(self, action: Action) -> dict:
        """Where the fling of ``action`` would grasp and carry the cloth, without moving it.

        Returns ``grasped_nodes`` (left, right; None for a gripper on bare table), ``width``
        (m, the pair's rest distance capped at ``max_grasp_distance``), ``y0`` (m, where the
        stretched pair hangs before the throw: chosen so the shirt lands centred, from how far
        it hangs) and ``waypoints``: name -> (2, 3) gripper positions, left first, of
        grasp -> lift -> ready -> throw -> lay (the grippers open at lay)."""
        if action.primitive is not PrimitiveKind.FLING:
            raise ValueError(f"a T-shirt only supports 'fling', got '{action.primitive.value}'")
        prm, cp = self.task.params, self.params
        pts = np.asarray(action.points, dtype=np.float64)
        gl, gr = self.nearest_node(pts[0]), self.nearest_node(pts[1])
        plan = {"grasped_nodes": [gl, gr], "width": 0.0, "y0": None, "waypoints": {}}
        if gl is None and gr is None:
            return plan
        a, b = (gl, gr) if gl is not None and gr is not None else (gl if gl is not None else gr,) * 2
        geo = self.mesh.geodesic
        width = float(min(np.linalg.norm(self.mesh.rest[a] - self.mesh.rest[b]), prm.max_grasp_distance))
        hang = float(min(np.minimum(geo[a], geo[b]).max(), prm.lift_height))
        y0 = float(np.clip(-0.5 * hang - (prm.fling_distance - prm.lay_distance), -0.45, 0.0))
        z_top = prm.lift_height
        grasp = np.stack([self.x[a], self.x[b]])
        lift = grasp.copy()
        lift[:, 2] = z_top
        ready = np.array([[-0.5 * width, y0, z_top], [0.5 * width, y0, z_top]])
        throw = ready + np.array([0.0, prm.fling_distance, cp.fling_rise])
        lay = ready + np.array([0.0, prm.fling_distance - prm.lay_distance, 0.0])
        lay[:, 2] = cp.release_height
        plan.update(
            width=width,
            y0=y0,
            waypoints={"grasp": grasp, "lift": lift, "ready": ready, "throw": throw, "lay": lay},
        )
        return plan

    def apply(self, action: Action) -> dict:
        """Fling: grasp near both points, lift, stretch to the pair's rest distance (capped at
        ``max_grasp_distance``), fling forward (+y), lay down while pulling back, release, settle.

        A gripper that closes on bare table holds nothing; with one node held the cloth is
        flung from it alone (both grippers' paths averaged), with none nothing moves."""
        plan = self.fling_plan(action)
        gl, gr = plan["grasped_nodes"]
        pts = np.asarray(action.points, dtype=np.float64)
        info = {
            "grasped_nodes": [gl, gr],
            "grasp_error_m": [
                None if g is None else float(np.linalg.norm(self.x[g] - p))
                for g, p in zip((gl, gr), pts, strict=True)
            ],
            "grasp_width_m": plan["width"],
            "sim_steps": 0,
        }
        if not plan["waypoints"]:
            return info
        wp = plan["waypoints"]
        path = [wp[k] for k in ("grasp", "lift", "ready", "throw", "lay")]
        if gl is None or gr is None or gl == gr:
            grasped = np.array([gl if gl is not None else gr])
            path = [w.mean(axis=0, keepdims=True) for w in path]
        else:
            grasped = np.array([gl, gr])
        cp = self.params
        # The real arms move slowly before the fling; time is compressed here and the
        # cloth's swing damped instead, so the fling starts from a still, hanging cloth.
        phases = [
            _Phase(0.35, path[0], path[1], damping=3.0),
            _Phase(0.5, path[1], path[2], damping=4.0),
            _Phase(0.3, path[2], path[2], damping=8.0),
            _Phase(cp.fling_time, path[2], path[3], ease="in"),
            _Phase(cp.lay_time, path[3], path[4]),
        ]
        steps0 = self.sim_steps
        self._simulate(phases, grasped)
        self._settle()
        self._keep_on_table()
        info["sim_steps"] = int(self.sim_steps - steps0)
        return info

    # ----------------------------------------------------------------- SimObject surface
    def clone(self) -> TShirt:
        c = TShirt.__new__(TShirt)
        c.__dict__.update(self.__dict__)
        c.x = self.x.copy()
        c.v = self.v.copy()
        c.rng = copy.deepcopy(self.rng)
        c.trace = None
        return c

    def object_points(self) -> np.ndarray:
        """Node positions (N, 3) float32: what the metrics score."""
        return self.x.astype(np.float32)

    def landmark(self, name: str) -> int:
        """Mesh node of a named landmark (see ``LANDMARKS``)."""
        try:
            return self.mesh.landmarks[name]
        except KeyError:
            raise ValueError(f"unknown landmark {name!r}; known: {', '.join(self.mesh.landmarks)}") from None

    def landmark_position(self, name: str) -> np.ndarray:
        return self.x[self.landmark(name)].copy()

    def triangle_normals(self) -> np.ndarray:
        t = self.mesh.tris
        nrm = np.cross(self.x[t[:, 1]] - self.x[t[:, 0]], self.x[t[:, 2]] - self.x[t[:, 0]])
        return nrm / (np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12)

    def surface_samples(self) -> tuple[np.ndarray, np.ndarray]:
        """Dense samples on the triangles (~5 mm apart) and their colours: blue outside,
        darker inside (a triangle seen from below is the shirt's inside), shaded by slope."""
        pts = (self.mesh.sample_bary @ self.x).astype(np.float32)
        nz = self.triangle_normals()[self.mesh.sample_tri, 2]
        outside = np.array([40.0, 90.0, 210.0])
        inside = np.array([25.0, 55.0, 140.0])
        base = np.where((nz >= 0.0)[:, None], outside, inside)
        shade = 0.6 + 0.4 * np.abs(nz)
        cols = np.clip(base * shade[:, None], 0, 255).astype(np.uint8)
        return pts, cols

    def state_arrays(self) -> dict[str, np.ndarray]:
        st = self.rng.bit_generator.state
        words = []
        for key in ("state", "inc"):
            val = int(st["state"][key])
            words += [val & 0xFFFFFFFFFFFFFFFF, val >> 64]
        words += [int(st.get("has_uint32", 0)), int(st.get("uinteger", 0))]
        return {
            "positions": self.x.copy(),
            "velocities": self.v.copy(),
            "rng_state": np.array(words, dtype=np.uint64),
            "sim_steps": np.array([self.sim_steps], dtype=np.int64),
        }
