"""Point clouds and RGB-D frames: the observation vocabulary of every step.

All coordinates are metres in the world frame (origin at the table-top centre,
z up) unless a field says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hardware.errors import InvalidCloudError


def _check_finite(name: str, arr: np.ndarray) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InvalidCloudError(f"{name} has a non-finite value {arr[idx]!r} at index {idx}")


def voxel_first_indices(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Sorted indices of the first point (in input order) of every occupied voxel of side ``voxel_size`` (m)."""
    pts = np.asarray(points)
    if len(pts) == 0 or voxel_size <= 0:
        return np.arange(len(pts))
    keys = np.floor(pts / voxel_size).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, first = np.unique(flat, return_index=True)
    return np.sort(first)


@dataclass(frozen=True, eq=False)
class PointCloud:
    """A set of 3-D points, optionally coloured.

    points: float32 (N, 3), metres, world frame.
    colors: uint8 (N, 3) RGB or None.
    """

    points: np.ndarray
    colors: np.ndarray | None = None

    def __post_init__(self) -> None:
        pts = np.asarray(self.points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InvalidCloudError(f"points must have shape (N, 3), got {pts.shape}")
        pts = np.ascontiguousarray(pts, dtype=np.float32)
        _check_finite("points", pts)
        object.__setattr__(self, "points", pts)
        if self.colors is not None:
            cols = np.asarray(self.colors)
            if cols.shape != pts.shape:
                raise InvalidCloudError(f"colors must have shape {pts.shape}, got {cols.shape}")
            object.__setattr__(self, "colors", np.ascontiguousarray(cols, dtype=np.uint8))

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def is_empty(self) -> bool:
        return len(self) == 0

    def require_points(self, what: str = "point cloud") -> PointCloud:
        """Return self, or raise a clear error when there is nothing to work on."""
        if self.is_empty:
            raise InvalidCloudError(f"{what} is empty: no points to work on")
        return self

    def select(self, mask_or_index: np.ndarray) -> PointCloud:
        cols = None if self.colors is None else self.colors[mask_or_index]
        return PointCloud(self.points[mask_or_index], cols)

    def voxel_downsample(self, voxel_size: float) -> PointCloud:
        """One point per occupied voxel (the first in input order), colours kept."""
        return self.select(voxel_first_indices(self.points, voxel_size))

    def subsample(self, n: int, rng: np.random.Generator) -> PointCloud:
        """At most ``n`` points, drawn without replacement."""
        if len(self) <= n:
            return self
        return self.select(np.sort(rng.choice(len(self), size=n, replace=False)))


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels; image size is width x height."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False)
class RGBDFrame:
    """One capture of a colour + depth camera.

    color: uint8 (H, W, 3).
    depth: float32 (H, W), metres along the optical axis; 0 or NaN means no return.
    camera_to_world: float64 (4, 4) rigid transform (OpenCV camera axes: x right, y down, z forward).
    timestamp: seconds, the capture clock of the driver.
    """

    color: np.ndarray
    depth: np.ndarray
    intrinsics: CameraIntrinsics
    camera_to_world: np.ndarray
    timestamp: float = 0.0
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.color.shape != (h, w, 3):
            raise InvalidCloudError(f"color must have shape {(h, w, 3)}, got {self.color.shape}")
        if self.depth.shape != (h, w):
            raise InvalidCloudError(f"depth must have shape {(h, w)}, got {self.depth.shape}")
        t = np.asarray(self.camera_to_world, dtype=np.float64)
        if t.shape != (4, 4):
            raise InvalidCloudError(f"camera_to_world must be 4x4, got {t.shape}")
        _check_finite("camera_to_world", t)
        object.__setattr__(self, "camera_to_world", t)

    def pixel_rays(self) -> np.ndarray:
        """Unit-depth rays (H, W, 3) in the camera frame."""
        k = self.intrinsics
        u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
        return np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, dtype=np.float64)], axis=-1)

    def to_point_cloud(
        self, mask: np.ndarray | None = None, min_depth: float = 0.05, max_depth: float = 10.0
    ) -> PointCloud:
        """Back-project valid depth pixels (optionally only where ``mask``) to world points."""
        d = self.depth.astype(np.float64)
        valid = np.isfinite(d) & (d > min_depth) & (d < max_depth)
        if mask is not None:
            if mask.shape != d.shape:
                raise InvalidCloudError(f"mask must have shape {d.shape}, got {mask.shape}")
            valid &= mask.astype(bool)
        rays = self.pixel_rays()[valid]
        cam_pts = rays * d[valid][:, None]
        world = cam_pts @ self.camera_to_world[:3, :3].T + self.camera_to_world[:3, 3]
        return PointCloud(world.astype(np.float32), self.color[valid])
