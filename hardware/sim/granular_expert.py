"""Scripted stand-in for the operator on the granular task: sweep stray nuts into the T.

A person looking at the pile picks a clump of nuts lying outside the letter T, puts the
board down behind it (on the side away from where the nuts should go) and sweeps it
into an under-filled part of the T. This expert does the same with privileged sim state:

1. sources: clumps of nuts outside the T, and over-full (stacked) parts of the T;
2. destinations: under-filled parts of the T (plus fixed anchor points along its spine);
3. every source x destination pair becomes a sweep whose end is set back so that the
   pushed heap, which lands in front of the board, comes to rest on the destination;
4. each sweep is scored by a cheap forecast of the IoU after it (the nuts in the board's
   path are moved into a heap-sized patch ahead of its end), at ~0.1 ms a candidate;
5. a0 is the best; the k auxiliary actions are the next best that differ from all chosen
   ones in where they start, where they end or which way they go.
"""

from __future__ import annotations

import numpy as np

from hardware.metrics import iou_of, occupancy
from hardware.sim.base import ExpertAnnotation, SimCell
from hardware.targets import LETTER_T, in_letter_t
from hardware.tasks import TaskSpec

_SOURCE_CELL = 0.03  # m, grid on which clumps of stray nuts are found
_DEST_CELL = 0.03  # m, grid on which under-filled parts of the T are found
_MAX_SOURCES = 8
_MAX_SPARE = 4
_MAX_DESTS = 6
_HEAP_DENSITY = 2.6e4  # nuts per m^2 of a pushed heap's footprint (from the simulator)
_BEHIND = 0.015  # m the board starts behind the last nut of a clump
_MIN_SWEEP = 0.04  # m, shorter sweeps do too little to be worth proposing
_DISTINCT = 0.03  # m, auxiliary sweeps start or end at least this far from each other
# Fixed destinations along the T's spine, so there is always somewhere to sweep to.
_ANCHORS = np.array([[x, 0.11] for x in (-0.11, -0.06, 0.0, 0.06, 0.11)]
                    + [[0.0, y] for y in (0.03, -0.03, -0.09)])


def _r2_pattern(n: int) -> np.ndarray:
    """n well-spread points in the unit square (the R2 low-discrepancy sequence): the
    forecast lays pushed nuts out evenly instead of drawing random positions."""
    g = 1.32471795724474602596
    k = np.arange(1, n + 1)[:, None]
    return (0.5 + k * np.array([1 / g, 1 / g**2])) % 1.0


