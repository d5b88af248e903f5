"""What a cell file says about a camera: its intrinsics and where it is mounted (``CameraSpec``).

Shared by the cell description (``hardware.cell``), real drivers and the simulated camera
(``hardware.sim.camera``, which renders through a spec). No rendering here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hardware.cloud import CameraIntrinsics

# Pinhole intrinsics of a RealSense-class colour-aligned depth stream at VGA.
DEFAULT_INTRINSICS = CameraIntrinsics(width=640, height=480, fx=600.0, fy=600.0, cx=319.5, cy=239.5)

# Camera 1.2 m above the table, 0.95 m towards the robots' side (-y), aimed at the table
# centre: a 38 deg tilt from vertical. That far back is what it takes to keep every corner
# of every task workspace, including the T-shirt's 0.30 m ceiling, inside the image with
# >= 24 px to spare at fx = 600 (an overhead camera would need to hang ~1.5 m up).
DEFAULT_EYE = (0.0, -0.95, 1.20)
DEFAULT_TARGET = (0.0, 0.0, 0.0)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """camera_to_world (4, 4) of a camera at ``eye`` aimed at ``target``.

    OpenCV axes: z along the view, x to the image right, y to the image bottom; image
    "up" points along ``up`` as far as the view allows (falls back to +y when looking
    straight along ``up``).
    """
    eye = np.asarray(eye, dtype=np.float64)
    fwd = np.asarray(target, dtype=np.float64) - eye
    norm = np.linalg.norm(fwd)
    if norm < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    fwd /= norm
    right = np.cross(fwd, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(right) < 1e-6:
        right = np.cross(fwd, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, fwd], axis=1)
    pose[:3, 3] = eye
    return pose


def _as_rigid(m) -> tuple[tuple[float, ...], ...]:
    a = np.asarray(m, dtype=np.float64)
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise ValueError(f"camera_to_world must be a finite 4x4 matrix, got shape {a.shape}")
    r = a[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise ValueError("camera_to_world rotation must be orthonormal and right-handed")
    if not np.allclose(a[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError("camera_to_world last row must be [0, 0, 0, 1]")
    return tuple(tuple(float(x) for x in row) for row in a)


@dataclass(frozen=True)
class CameraSpec:
    """What a cell file says about a camera: intrinsics and mounting pose.

    camera_to_world: (4, 4) rigid transform, OpenCV camera axes; stored as nested tuples
    so the spec stays hashable; ``extrinsic()`` gives the array.
    """

    intrinsics: CameraIntrinsics = DEFAULT_INTRINSICS
    camera_to_world: tuple[tuple[float, ...], ...] = field(
        default_factory=lambda: _as_rigid(look_at(DEFAULT_EYE, DEFAULT_TARGET))
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "camera_to_world", _as_rigid(self.camera_to_world))

    @classmethod
    def looking_at(cls, eye, target, intrinsics: CameraIntrinsics = DEFAULT_INTRINSICS) -> CameraSpec:
        return cls(intrinsics, look_at(eye, target))

    def extrinsic(self) -> np.ndarray:
        """camera_to_world as a fresh float64 (4, 4) array."""
        return np.array(self.camera_to_world, dtype=np.float64)

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) → pixel coordinates (N, 2) (u right, v down) and depth (N,) m."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pose = self.extrinsic()
        cam = (p - pose[:3, 3]) @ pose[:3, :3]
        k = self.intrinsics
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([k.fx * cam[:, 0] / cam[:, 2] + k.cx, k.fy * cam[:, 1] / cam[:, 2] + k.cy], axis=1)
        return uv, cam[:, 2]

    def sees(self, points, margin_px: float = 0.0) -> np.ndarray:
        """Which world points (N, 3) are in front of the camera and inside the image."""
        uv, z = self.project(points)
        k = self.intrinsics
        lo, hi_u, hi_v = margin_px - 0.5, k.width - 0.5 - margin_px, k.height - 0.5 - margin_px
        return (z > 0) & (uv[:, 0] >= lo) & (uv[:, 0] <= hi_u) & (uv[:, 1] >= lo) & (uv[:, 1] <= hi_v)


DEFAULT_CAMERA_SPEC = CameraSpec()
