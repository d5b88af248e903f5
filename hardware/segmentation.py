"""Object segmentation: an unsegmented RGB-D frame → the task's object as a world-frame cloud.

``Open3DSegmenter`` (the default ``Segmenter``) works in five steps:

1. back-project the valid depth pixels to world points and crop them to the task's
   workspace (plus a margin smaller than the 3 cm the cell keeps clutter away from it);
2. remove the table plane with RANSAC (falling back to the cell's known table top when
   the fit is not the table), keeping in-plane points only if they have the object's
   colour (a flat T-shirt lies within millimetres of the table);
3. cluster what is left with DBSCAN on a voxel-downsampled copy, labels mapped back to
   every point;
4. choose the object by the task's ``ObjectPrior``: colour (an HSV box), size, height,
   and whether it may come in several parts (a pile of nuts in heaps);
5. drop outliers (3 sigma statistical removal, as in the method), testing only the points of rough
   depth-image patches where the object is large and smooth (a flattened T-shirt; decision 0096).

It never guesses: an empty frame, nothing like the object, the object (partly) off the
table or outside the workspace, or two objects give typed ``SegmentationError``s.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from hardware.cell import CellConfig, TableConfig
from hardware.cloud import PointCloud, RGBDFrame
from hardware.errors import (
    AmbiguousObjectError,
    ConfigError,
    EmptyFrameError,
    ObjectNotFoundError,
    ObjectOffTableError,
)
from hardware.tasks import TaskSpec, get_task


@dataclass(frozen=True)
class ObjectPrior:
    """What the task's object looks like, for choosing it among clusters.

    hue: allowed hue range in degrees (wraps through 360 when lo > hi); saturation, value:
    allowed ranges in [0, 1]. min_color_fraction: share of a cluster's points that must match.
    min_points: smallest cluster (points) worth considering; min_extent: the smallest xy
    extent (m) of a whole single-part object (clutter is smaller); max_height: the object's
    highest point above the table (m). multi_part: every matching cluster is part of the
    object (a pile in heaps); otherwise two matching clusters are an ambiguity.
    """

    name: str
    hue: tuple[float, float]
    saturation: tuple[float, float]
    value: tuple[float, float]
    min_color_fraction: float = 0.6
    min_points: int = 60
    min_extent: float = 0.0
    max_height: float = 0.15
    multi_part: bool = False

    def matches(self, colors: np.ndarray) -> np.ndarray:
        """Which colours (N, 3) uint8 RGB fall inside the prior's HSV box.

        8-bit colours are looked up in a table of all 2^24 answers (``colour_table``: built once per
        prior and process from ``matches_hsv`` itself, so the answers are the same; the lookup is ~10×
        faster than the HSV arithmetic on a frame's crop, issue 16); other inputs are computed."""
        arr = np.asarray(colors)
        if arr.dtype == np.uint8 and arr.ndim == 2 and arr.shape[1] == 3:
            rgb = arr.astype(np.int32)
            return colour_table(self)[(rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]]
        return self.matches_hsv(arr)

    def matches_hsv(self, colors: np.ndarray) -> np.ndarray:
        """``matches`` by the HSV arithmetic (what the table holds)."""
        c = np.asarray(colors, dtype=np.float32) / 255.0
        mx, mn = c.max(axis=1), c.min(axis=1)
        delta = mx - mn
        sat = np.where(mx > 0, delta / np.maximum(mx, 1e-6), 0.0)
        ok = ((sat >= self.saturation[0]) & (sat <= self.saturation[1]) & (mx >= self.value[0])
              & (mx <= self.value[1]) & (delta > 1e-3))
        # The hue only where value and saturation already match: most of a frame (the table, grey
        # clutter) fails those, and the hue's three branches are most of the cost (issue 16).
        idx = np.flatnonzero(ok)
        r, g, b, top, safe = c[idx, 0], c[idx, 1], c[idx, 2], mx[idx], np.maximum(delta[idx], 1e-6)
        h = np.where(top == r, ((g - b) / safe) % 6.0, np.where(top == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0))
        hue = (h * 60.0) % 360.0
        lo, hi = self.hue
        ok[idx] = (hue >= lo) & (hue <= hi) if lo <= hi else (hue >= lo) | (hue <= hi)
        return ok


_TABLES: dict[ObjectPrior, np.ndarray] = {}


def colour_table(prior: ObjectPrior) -> np.ndarray:
    """bool (2^24,): ``prior.matches_hsv`` of every 8-bit RGB colour, indexed r << 16 | g << 8 | b. 16 MB, built
    on first use (about a second: 256 slices of 65,536 colours) and kept for the process."""
    table = _TABLES.get(prior)
    if table is None:
        gb = np.arange(1 << 16, dtype=np.int32)
        rows = np.empty((1 << 16, 3), dtype=np.uint8)
        rows[:, 1], rows[:, 2] = gb >> 8, gb & 255
        table = np.empty(1 << 24, dtype=bool)
        for r in range(256):
            rows[:, 0] = r
            table[r << 16:(r + 1) << 16] = prior.matches_hsv(rows)
        _TABLES[prior] = table
    return table


# Priors of the simulated objects (and of the paper's: brown nuts, a red rope, a blue shirt).
PRIORS: dict[str, ObjectPrior] = {
    "granular": ObjectPrior("nuts", hue=(12.0, 45.0), saturation=(0.42, 0.80), value=(0.10, 0.88),
                            min_color_fraction=0.6, min_points=30, max_height=0.15, multi_part=True),
    "rope": ObjectPrior("rope", hue=(340.0, 15.0), saturation=(0.60, 1.0), value=(0.15, 1.0),
                        min_points=80, min_extent=0.15, max_height=0.08),
    "tshirt": ObjectPrior("T-shirt", hue=(205.0, 240.0), saturation=(0.55, 1.0), value=(0.12, 1.0),
                          min_points=200, min_extent=0.20, max_height=0.25),
}


@dataclass(frozen=True, eq=False)
class Segmentation:
    """A segmented object.

    cloud: the object's points (N, 3) float32, world frame, with colours.
    mask: bool (H, W), the frame's pixels that became those points.
    plane: the table plane (a, b, c, d) with a x + b y + c z + d = 0, unit normal up.
    clusters: how many clusters were found in the workspace; parts: how many became the object.
    timings_ms: per stage.
    """

    cloud: PointCloud
    mask: np.ndarray
    plane: tuple[float, float, float, float]
    clusters: int
    parts: int
    timings_ms: dict[str, float] = field(default_factory=dict)


@runtime_checkable
class Segmenter(Protocol):
    """Frame → the task's object. A learned segmenter can stand in for the default one."""

    def segment(self, frame: RGBDFrame) -> Segmentation: ...


def _o3d():
    import open3d as o3d  # ~1.2 s on first import: only when a segmenter runs

    return o3d


_NEIGHBOUR_CELLS = np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)], dtype=np.int64)