class GranularExpert:
    """Proposes sweeps of stray nuts into the under-filled parts of the letter T."""

    def __init__(self, task: TaskSpec):
        self.task = task
        self.half_width = 0.5 * float(task.params.board_width)
        self.z = float(task.params.contact_height)
        frame = task.metric_frame
        self._frame = frame
        self._res = frame.resolution
        self._origin = np.asarray(frame.origin, dtype=np.float64)
        self._inv_cell = 1.0 / frame.cell
        self._target_occ = occupancy(np.asarray(task.target_points(), dtype=np.float64), frame, task.disc_radius)
        # Discs smaller than a cell paint only their own cell: the forecast then needs to
        # look only at the cells a sweep empties or fills.
        self._one_cell = task.disc_radius < frame.cell
        ws = task.workspace
        self._lo = np.asarray(ws.lo[:2], dtype=np.float64) + 1e-3
        self._hi = np.asarray(ws.hi[:2], dtype=np.float64) - 1e-3
        self._pattern = _r2_pattern(4096)
        self._want_flat = np.r_[self._target_occ.reshape(-1), False]  # per cell (+ off-frame slot)
        # The T's core: points at least 2 cm inside it, where a push straight in should end.
        g = np.mgrid[-0.15:0.1501:0.01, -0.15:0.1501:0.01].reshape(2, -1).T
        edge = np.concatenate([np.linspace(LETTER_T[q], LETTER_T[(q + 1) % len(LETTER_T)], 40)
                               for q in range(len(LETTER_T))])
        dist = np.min(np.hypot(g[:, None, 0] - edge[None, :, 0], g[:, None, 1] - edge[None, :, 1]), axis=1)
        self._core = g[in_letter_t(g) & (dist >= 0.02 - 1e-9)]

    # ------------------------------------------------------------------ public
    def annotate(self, cell: SimCell, k: int = 9, rng: np.random.Generator | None = None) -> ExpertAnnotation:
        """a0 and ``k`` auxiliary sweeps for the cell's current pile (privileged state).

        With ``rng`` the destination anchors are nudged by up to 1 cm, so repeated
        annotations of similar states do not all repeat the same few end points."""
        xy = np.asarray(cell.obj.object_points(), dtype=np.float64)[:, :2]
        cands = self._candidates(xy, rng)
        scores = self._forecast(xy, cands)
        order = np.argsort(-scores, kind="stable")
        chosen: list[int] = []
        for idx in order:
            if all(self._distinct(cands[idx], cands[c]) for c in chosen):
                chosen.append(int(idx))
            if len(chosen) == k + 1:
                break
        sweeps = [cands[c] for c in chosen]
        if len(sweeps) < k + 1:
            sweeps += self._fillers(sweeps, k + 1 - len(sweeps))
        actions = [self.task.make_action(self._points(s)) for s in sweeps]
        return ExpertAnnotation(a0=actions[0], auxiliary=tuple(actions[1:]))

    # ------------------------------------------------------------------ candidates
    def _candidates(self, xy: np.ndarray, rng) -> np.ndarray:
        """Sweeps (M, 2, 2): start and end xy for every source x destination pair."""
        inside = in_letter_t(xy)
        counts = self._cell_counts(xy)
        over = inside & (counts[self._cell_index(xy)] > 2)  # stacked inside the T: spare nuts
        sources = self._clumps(xy[~inside], _SOURCE_CELL, _MAX_SOURCES)
        spare = self._clumps(xy[over], _SOURCE_CELL, _MAX_SPARE)
        dests = self._deficits(xy)
        anchors = _ANCHORS
        if rng is not None:
            anchors = anchors + rng.uniform(-0.01, 0.01, anchors.shape)
        dests = np.concatenate([dests, anchors]) if len(dests) else anchors
        out = [np.zeros((0, 2, 2))]
        for src, members in sources + spare:
            out.append(self._sweeps(src, members, dests, xy))
        # Straight in: stray clumps pushed to the nearest part of the T's core (tidies
        # nuts that spilled just over an edge, which no far destination would pick).
        for src, members in sources:
            near = self._core[np.argmin(np.hypot(*(self._core - src).T))]
            out.append(self._sweeps(src, members, near[None], xy))
        cands = np.concatenate(out)
        if len(cands) == 0:  # nothing sensible found: push whatever is farthest out inwards
            cands = self._fallback(xy)[None]
        return cands

    def _sweeps(self, src, members, dests, xy) -> np.ndarray:
        """Sweeps from one clump to each of ``dests`` (D, 2), as (D', 2, 2): start behind
        the clump's last nut on the far side, end set back from the destination by half
        the heap the board will have gathered, so the heap comes to rest on it."""
        delta = dests - src
        dist = np.hypot(delta[:, 0], delta[:, 1])
        keep = dist >= 0.03
        if not keep.any():
            return np.zeros((0, 2, 2))
        dests, delta, dist = dests[keep], delta[keep], dist[keep]
        u = delta / dist[:, None]
        v = np.column_stack([-u[:, 1], u[:, 0]])
        rel = members - src
        along = rel @ u.T  # (members, D)
        across = np.abs(rel @ v.T)
        back = np.max(np.where(across < self.half_width, -along, 0.0), axis=0)
        start = src - u * (np.maximum(back, 0.0) + _BEHIND)[:, None]
        # Nuts the board would gather on the way, to size the heap at the end.
        a_all = xy @ u.T - np.einsum("ij,ij->i", start, u)
        b_all = np.abs(xy @ v.T - np.einsum("ij,ij->i", start, v))
        n_push = np.sum((b_all < self.half_width) & (a_all > 0) & (a_all < dist + back), axis=0)
        heap_len = n_push / (_HEAP_DENSITY * 2 * self.half_width)
        end = dests - u * np.minimum(0.5 * heap_len, 0.8 * dist)[:, None]
        start, end = np.clip(start, self._lo, self._hi), np.clip(end, self._lo, self._hi)
        ok = np.hypot(*(end - start).T) >= _MIN_SWEEP
        return np.stack([start[ok], end[ok]], axis=1)

    def _fallback(self, xy):
        """Push the farthest nut towards the middle of the T's bar (always a valid sweep)."""
        far = xy[np.argmax(np.hypot(*(xy - _ANCHORS[2]).T))]
        u = (_ANCHORS[2] - far) / max(float(np.hypot(*(_ANCHORS[2] - far))), 1e-9)
        start = np.clip(far - 0.02 * u, self._lo, self._hi)
        end = _ANCHORS[2] if np.hypot(*(_ANCHORS[2] - start)) >= _MIN_SWEEP else _ANCHORS[-1]
        return np.stack([start, end])

    def _clumps(self, pts: np.ndarray, cell: float, limit: int):
        """The densest clumps of ``pts``: (centroid, member points) for grid cells chosen
        greedily by count, each at least two cells from the ones before."""
        if len(pts) == 0:
            return []
        ij = np.floor(pts / cell).astype(np.int64)
        keys, inv, cnt = np.unique(ij, axis=0, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        out, taken = [], []
        for c in np.argsort(-cnt, kind="stable"):
            if cnt[c] < 3 or len(out) >= limit:
                break
            if any(np.abs(keys[c] - t).max() < 2 for t in taken):
                continue
            taken.append(keys[c])
            centre = pts[inv == c].mean(axis=0)
            members = pts[np.hypot(*(pts - centre).T) < 1.5 * cell]
            out.append((members.mean(axis=0), members))
        return out

    def _deficits(self, xy: np.ndarray) -> np.ndarray:
        """Centres of the T's most under-filled patches (target cells with no nut)."""
        occ = occupancy(xy, self._frame, self.task.disc_radius)
        iy, ix = np.nonzero(self._target_occ & ~occ)
        if len(iy) == 0:
            return np.zeros((0, 2))
        empty = self._frame.origin + (np.column_stack([ix, iy]) + 0.5) * self._frame.cell
        return np.array([c for c, _ in self._clumps(empty, _DEST_CELL, _MAX_DESTS)]).reshape(-1, 2)

    # ------------------------------------------------------------------ forecast
    def _forecast(self, xy: np.ndarray, cands: np.ndarray) -> np.ndarray:
        """Predicted IoU after each sweep: nuts in the board's path leave it and are laid
        out evenly over a heap-sized patch in front of the end point; a small bonus for
        the nuts brought into the T breaks ties between equally good sweeps."""
        base = self._cell_counts(xy)
        cidx = self._cell_index(xy)
        want = self._want_flat
        occ0 = occupancy(xy, self._frame, self.task.disc_radius)
        inter0 = float(np.logical_and(occ0, self._target_occ).sum())
        union0 = float(np.logical_or(occ0, self._target_occ).sum())
        start, end = cands[:, 0], cands[:, 1]
        delta = end - start
        length = np.hypot(delta[:, 0], delta[:, 1])
        u = delta / length[:, None]
        v = np.column_stack([-u[:, 1], u[:, 0]])
        a = u @ xy.T - np.einsum("ij,ij->i", start, u)[:, None]  # (M, N) along each sweep
        b = v @ xy.T - np.einsum("ij,ij->i", start, v)[:, None]
        hits = (np.abs(b) < self.half_width) & (a > -0.005) & (a < length[:, None] + 0.01)
        n_hits = hits.sum(axis=1)
        scores = np.full(len(cands), -np.inf)
        hw2 = 2 * self.half_width
        for m in np.flatnonzero(n_hits):
            n_hit = int(n_hits[m])
            removed = cidx[hits[m]]
            heap_len = max(0.02, n_hit / (_HEAP_DENSITY * hw2))
            pat = self._pattern[:n_hit]
            new = end[m] + (0.005 + pat[:, :1] * heap_len) * u[m] + (pat[:, 1:] - 0.5) * hw2 * v[m]
            added = self._cell_index(new)
            gained = float(want[added].sum() - want[removed].sum())
            if not self._one_cell:  # discs wider than a cell: score the whole grid
                rest = np.ones(len(xy), bool)
                rest[hits[m]] = False
                occ = occupancy(np.concatenate([xy[rest], new]), self._frame, self.task.disc_radius)
                scores[m] = iou_of(occ, self._target_occ) + 1e-4 * gained
                continue
            # One cell per nut: only the cells the sweep empties or fills change the IoU.
            keys, inv = np.unique(np.concatenate([removed, added]), return_inverse=True)
            change = np.bincount(inv, np.r_[np.full(n_hit, -1.0), np.ones(n_hit)], len(keys))
            flip = (base[keys] + change > 0).astype(np.int64) - (base[keys] > 0)
            flip[keys == self._res * self._res] = 0  # off the frame: not scored
            w = want[keys]
            scores[m] = (inter0 + flip[w].sum()) / max(union0 + flip[~w].sum(), 1.0) + 1e-4 * gained
        return scores

    def _cell_index(self, xy: np.ndarray) -> np.ndarray:
        """Flat metric-grid cell of each point; points off the frame go to a spare slot."""
        ij = np.floor((xy - self._origin) * self._inv_cell).astype(np.int64)
        ok = (ij >= 0).all(axis=1) & (ij < self._res).all(axis=1)
        return np.where(ok, ij[:, 1] * self._res + ij[:, 0], self._res * self._res)

    def _cell_counts(self, xy: np.ndarray) -> np.ndarray:
        return np.bincount(self._cell_index(xy), minlength=self._res * self._res + 1)

    # ------------------------------------------------------------------ selection
    @staticmethod
    def _distinct(p: np.ndarray, q: np.ndarray) -> bool:
        """Different enough to teach something new: the starts or the ends lie more than
        3 cm apart (another clump, another destination or another direction)."""
        return bool(max(np.hypot(*(p[0] - q[0])), np.hypot(*(p[1] - q[1]))) > _DISTINCT)

    def _fillers(self, chosen: list[np.ndarray], n: int) -> list[np.ndarray]:
        """When the pool holds fewer distinct sweeps than asked for (a nearly finished
        pile), turn the best one about its start, then shift it sideways, until there
        are enough different ones."""
        base = chosen[0]
        d = base[1] - base[0]
        side = np.array([-d[1], d[0]]) / max(float(np.hypot(*d)), 1e-9)
        variants = []
        for k in range(1, 18):
            ang = np.deg2rad(20.0 * ((k + 1) // 2) * (1 if k % 2 else -1))
            c, s = np.cos(ang), np.sin(ang)
            variants.append(np.stack([base[0], base[0] + d @ np.array([[c, s], [-s, c]])]))
        for k in range(1, 30):
            variants.append(base + side * 0.04 * ((k + 1) // 2) * (1 if k % 2 else -1))
        extra: list[np.ndarray] = []
        for new in variants:
            if len(extra) >= n:
                break
            new = np.clip(new, self._lo, self._hi)
            if np.hypot(*(new[1] - new[0])) < _MIN_SWEEP:
                continue
            if all(self._distinct(new, e) for e in chosen + extra):
                extra.append(new)
        while len(extra) < n:  # only for absurd k: repeat the best sweep
            extra.append(base.copy())
        return extra

    def _points(self, sweep: np.ndarray) -> np.ndarray:
        return np.column_stack([sweep, np.full(2, self.z)])
