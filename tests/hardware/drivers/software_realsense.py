"""A RealSense made of librealsense's own ``rs.software_device``, fed a scene whose geometry is known.

The device has what a D400 has for this project: a depth sensor ("Stereo Module", z16, its own
intrinsics, a depth-units option) and a colour sensor ("RGB Camera", rgb8, other intrinsics), the
depth-to-colour extrinsics registered between their profiles. ``Feeder`` injects one depth and one
colour frame per tick with ``on_video_frame``, from a thread, the way a camera streams. The scene is a
table top (z = 0) and a box standing on it, ray-cast analytically from each sensor's own pose, so
every pixel's true world point is known.

Everything here is test data for the real library: the adapter under test (``RealSenseCamera``) talks
to pyrealsense2 objects only.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import pyrealsense2 as rs

from hardware.cloud import CameraIntrinsics

NONE, TABLE, BOX_TOP, BOX_SIDE = 0, 1, 2, 3
COLORS = {NONE: (0, 0, 0), TABLE: (128, 128, 128), BOX_TOP: (220, 40, 40), BOX_SIDE: (150, 25, 25)}


@dataclass(frozen=True)
class Scene:
    """A table top at z = 0 (``table_half`` half-extents in x and y, m) and an axis-aligned box
    standing on it (footprint centre ``box_center``, half-extents ``box_half``, top at ``box_height``)."""

    table_half: tuple[float, float] = (0.60, 0.45)
    box_center: tuple[float, float] = (0.06, 0.04)
    box_half: tuple[float, float] = (0.09, 0.07)
    box_height: float = 0.12

    def cast(self, camera_to_world: np.ndarray, k: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What a pinhole camera at ``camera_to_world`` sees at each pixel: depth along its optical axis
        (H, W) m, 0 where nothing is hit; the surface id (H, W) (NONE, TABLE, BOX_TOP, BOX_SIDE); and
        the world point (H, W, 3) m."""
        u, v = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height, dtype=np.float64))
        rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], axis=-1)  # z_cam = 1
        d = rays @ camera_to_world[:3, :3].T
        o = camera_to_world[:3, 3]
        t = np.full(u.shape, np.inf)
        surface = np.full(u.shape, NONE)

        with np.errstate(divide="ignore", invalid="ignore"):
            t_table = -o[2] / d[..., 2]
        hit = t_table > 0
        p = o + d * np.where(hit, t_table, 0.0)[..., None]
        hit &= (np.abs(p[..., 0]) <= self.table_half[0]) & (np.abs(p[..., 1]) <= self.table_half[1])
        t = np.where(hit, t_table, t)
        surface[hit] = TABLE

        lo = np.array([self.box_center[0] - self.box_half[0], self.box_center[1] - self.box_half[1], 0.0])
        hi = np.array([self.box_center[0] + self.box_half[0], self.box_center[1] + self.box_half[1], self.box_height])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / d, (hi - o) / d
        near, far = np.minimum(t1, t2), np.maximum(t1, t2)
        t_in, t_out = near.max(axis=-1), far.min(axis=-1)
        box = (t_out >= np.maximum(t_in, 0.0)) & (t_in > 0) & (t_in < t)
        t = np.where(box, t_in, t)
        surface[box] = np.where(near.argmax(axis=-1)[box] == 2, BOX_TOP, BOX_SIDE)

        depth = np.where(surface != NONE, t, 0.0)  # t along a ray of unit z is the depth itself
        return depth, surface, o + d * depth[..., None]

    def image(self, surface: np.ndarray) -> np.ndarray:
        """The rgb8 picture of a surface-id map."""
        out = np.zeros(surface.shape + (3,), dtype=np.uint8)
        for sid, rgb in COLORS.items():
            out[surface == sid] = rgb
        return out


def intrinsics(k: CameraIntrinsics) -> rs.intrinsics:
    out = rs.intrinsics()
    out.width, out.height, out.fx, out.fy, out.ppx, out.ppy = k.width, k.height, k.fx, k.fy, k.cx, k.cy
    out.model, out.coeffs = rs.distortion.none, [0.0] * 5
    return out


def extrinsics(m: np.ndarray) -> rs.extrinsics:
    """A (4, 4) rigid transform as librealsense's ``rs.extrinsics`` (rotation column-major)."""
    out = rs.extrinsics()
    out.rotation = [float(x) for x in np.asarray(m)[:3, :3].T.reshape(-1)]
    out.translation = [float(x) for x in np.asarray(m)[:3, 3]]
    return out


def rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """R = Rz @ Ry @ Rx of the three angles (rad)."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    return (np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
            @ np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]))


class SoftwareRealSense:
    """An ``rs.software_device`` with a depth and a colour sensor, each with one stream profile."""

    def __init__(self, color_k: CameraIntrinsics, depth_k: CameraIntrinsics, depth_to_color: np.ndarray,
                 depth_units: float = 0.001, fps: int = 30, serial: str = "SW-0001"):
        self.color_k, self.depth_k, self.fps = color_k, depth_k, fps
        self.depth_to_color = np.asarray(depth_to_color, dtype=np.float64)
        self.depth_units = float(depth_units)
        self.device = rs.software_device()
        self.device.register_info(rs.camera_info.serial_number, serial)
        self.depth_sensor = self.device.add_sensor("Stereo Module")
        self.color_sensor = self.device.add_sensor("RGB Camera")
        self.depth_sensor.add_read_only_option(rs.option.depth_units, self.depth_units)
        self.depth_profile = self._add(self.depth_sensor, rs.stream.depth, rs.format.z16, 2, depth_k, uid=0)
        self.color_profile = self._add(self.color_sensor, rs.stream.color, rs.format.rgb8, 3, color_k, uid=1)
        self.depth_profile.register_extrinsics_to(self.color_profile, extrinsics(self.depth_to_color))

    def _add(self, sensor, stream, fmt, bpp: int, k: CameraIntrinsics, uid: int):
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.fmt, vs.bpp = stream, 0, uid, fmt, bpp
        vs.width, vs.height, vs.fps, vs.intrinsics = k.width, k.height, self.fps, intrinsics(k)
        return sensor.add_video_stream(vs).as_video_stream_profile()

    def render(self, scene: Scene, color_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The scene as this device's two sensors see it: depth z16 (H, W) in ``depth_units`` from the
        depth sensor's pose (colour pose @ depth-to-colour), and colour rgb8 (H, W, 3)."""
        depth_to_world = color_to_world @ self.depth_to_color
        depth_m, _, _ = scene.cast(depth_to_world, self.depth_k)
        z16 = np.round(depth_m / self.depth_units)
        assert z16.max() < 65535, "the scene is beyond the z16 range at these depth units"
        _, surface, _ = scene.cast(color_to_world, self.color_k)
        return z16.astype(np.uint16), scene.image(surface)

    def inject(self, depth: np.ndarray | None, color: np.ndarray | None, frame_number: int) -> None:
        """One frame on each sensor given (None: that sensor sends nothing), with ``on_video_frame``."""
        ts = frame_number * 1000.0 / self.fps
        for sensor, profile, pixels, bpp in ((self.depth_sensor, self.depth_profile, depth, 2),
                                             (self.color_sensor, self.color_profile, color, 3)):
            if pixels is None:
                continue
            f = rs.software_video_frame()
            f.pixels = np.ascontiguousarray(pixels)
            f.stride, f.bpp = pixels.shape[1] * bpp, bpp
            f.timestamp, f.domain, f.frame_number = ts, rs.timestamp_domain.hardware_clock, frame_number
            f.profile = profile
            if bpp == 2:
                f.depth_units = self.depth_units
            sensor.on_video_frame(f)


class Feeder:
    """Streams frames into a ``SoftwareRealSense`` from a thread, one pair per tick (``fps``), until
    stopped; ``depth`` or ``color`` None leaves that sensor silent. Use as a context manager."""

    def __init__(self, camera: SoftwareRealSense, depth: np.ndarray | None, color: np.ndarray | None):
        self.camera, self.depth, self.color = camera, depth, color
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="software-realsense-feeder", daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.camera.inject(self.depth, self.color, self.sent)
            self.sent += 1
            self._stop.wait(1.0 / self.camera.fps)

    def __enter__(self) -> Feeder:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


class Unpluggable:
    """A device that can be unplugged: every call goes to the ``rs.software_device``, except
    ``is_connected``, which a software device always answers True; ``plugged`` says what it answers.
    (Pulling a physical camera's cable stops its frames and turns ``rs.device.is_connected`` False.)"""

    def __init__(self, device):
        self._device = device
        self.plugged = True

    def is_connected(self) -> bool:
        return self.plugged

    def __getattr__(self, name):
        return getattr(self._device, name)