def near_any(q: np.ndarray, points: np.ndarray, radius: float) -> np.ndarray:
    """bool (len(q),): which 2-D points q have one of ``points`` (M, 2) closer than ``radius``.

    Only the points in a ``radius`` grid cell beside one of q's can be that close, and the k-d tree is
    built on those: few when q is a fringe outside the object (a spread T-shirt's 26 k points cost 5-10 ms
    a frame in a tree of them all, issue 16)."""
    from scipy.spatial import cKDTree

    if not len(q) or not len(points):
        return np.zeros(len(q), dtype=bool)
    cells = np.floor(q / radius).astype(np.int64)
    own = np.floor(points / radius).astype(np.int64)
    lo = np.minimum(cells.min(axis=0), own.min(axis=0)) - 1
    width = max(int(cells[:, 1].max()), int(own[:, 1].max())) - int(lo[1]) + 2
    around = np.unique(((cells[:, None, :] + _NEIGHBOUR_CELLS[None] - lo) * (width, 1)).sum(axis=2))
    close = points[np.isin(((own - lo) * (width, 1)).sum(axis=1), around)]
    if not len(close):
        return np.zeros(len(q), dtype=bool)
    return cKDTree(close).query(q, k=1, distance_upper_bound=radius)[0] < radius


def _o3d_cloud(o3d, points: np.ndarray):
    """An open3d cloud of (N, 3) points. Converted to contiguous float64 first: open3d copies any other
    array element by element (14 ms for a flattened T-shirt's 26 k float32 points, against 0.1 ms)."""
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


