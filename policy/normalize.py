"""Input normalisation of the method: voxel de-duplication, re-centring, task scale, fixed size.

The network only ever sees clouds and actions in a per-state frame: xy re-centred on
the cloud's xy bounding-box centre and everything divided by the task's ``xy_scale``
(z too, so the 3-D convolutions and rotations about z see undistorted geometry).
The frame keeps its offsets in float64 so that world -> normalised -> world returns
the original float32 coordinates bit for bit (exactly so when it does not rotate).
Optionally the frame also turns the cloud about z into a canonical yaw (its principal xy
axis along +x, the heavier tail forward), so a network need not learn every orientation
of an object whose target turns with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hardware.cloud import voxel_first_indices
from hardware.errors import InvalidCloudError
from hardware.tasks import TaskSpec


@dataclass(frozen=True)
class Frame:
    """The normalised frame of one state: ``norm = Rz(-yaw) (world - (cx, cy, 0)) / scale``.

    center: xy bounding-box centre of the cloud (m, world frame).
    scale: the task's xy_scale (m per normalised unit), applied to all three axes.
    yaw: rotation of the normalised frame's x axis from the world's (rad); 0 unless canonical.
    """

    center: tuple[float, float]
    scale: float
    yaw: float = 0.0

    def _offset(self) -> np.ndarray:
        return np.array([self.center[0], self.center[1], 0.0], dtype=np.float64)

    def _turn(self, pts: np.ndarray, angle: float) -> np.ndarray:
        c, s = np.cos(angle), np.sin(angle)
        out = pts.copy()
        out[..., 0] = c * pts[..., 0] - s * pts[..., 1]
        out[..., 1] = s * pts[..., 0] + c * pts[..., 1]
        return out

    def to_norm(self, world: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> normalised float64 (keep float64 for an exact round trip)."""
        d = np.asarray(world, dtype=np.float64) - self._offset()
        return (self._turn(d, -self.yaw) if self.yaw else d) / self.scale

    def to_world(self, norm: np.ndarray) -> np.ndarray:
        """Normalised points (..., 3) -> world float32 (m)."""
        d = np.asarray(norm, dtype=np.float64) * self.scale
        return ((self._turn(d, self.yaw) if self.yaw else d) + self._offset()).astype(np.float32)

    def centre_feature(self) -> np.ndarray:
        """The centre in units of the task scale, for models that condition on where the object is."""
        return np.array(self.center, dtype=np.float32) / np.float32(self.scale)


def voxel_dedup(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Keep the first point (in input order) of every occupied voxel of side ``voxel_size`` (m)."""
    pts = np.asarray(points)
    return pts[voxel_first_indices(pts, voxel_size)]


def canonical_yaw(xy: np.ndarray) -> float:
    """The angle (rad) of a cloud's principal xy axis, pointed along its heavier tail (positive third
    moment), so that turning the cloud by minus this angle gives the same result however it lay.

    Near-isotropic clouds have no stable axis; any angle is then as good as another, and training
    sees those states in whatever yaw this returns, as it would under rotation augmentation.
    """
    d = np.asarray(xy, dtype=np.float64)
    d = d - d.mean(axis=0)
    sxx, syy, sxy = float(np.mean(d[:, 0] ** 2)), float(np.mean(d[:, 1] ** 2)), float(np.mean(d[:, 0] * d[:, 1]))
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    u = d @ np.array([np.cos(theta), np.sin(theta)])
    if float(np.mean(u ** 3)) < 0.0:
        theta += np.pi
    return float(np.arctan2(np.sin(theta), np.cos(theta)))


def fixed_count(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Exactly ``n`` points: a seeded subset without replacement, or all points padded with
    seeded repeats (so a small cloud is never distorted, only re-weighted)."""
    m = len(points)
    if m == 0:
        raise InvalidCloudError("cannot normalise an empty point cloud")
    if m >= n:
        idx = np.sort(rng.choice(m, size=n, replace=False))
    else:
        idx = np.concatenate([np.arange(m), np.sort(rng.choice(m, size=n - m, replace=True))])
    return points[idx]


@dataclass(frozen=True)
class Normalizer:
    """How raw world clouds become network inputs (stored in every checkpoint).

    voxel_size: de-duplication voxel (m), from the task.
    xy_scale: metres per normalised unit, from the task.
    n_points: fixed number of points per input cloud.
    canonical_yaw: turn each cloud (and its actions) into its canonical yaw (``canonical_yaw``), for
        tasks whose target turns with the object; a model choice (``ModelConfig.canonical_yaw``).
    """

    voxel_size: float
    xy_scale: float
    n_points: int = 3000
    canonical_yaw: bool = False

    @classmethod
    def for_task(cls, task: TaskSpec, n_points: int = 3000, canonical_yaw: bool = False) -> Normalizer:
        return cls(voxel_size=float(task.voxel_size), xy_scale=float(task.xy_scale), n_points=int(n_points),
                   canonical_yaw=bool(canonical_yaw))

    def dedup(self, points: np.ndarray) -> np.ndarray:
        return voxel_dedup(np.asarray(points, dtype=np.float32), self.voxel_size)

    def frame(self, points: np.ndarray) -> Frame:
        """The frame of a cloud: centre of its xy bounding box, the task's scale."""
        pts = np.asarray(points, dtype=np.float64)
        if len(pts) == 0:
            raise InvalidCloudError("cannot normalise an empty point cloud")
        lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
        c = (lo + hi) / 2
        yaw = canonical_yaw(pts[:, :2]) if self.canonical_yaw else 0.0
        return Frame((float(c[0]), float(c[1])), self.xy_scale, yaw)

    def prepare(self, points: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, Frame]:
        """World cloud (P, 3) -> (normalised float32 (n_points, 3), frame)."""
        pts = np.asarray(points, dtype=np.float32)
        frame = self.frame(pts)
        kept = self.dedup(pts)
        return frame.to_norm(fixed_count(kept, self.n_points, rng)).astype(np.float32), frame
