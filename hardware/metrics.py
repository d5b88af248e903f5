"""Task metrics against a target: IoU and coverage on top-down occupancy, and EMD.

One implementation for the simulator, the annotator, the session store and the
evaluation reports. Points are painted as discs of the task's radius on the task's
100 x 100 top-down grid; EMD is the exact optimal-transport cost (POT's ``emd2``)
between up to 1000 sampled points a side, in metres of mean matched distance.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np
from scipy import ndimage

from hardware.errors import ConfigError
from hardware.geometry import Frame2D, rotate_xy
from hardware.tasks import TaskSpec


@dataclass(frozen=True)
class Metrics:
    """Scores of one state. iou and coverage in [0, 1] (coverage may exceed 1 for
    'area' coverage of an over-spread object); emd in metres (lower is better)."""

    iou: float
    coverage: float
    emd: float

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    def get(self, name: str) -> float:
        if name not in ("iou", "coverage", "emd"):
            raise ConfigError(f"unknown metric {name!r}; known: iou, coverage, emd")
        return float(getattr(self, name))


HIGHER_IS_BETTER = {"iou": True, "coverage": True, "emd": False}


@lru_cache(maxsize=32)
def _disc(radius_cells: float) -> np.ndarray:
    r = int(np.floor(radius_cells))
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    k = np.hypot(xx, yy) <= radius_cells + 1e-9
    k[r, r] = True
    return k


def occupancy(points: np.ndarray, frame: Frame2D, disc_radius: float) -> np.ndarray:
    """Boolean (R, R) grid, row = y index, col = x index: cells within ``disc_radius``
    of some point (a point always paints its own cell). Points off the frame paint nothing."""
    res = frame.resolution
    grid = np.zeros((res, res), dtype=bool)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, points.shape[-1] if np.ndim(points) else 3)
    if len(pts) == 0:
        return grid
    ij = np.floor((pts[:, :2] - frame.origin) / frame.cell).astype(np.int64)
    inside = (ij >= 0).all(axis=1) & (ij < res).all(axis=1)
    ij = ij[inside]
    grid[ij[:, 1], ij[:, 0]] = True
    kernel = _disc(disc_radius / frame.cell)
    if kernel.size > 1:
        grid = ndimage.binary_dilation(grid, structure=kernel)
    return grid


def iou_of(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    if union == 0:
        return 1.0
    return float(np.logical_and(a, b).sum() / union)


def emd(a: np.ndarray, b: np.ndarray, max_points: int = 1000, seed: int = 0) -> float:
    """Mean matched distance (m) of the exact optimal transport between point sets
    (uniform weights, Euclidean cost), each subsampled to at most ``max_points``."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        raise ValueError(f"EMD needs two non-empty point sets, got {len(a)} and {len(b)} points")
    # One generator per side with the same seed: equal-sized sets draw the same indices,
    # so a set against itself (or a shifted copy) keeps its correspondence.
    if len(a) > max_points:
        a = a[np.random.default_rng(seed).choice(len(a), max_points, replace=False)]
    if len(b) > max_points:
        b = b[np.random.default_rng(seed).choice(len(b), max_points, replace=False)]
    import ot  # deferred: POT imports torch, scipy.stats and networkx (~3 s), which IoU and coverage never need

    cost = ot.dist(a, b, metric="euclidean")
    wa = np.full(len(a), 1.0 / len(a))
    wb = np.full(len(b), 1.0 / len(b))
    return float(ot.emd2(wa, wb, cost, numItermax=1_000_000))


def aligned_targets(points: np.ndarray, target: np.ndarray, task: TaskSpec, rotation_tolerant: bool) -> list[np.ndarray]:
    """The target placements to compare against: moved to the state's centroid when the
    task's target floats, and rotated about its centre when rotation-tolerant."""
    tgt = np.asarray(target, dtype=np.float64)[:, :2]
    if task.align == "centroid" and len(points):
        tgt = tgt - tgt.mean(axis=0) + np.asarray(points, dtype=np.float64)[:, :2].mean(axis=0)
    angles = task.rotations if rotation_tolerant else (0.0,)
    centre = tgt.mean(axis=0)
    return [rotate_xy(tgt, a, centre) if a else tgt for a in angles]


def evaluate(
    points: np.ndarray,
    task: TaskSpec,
    target: np.ndarray | None = None,
    rotation_tolerant: bool = False,
    with_emd: bool = True,
    seed: int = 0,
) -> Metrics:
    """Score an object's points (N, 3) against the task's target (or ``target``).

    With ``rotation_tolerant`` IoU is the max and EMD the min over ``task.rotations``.
    ``with_emd=False`` skips the (slower) transport problem and reports NaN for EMD.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError("points contain NaN or infinite coordinates")
    tgt_pts = task.target_points() if target is None else np.asarray(target)
    if len(tgt_pts) == 0:
        raise ValueError(f"task '{task.name}' has an empty target")
    frame, r = task.metric_frame, task.disc_radius
    occ = occupancy(pts, frame, r)
    base_tgt_occ = occupancy(np.asarray(tgt_pts, dtype=np.float64), frame, r)
    best_iou, best_emd = 0.0, np.inf
    for tgt in aligned_targets(pts, tgt_pts, task, rotation_tolerant):
        tgt_occ = occupancy(tgt, frame, r)
        best_iou = max(best_iou, iou_of(occ, tgt_occ))
        if with_emd and len(pts):
            best_emd = min(best_emd, emd(pts[:, :2], tgt, seed=seed))
    # Coverage: against the primary (unrotated) placement of the target.
    tgt0 = aligned_targets(pts, tgt_pts, task, False)[0]
    tgt0_occ = occupancy(tgt0, frame, r)
    if task.coverage == "area":
        cov = float(occ.sum() / max(base_tgt_occ.sum(), 1))
    else:
        cov = float(np.logical_and(occ, tgt0_occ).sum() / max(tgt0_occ.sum(), 1))
    return Metrics(iou=float(best_iou), coverage=cov, emd=float(best_emd) if with_emd and len(pts) else float("nan"))


def primary_score(m: Metrics, task: TaskSpec) -> float:
    """The task's success metric as a 'higher is better' number."""
    v = m.get(task.success_metric)
    return v if HIGHER_IS_BETTER[task.success_metric] else -v