ROUGH_SPACINGS = 3.0  # a depth step over this many pixel spacings to a neighbour makes a pixel rough
OUTLIER_SAMPLE = 1024  # points whose neighbour distances estimate the cloud's mean and deviation
TABLE_SHARE = 0.2  # the share of the workspace crop's points a plane must hold to be the table


class Open3DSegmenter:
    """The default segmenter (see the module docstring).

    task: whose workspace and object prior to use; table: the cell's table (default cell's).
    crop_margin: m added around the workspace in xy (keep below the 3 cm clutter gap).
    plane_threshold: RANSAC inlier distance (m); height_threshold: m above the plane that
    counts as "on top of the table" without the object's colour. cluster_voxel / cluster_eps
    / cluster_min_points: DBSCAN on the downsampled cloud. outlier_std: statistical outlier
    ratio (3 sigma); outlier_scope: "rough" tests the points of rough depth-image patches only (where
    that is under half of the object), "all" every point (open3d's statistical outlier removal). seed:
    fixes RANSAC's samples (bit-reproducible with one OpenMP thread; with several, a re-fit can differ in
    the last digits). The plane is fitted once per camera pose and reused.
    """

    def __init__(self, task: TaskSpec | str, table: TableConfig | CellConfig | None = None,
                 prior: ObjectPrior | None = None, *, crop_margin: float = 0.02, plane_threshold: float = 0.004,
                 height_threshold: float = 0.004, cluster_voxel: float = 0.01, cluster_eps: float = 0.025,
                 cluster_min_points: int = 4, outlier_neighbors: int = 20, outlier_std: float = 3.0,
                 outlier_scope: str = "rough", seed: int = 0):
        self.task = get_task(task) if isinstance(task, str) else task
        if isinstance(table, CellConfig):
            table = table.table
        self.table = table or TableConfig()
        self.prior = prior or PRIORS[self.task.name]
        self.crop_margin = crop_margin
        self.plane_threshold = plane_threshold
        self.height_threshold = height_threshold
        self.cluster_voxel = cluster_voxel
        self.cluster_eps = cluster_eps
        self.cluster_min_points = cluster_min_points
        self.outlier_neighbors = outlier_neighbors
        self.outlier_std = outlier_std
        if outlier_scope not in ("rough", "all"):
            raise ConfigError(f"outlier_scope must be 'rough' or 'all', not {outlier_scope!r}")
        self.outlier_scope = outlier_scope
        self.seed = seed
        self._planes: dict = {}  # (intrinsics, camera pose) -> the table plane fitted there

    # -- the pipeline -----------------------------------------------------------------------
    def segment(self, frame: RGBDFrame) -> Segmentation:
        o3d = _o3d()
        timings: dict[str, float] = {}
        t = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal t
            now = time.perf_counter()
            timings[name] = (now - t) * 1e3
            t = now

        h, w = frame.depth.shape
        # float32 throughout the per-pixel work: half the memory traffic of float64, and still far below a
        # millimetre at a few metres (issue 16).
        depth = np.asarray(frame.depth, dtype=np.float32)
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(depth) & (depth > 0.05) & (depth < 10.0)
        if not valid.any():
            raise EmptyFrameError("the frame has no valid depth: is the camera covered or disconnected?")
        pix = np.flatnonzero(valid.ravel())
        d = depth.ravel()[pix]
        color = frame.color.reshape(-1, 3)
        top = self.table.top_z
        hx, hy = self.table.size[0] / 2, self.table.size[1] / 2
        # The crop box is convex, so a pixel's return lies in it exactly when its depth lies between where
        # its ray enters and leaves the box: two comparisons a pixel on the depth image, the entry and exit
        # depths computed once per camera pose; only the crop and the outside sample are projected.
        enter, leave = self._crop_depths(frame)
        crop = (d >= enter[pix]) & (d <= leave[pix])
        rays, origin = self._world_rays(frame), frame.camera_to_world[:3, 3].astype(np.float32)

        def world(sel: np.ndarray) -> np.ndarray:
            return rays[pix[sel]] * d[sel, None] + origin

        # Outside the crop only every 4th point is looked at (counts for the off-table checks).
        outside = np.flatnonzero(~crop)[::4]
        po, mo = world(outside), self.prior.matches(color[pix[outside]])
        over_o = (np.abs(po[:, 0]) <= hx) & (np.abs(po[:, 1]) <= hy) & (po[:, 2] > top - 0.03)
        self._outside = (po, mo, over_o)
        lap("crop")
        if not crop.any():
            self._raise_if_off()
            raise EmptyFrameError(f"no depth returns inside the workspace of task '{self.task.name}'")
        ci = np.flatnonzero(crop)
        C = color[pix[ci]]
        match = self.prior.matches(C)
        # World positions of the crop's points, filled in only where they are used (the points above the
        # table, from which every later step takes its subsets): the table's pixels, most of the crop,
        # are never projected while a kept plane holds (issue 16).
        P = np.empty((len(ci), 3), dtype=np.float32)

        # Table plane, checked against the cell's table; height above it per point. The table does not
        # move, so the plane is fitted (RANSAC) once per camera pose and reused while it still holds the
        # share of the crop's points a table needs; otherwise it is fitted again (issue 16: 20-27 ms a frame).
        # A point's height above a plane is linear in its depth along its pixel's ray, so with a kept
        # plane it is one multiply-add a point (the slope per pixel cached with the plane).
        key = (frame.intrinsics, frame.camera_to_world.tobytes())
        plane = self._planes.get(key)
        projected = False
        if plane is not None:
            slope, offset = self._height_along_rays(key, plane, rays, origin)
            height = d[ci] * slope[pix[ci]] + offset
            if not np.count_nonzero(np.abs(height) < self.plane_threshold) > TABLE_SHARE * len(ci):
                plane = None
        if plane is None:
            P[:] = world(ci)
            projected = True
            plane = self._table_plane(o3d, P, top)
            height = P @ np.asarray(plane[:3], dtype=np.float32) + np.float32(plane[3])
            if plane != (0.0, 0.0, 1.0, -top):  # only a fitted plane is worth keeping
                self._planes[key] = plane
        lap("plane")
        cand = (height > self.height_threshold) | (match & (height > -self.plane_threshold))
        if cand.sum() < self.prior.min_points:
            self._raise_if_off()
            raise EmptyFrameError(f"nothing stands on the table inside the workspace of task '{self.task.name}' "
                                  f"({int(cand.sum())} points above the table plane)")
        cidx = np.flatnonzero(cand)
        if not projected:
            P[cidx] = world(ci[cidx])
        labels = self._cluster(o3d, P[cidx])
        lap("cluster")

        # Choose the object among clusters by the prior.
        n_clusters = int(labels.max()) + 1 if len(labels) else 0
        stats = []
        for k in range(n_clusters):
            sel = cidx[labels == k]
            if len(sel) < self.prior.min_points:
                continue
            frac = float(match[sel].mean())
            xy = P[sel, :2]
            extent = float(np.max(xy.max(axis=0) - xy.min(axis=0)))
            stats.append((k, len(sel), frac, extent, float(height[sel].max())))
        objectish = [s for s in stats if s[2] >= self.prior.min_color_fraction and s[4] <= self.prior.max_height + 0.02]
        if not objectish:
            self._raise_if_off()
            best = max(stats, key=lambda s: s[2], default=None)
            why = "" if best is None else (
                f" (best colour match {best[2]:.0%}, needs {self.prior.min_color_fraction:.0%}; its top "
                f"{best[4] * 100:.1f} cm above the table, at most {(self.prior.max_height + 0.02) * 100:.1f} cm)")
            raise ObjectNotFoundError(
                f"{len(stats)} cluster(s) stand on the table in the workspace but none looks like the "
                f"{self.prior.name}{why}")
        if self.prior.multi_part:
            chosen = objectish
        else:
            objectish.sort(key=lambda s: -s[1])
            big = [s for s in objectish if s[1] >= max(self.prior.min_points, 0.2 * objectish[0][1])
                   and s[3] >= 0.5 * self.prior.min_extent]
            if len(big) > 1:
                desc = ", ".join(f"{s[1]} points / {s[3] * 100:.0f} cm across" for s in big[:4])
                raise AmbiguousObjectError(
                    f"{len(big)} separate clusters look like the {self.prior.name} ({desc}): "
                    "remove the extra object or segment by hand")
            chosen = big[:1] if big else objectish[:1]
        keep = np.zeros(len(P), dtype=bool)
        for s in chosen:
            keep[cidx[labels == s[0]]] = True
        # Inside the object's clusters, keep what has its colour or clearly stands above the
        # table: single noisy table pixels glued to the object's edge do not.
        keep &= match | (height > 2 * self.height_threshold)
        lap("choose")
        if self.outlier_std > 0 and keep.sum() > self.outlier_neighbors:
            ki = np.flatnonzero(keep)
            if self.outlier_scope == "all":
                kept = self._statistical_inliers(P[ki])
            else:
                kept = self._screened_inliers(P[ki], pix[ci[ki]], d[ci[ki]], (h, w), frame.intrinsics.fx)
            keep[ki[~kept]] = False
        lap("outliers")
        inside = P[keep]
        self._raise_if_off(inside=inside)
        mask = np.zeros(h * w, dtype=bool)
        mask[pix[ci[keep]]] = True
        cloud = PointCloud(inside, C[keep])
        lap("off_table")
        return Segmentation(cloud, mask.reshape(h, w), tuple(float(v) for v in plane), n_clusters, len(chosen),
                            timings)

    # -- helpers -------------------------------------------------------------------------------
    def _screened_inliers(self, Q: np.ndarray, flat_pix: np.ndarray, depth: np.ndarray, shape: tuple[int, int],
                          fx: float) -> np.ndarray:
        """Which of the object's points Q pass the statistical outlier rule (a point whose mean distance to
        its ``outlier_neighbors`` nearest points, itself included, exceeds the cloud's mean of that figure
        by ``outlier_std`` deviations is an outlier), applied only where an outlier can be: the points of
        rough depth-image patches (``_rough_points``). The mean and deviation come from an even sample of
        at most ``OUTLIER_SAMPLE`` points of the whole cloud. A cloud of at most 4 samples' worth of points
        (a rope, mostly edge), or one that would have half of its points tested (a pile, rough everywhere),
        has every point tested: screening would cost no less."""
        from scipy.spatial import cKDTree

        n, k = len(Q), min(self.outlier_neighbors, len(Q))
        if n <= 4 * OUTLIER_SAMPLE:
            return self._statistical_inliers(Q)
        sample = np.arange(0, n, -(-n // OUTLIER_SAMPLE))
        test = self._rough_points(flat_pix, depth, shape, fx)
        if len(test) + len(sample) >= n // 2:
            return self._statistical_inliers(Q)
        kept = np.ones(n, dtype=bool)
        if not len(test):
            return kept
        tree = cKDTree(Q, balanced_tree=False)  # built in 3 ms instead of 5.5 on 26 k points; queries +10 %
        ds = tree.query(Q[sample], k=k)[0].mean(axis=1)
        limit = ds.mean() + self.outlier_std * ds.std(ddof=1)
        dt = tree.query(Q[test], k=k)[0].mean(axis=1)
        kept[test[~(dt < limit)]] = False
        return kept

    def _statistical_inliers(self, Q: np.ndarray) -> np.ndarray:
        """open3d's statistical outlier removal on every point of Q: which of them it keeps."""
        _, inl = _o3d_cloud(_o3d(), Q).remove_statistical_outlier(nb_neighbors=min(self.outlier_neighbors, len(Q)),
                                                                  std_ratio=self.outlier_std)
        kept = np.zeros(len(Q), dtype=bool)
        kept[np.asarray(inl, dtype=np.int64)] = True
        return kept

    @staticmethod
    def _rough_points(flat_pix: np.ndarray, depth: np.ndarray, shape: tuple[int, int], fx: float) -> np.ndarray:
        """Indices of the points (pixels ``flat_pix`` of an (H, W) image, camera depths ``depth``) in rough
        patches: a pixel with one of its eight neighbours not an object point, or more than
        ``ROUGH_SPACINGS`` pixel spacings (depth / fx) nearer or farther, and the pixels beside it.

        A point with none of that lies on a smooth surface whose points are its nearest neighbours, and the
        outlier rule keeps it. Flying pixels at a depth edge, speckle, and floating blobs of up to 4 x 4
        points (larger ones pass the 20-neighbour rule anyway) all have such a neighbour or sit beside one."""
        h, w = shape
        r, c = np.divmod(flat_pix, w)
        r0, c0 = int(r.min()), int(c.min())
        rr, cc = r - r0 + 1, c - c0 + 1  # a one-pixel NaN border around the bounding box
        z = np.full((int(r.max()) - r0 + 3, int(c.max()) - c0 + 3), np.nan, dtype=np.float32)
        z[rr, cc] = depth
        tol = np.full_like(z, np.inf)
        tol[rr, cc] = ROUGH_SPACINGS * depth / fx
        H, W = z.shape[0] - 2, z.shape[1] - 2
        centre, ctol = z[1:-1, 1:-1], tol[1:-1, 1:-1]
        rough = np.zeros((H, W), dtype=bool)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr or dc:  # a NaN neighbour (no object point there) fails the comparison: rough
                    rough |= ~(np.abs(z[1 + dr:1 + dr + H, 1 + dc:1 + dc + W] - centre) <= ctol)
        grown = np.zeros((H + 2, W + 2), dtype=bool)  # padded like z: rough spread to the 3 x 3 around it
        for dr in (0, 1, 2):
            for dc in (0, 1, 2):
                grown[dr:dr + H, dc:dc + W] |= rough
        return np.flatnonzero(grown[rr, cc])

    def _table_plane(self, o3d, P: np.ndarray, top: float) -> tuple[float, float, float, float]:
        """RANSAC's plane if it is the table (horizontal, at the top's height), else the top."""
        known = (0.0, 0.0, 1.0, -top)
        if len(P) < 50:
            return known
        o3d.utility.random.seed(self.seed)
        sub = P[:: max(1, len(P) // 20000)]
        pc = _o3d_cloud(o3d, sub)
        model, inliers = pc.segment_plane(self.plane_threshold, 3, 200)
        a, b, c, d = (float(v) for v in model)
        n = np.sqrt(a * a + b * b + c * c)
        a, b, c, d = a / n, b / n, c / n, d / n
        if c < 0:
            a, b, c, d = -a, -b, -c, -d
        # The table: nearly horizontal, within 1 cm of the known top, holding a good share.
        if c > 0.995 and abs(-d / c - top) < 0.01 and len(inliers) > TABLE_SHARE * len(sub):
            return (a, b, c, d)
        return known

    def _cluster(self, o3d, Q: np.ndarray) -> np.ndarray:
        """DBSCAN labels (-1 = noise) for every point of Q, computed on its voxel centroids."""
        v = self.cluster_voxel
        keys = np.floor(Q / v).astype(np.int64)
        keys -= keys.min(axis=0)
        span = keys.max(axis=0) + 1
        # One int64 per voxel: a 1-D unique is ~10x faster than np.unique(axis=0) on rows (issue 16).
        flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
        _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
        inverse = inverse.ravel()
        # Per-voxel sums by bincount: the same sums, in the same order, as np.add.at, ×30 faster (issue 16).
        cent = np.stack([np.bincount(inverse, weights=Q[:, j], minlength=len(counts)) for j in range(3)], axis=1)
        cent /= counts[:, None]
        pc = _o3d_cloud(o3d, cent)
        vox_labels = np.asarray(pc.cluster_dbscan(eps=self.cluster_eps, min_points=self.cluster_min_points))
        return vox_labels[inverse]

    def crop_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The world box (lo, hi) whose returns are segmented: the workspace plus the margin in xy, from
        2 cm below the table top to 5 cm above the highest of the workspace and the object."""
        ws, m, top = self.task.workspace, self.crop_margin, self.table.top_z
        lo = np.array([ws.lo[0] - m, ws.lo[1] - m, top - 0.02])
        hi = np.array([ws.hi[0] + m, ws.hi[1] + m, top + max(ws.hi[2], self.prior.max_height) + 0.05])
        return lo, hi

    def _crop_depths(self, frame: RGBDFrame) -> tuple[np.ndarray, np.ndarray]:
        """Per pixel (H*W,), the depths at which its ray enters and leaves the crop box (slab method;
        enter > leave where it misses), cached per camera pose."""
        key = (frame.intrinsics, frame.camera_to_world.tobytes(), self.task.name, self.crop_margin)
        if getattr(self, "_crop_key", None) != key:
            rays = self._world_rays(frame).astype(np.float64)
            origin = frame.camera_to_world[:3, 3]
            lo, hi = self.crop_box()
            with np.errstate(divide="ignore", invalid="ignore"):
                a, b = (lo - origin) / rays, (hi - origin) / rays
            near, far = np.minimum(a, b), np.maximum(a, b)
            # A ray parallel to a slab: inside it for every depth, or for none.
            parallel = rays == 0
            inside = (origin >= lo) & (origin <= hi)
            near = np.where(parallel, np.where(inside, -np.inf, np.inf), near)
            far = np.where(parallel, np.where(inside, np.inf, -np.inf), far)
            self._crop_cache = (near.max(axis=1).astype(np.float32), far.min(axis=1).astype(np.float32))
            self._crop_key = key
        return self._crop_cache

    def _height_along_rays(self, key, plane, rays: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.float32]:
        """(per pixel the height gained per metre of depth along its ray, the camera's own height) above
        ``plane``, cached per camera pose and plane: height = depth * slope + offset."""
        if getattr(self, "_slope_key", None) != (key, plane):
            n = np.asarray(plane[:3], dtype=np.float32)
            self._slope_cache = (rays @ n, np.float32(origin @ n + plane[3]))
            self._slope_key = (key, plane)
        return self._slope_cache

    def _world_rays(self, frame: RGBDFrame) -> np.ndarray:
        """Unit-depth pixel rays (H*W, 3) rotated into the world frame, cached per camera."""
        key = (frame.intrinsics, frame.camera_to_world.tobytes())
        if getattr(self, "_rays_key", None) != key:
            rays = frame.pixel_rays().reshape(-1, 3)
            self._rays_cache = np.einsum("ij,kj->ik", rays, frame.camera_to_world[:3, :3]).astype(np.float32)
            self._rays_key = key
        return self._rays_cache

    def _raise_if_off(self, inside: np.ndarray | None = None) -> None:
        """Object-coloured matter off the table (beyond its edge or below its top), or an
        object-sized one on the table but outside the workspace, is a typed error. Works on the
        every-4th-point sample of what lies outside the crop."""
        po, mo, over_o = self._outside
        need = max(self.prior.min_points // 4, 5)
        off = mo & ~over_o
        if off.sum() >= need:
            c = po[off].mean(axis=0)
            raise ObjectOffTableError(
                f"{self.prior.name}-coloured matter lies off the table around "
                f"({c[0]:+.2f}, {c[1]:+.2f}, {c[2]:+.2f}) m: put the object back on the table")
        on = mo & over_o
        if on.sum() < need:
            return
        q = po[on]
        if inside is not None and len(inside):
            # Matter continuing the chosen object across the crop edge: it sticks out.
            near = near_any(q[:, :2], inside[:, :2], 0.015)
            if 4 * near.sum() >= max(self.prior.min_points // 2, 0.03 * len(inside)):
                raise ObjectOffTableError(
                    f"the {self.prior.name} extends beyond the workspace of task '{self.task.name}' "
                    f"(about {4 * int(near.sum())} points just outside it): move it back in")
            return
        if self.prior.min_extent <= 0:
            return
        # Object-sized clusters of object colour on the table outside the workspace (clutter of
        # the same colour is smaller than the object).
        o3d = _o3d()
        pc = _o3d_cloud(o3d, q)
        labels = np.asarray(pc.cluster_dbscan(eps=0.03, min_points=3))
        for k in range(int(labels.max()) + 1 if len(labels) else 0):
            part = q[labels == k]
            extent = float(np.max(part[:, :2].max(axis=0) - part[:, :2].min(axis=0)))
            if len(part) >= need and extent >= self.prior.min_extent:
                c = part.mean(axis=0)
                raise ObjectOffTableError(
                    f"a {self.prior.name}-like object ({extent * 100:.0f} cm across) lies on the table outside "
                    f"the workspace of task '{self.task.name}' around ({c[0]:+.2f}, {c[1]:+.2f}) m")
