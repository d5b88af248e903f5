"""Intel RealSense RGB-D cameras through ``pyrealsense2`` (``pip install 'deformpam[realsense]'``).

A thin adapter onto the ``Camera`` protocol; librealsense does the camera's own work. ``rs.align``
maps depth into the colour camera (with the device's depth-to-colour extrinsics), the device's depth
scale turns z16 units into metres, and the colour stream's intrinsics describe the frame. The cell
file's extrinsics (the pose of the colour camera) become ``camera_to_world``.

Where the frames come from is a ``FrameSource``:

* ``PipelineSource``, the default and what a cell uses: ``rs.pipeline`` on the camera with the cell
  file's serial (the first camera found when it is empty), depth z16 and colour rgb8 at the cell
  file's resolution;
* ``SensorSource``: the depth and colour sensors of a given ``rs.device`` started into one
  ``rs.syncer``. The tests drive it with an ``rs.software_device`` fed synthetic frames
  (``tests/hardware/drivers/test_realsense.py``; docs/HARDWARE.md says why not through a pipeline).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from hardware.cell import CameraConfig
from hardware.cloud import CameraIntrinsics, RGBDFrame
from hardware.errors import (
    CameraNotConnectedError,
    CameraTimeoutError,
    CellConfigError,
    ConfigError,
    MissingDriverError,
)

log = logging.getLogger(__name__)

DEFAULT_TIMEOUT_S = 5.0  # how long capture() waits for a frame with both depth and colour


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise MissingDriverError(
            "the 'realsense' camera driver needs Intel's 'pyrealsense2' package: "
            "pip install 'deformpam[realsense]' (or use driver 'fake')") from exc
    return rs


@dataclass(frozen=True)
class Streams:
    """What a started source streams, as pyrealsense2 objects: ``device`` (an ``rs.device``) and the
    ``depth`` (z16) and ``color`` (rgb8) stream profiles."""

    device: Any
    depth: Any
    color: Any


class FrameSource(Protocol):
    """Where ``RealSenseCamera`` gets its frames.

    ``start`` opens the streams (``CameraNotConnectedError`` when there is no such camera);
    ``wait_for_frames`` returns the next ``rs.composite_frame`` and raises librealsense's own
    ``RuntimeError`` when none came within ``timeout_ms``; ``stop`` closes the streams. ``name``
    says which camera, for messages."""

    name: str

    def start(self, width: int, height: int, fps: int) -> Streams: ...

    def wait_for_frames(self, timeout_ms: int) -> Any: ...

    def stop(self) -> None: ...


def _serial(rs, device) -> str:
    return device.get_info(rs.camera_info.serial_number) if device.supports(rs.camera_info.serial_number) else "?"


class PipelineSource:
    """A physical camera through ``rs.pipeline``: the one with ``serial``, or the first found."""

    def __init__(self, serial: str = "", rs=None):
        self.rs = rs if rs is not None else _rs()
        self.serial = serial
        self.name = f"RealSense {serial}" if serial else "RealSense (first found)"
        self._pipeline = None

    def start(self, width: int, height: int, fps: int) -> Streams:
        rs = self.rs
        ctx = rs.context()
        # Asked first: pipeline.start waits about 15 s for a camera that is not there.
        found = [_serial(rs, d) for d in ctx.query_devices()]
        if not found or (self.serial and self.serial not in found):
            raise CameraNotConnectedError(
                f"{self.name}: no such camera is connected (RealSense cameras connected: "
                f"{', '.join(found) or 'none'}); check its USB cable (a USB 3 port) and the serial in the "
                "cell file's [camera] section")
        cfg = rs.config()
        if self.serial:
            cfg.enable_device(self.serial)
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        pipeline = rs.pipeline(ctx)
        try:
            profile = pipeline.start(cfg)
        except RuntimeError as exc:
            raise CameraNotConnectedError(f"{self.name} could not stream depth z16 and colour rgb8 at "
                                          f"{width}x{height} @ {fps} fps: {exc}") from exc
        self._pipeline = pipeline
        return Streams(profile.get_device(), profile.get_stream(rs.stream.depth), profile.get_stream(rs.stream.color))

    def wait_for_frames(self, timeout_ms: int):
        return self._pipeline.wait_for_frames(timeout_ms)

    def stop(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            pipeline.stop()


class SensorSource:
    """The depth and colour sensors of one ``rs.device`` (a physical camera or an ``rs.software_device``),
    each opened at the requested profile and started into one ``rs.syncer``, which pairs their frames."""

    def __init__(self, device, name: str = "RealSense device", rs=None):
        self.rs = rs if rs is not None else _rs()
        self.device = device
        self.name = name
        self._sensors: list = []
        self._syncer = None

    def _profile(self, stream, fmt, width: int, height: int, fps: int):
        offered = []
        for sensor in self.device.query_sensors():
            for p in sensor.get_stream_profiles():
                if p.stream_type() != stream or not p.is_video_stream_profile():
                    continue
                v = p.as_video_stream_profile()
                if p.format() == fmt and (v.width(), v.height(), p.fps()) == (width, height, fps):
                    return sensor, v
                offered.append(f"{p.format().name} {v.width()}x{v.height()} @ {p.fps()}")
        raise CellConfigError(f"{self.name} has no {stream.name} stream {fmt.name} at {width}x{height} @ {fps} fps "
                              f"(the cell file's [camera] resolution); it offers: {', '.join(offered) or 'nothing'}")

    def start(self, width: int, height: int, fps: int) -> Streams:
        rs = self.rs
        depth = self._profile(rs.stream.depth, rs.format.z16, width, height, fps)
        color = self._profile(rs.stream.color, rs.format.rgb8, width, height, fps)
        syncer = rs.syncer()
        self._sensors, self._syncer = [], syncer
        try:
            for sensor, profile in (depth, color):
                sensor.open(profile)
                self._sensors.append(sensor)
                sensor.start(syncer)
        except RuntimeError as exc:
            self.stop()
            raise CameraNotConnectedError(f"{self.name} could not start its depth and colour sensors: {exc}") from exc
        return Streams(self.device, depth[1], color[1])

    def wait_for_frames(self, timeout_ms: int):
        return self._syncer.wait_for_frames(timeout_ms)

    def stop(self) -> None:
        sensors, self._sensors = self._sensors, []
        problems = []
        for sensor in sensors:
            for step in (sensor.stop, sensor.close):
                try:
                    step()
                except RuntimeError as exc:  # e.g. opened but never started
                    problems.append(f"{sensor.name}: {exc}")
        self._syncer = None
        if problems:
            log.debug("%s: stopping its sensors: %s", self.name, "; ".join(problems))


def _rigid(extrinsics) -> np.ndarray:
    """librealsense's ``rs.extrinsics`` (a column-major rotation, metres) as a float64 (4, 4) matrix."""
    m = np.eye(4)
    m[:3, :3] = np.asarray(extrinsics.rotation, dtype=np.float64).reshape(3, 3).T
    m[:3, 3] = np.asarray(extrinsics.translation, dtype=np.float64)
    return m


class RealSenseCamera:
    """One RealSense (by serial, or the first found), streaming at the cell file's resolution.

    ``source``: where frames come from (default ``PipelineSource(config.serial)``); ``timeout_s``: how
    long ``capture`` waits for a frame with both depth and colour before it raises
    ``CameraTimeoutError`` (or ``CameraNotConnectedError`` when the camera is gone)."""

    def __init__(self, config: CameraConfig, fps: int = 30, timeout_s: float = DEFAULT_TIMEOUT_S,
                 source: FrameSource | None = None):
        self._rs = _rs()
        if not timeout_s > 0:
            raise ConfigError(f"RealSenseCamera: timeout_s must be > 0 s, got {timeout_s!r}")
        self.config = config
        self.fps = int(fps)
        self.timeout_s = float(timeout_s)
        self.source: FrameSource = source if source is not None else PipelineSource(config.serial, rs=self._rs)
        self._streams: Streams | None = None
        self._align = None
        self._scale = 0.0
        self._depth_to_color: np.ndarray | None = None
        self._intrinsics = config.spec.intrinsics

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The colour stream's pinhole intrinsics once connected (the cell file's before)."""
        return self._intrinsics

    @property
    def depth_scale(self) -> float:
        """Metres per z16 depth unit, from the device's depth sensor (0 before connecting)."""
        return self._scale

    @property
    def depth_to_color(self) -> np.ndarray | None:
        """The device's depth-to-colour extrinsics, float64 (4, 4), metres (p_colour = T @ p_depth);
        what ``rs.align`` maps depth with. None before connecting."""
        return None if self._depth_to_color is None else self._depth_to_color.copy()

    @property
    def is_connected(self) -> bool:
        return self._streams is not None

    def connect(self) -> None:
        if self._streams is not None:
            return
        rs = self._rs
        k = self.config.spec.intrinsics
        streams = self.source.start(k.width, k.height, self.fps)
        try:
            scale = float(streams.device.first_depth_sensor().get_depth_scale())
            if not (math.isfinite(scale) and scale > 0):
                raise RuntimeError(f"{self.source.name} reports a depth scale of {scale!r} m per unit: "
                                   "its depth cannot be read in metres")
            intr = streams.color.as_video_stream_profile().get_intrinsics()
            depth_to_color = _rigid(streams.depth.get_extrinsics_to(streams.color))
        except BaseException:
            self.source.stop()
            raise
        self._scale = scale
        self._intrinsics = CameraIntrinsics(intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy)
        self._depth_to_color = depth_to_color
        self._align = rs.align(rs.stream.color)
        self._streams = streams

    def disconnect(self) -> None:
        if self._streams is None:
            return
        self._streams = None
        try:
            self.source.stop()
        except RuntimeError as exc:  # the camera may already be gone; disconnecting must not fail
            log.warning("%s: stopping the streams failed: %s", self.source.name, exc)

    def __enter__(self) -> RealSenseCamera:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()

    def _still_there(self) -> bool:
        try:
            return bool(self._streams.device.is_connected())
        except RuntimeError:
            return False

    def _no_frame(self, seen: set[str], exc: RuntimeError | None) -> Exception:
        name = self.source.name
        if not self._still_there():
            self.disconnect()
            return CameraNotConnectedError(f"{name} was disconnected (it no longer answers: unplugged, or its USB "
                                           "link dropped): plug it back in and call connect()")
        what = {frozenset(): "no frame", frozenset({"depth"}): "only depth frames (no colour)",
                frozenset({"colour"}): "only colour frames (no depth)",
                frozenset({"depth", "colour"}): "depth and colour frames, but never the two together"}[frozenset(seen)]
        why = f" (librealsense: {exc})" if exc is not None else ""
        return CameraTimeoutError(f"{name}: {what} within {self.timeout_s:g} s{why}; the camera is connected but "
                                  "not streaming depth and colour: check that it is on a USB 3 port and that no "
                                  "other program (realsense-viewer, another console) holds it")

    def capture(self) -> RGBDFrame:
        """The next frame: depth aligned to colour (metres), colour rgb8, the colour intrinsics."""
        if self._streams is None:
            raise CameraNotConnectedError(f"RealSenseCamera ({self.source.name}) is not connected: call connect() "
                                          "(or use 'with camera:') first")
        deadline = time.monotonic() + self.timeout_s
        seen: set[str] = set()
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise self._no_frame(seen, None)
            try:
                frames = self.source.wait_for_frames(max(1, math.ceil(left * 1000)))
            except RuntimeError as exc:
                raise self._no_frame(seen, exc) from exc
            has_depth, has_color = bool(frames.get_depth_frame()), bool(frames.get_color_frame())
            if has_depth and has_color:
                break
            seen |= {"depth"} if has_depth else set()
            seen |= {"colour"} if has_color else set()
        aligned = self._align.process(frames)
        depth, color = aligned.get_depth_frame(), aligned.get_color_frame()
        depth_m = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(self._scale)
        rgb = np.ascontiguousarray(np.asanyarray(color.get_data()), dtype=np.uint8)
        return RGBDFrame(color=rgb, depth=depth_m, intrinsics=self._intrinsics,
                         camera_to_world=self.config.spec.extrinsic(), timestamp=time.time(),
                         meta={"device": "realsense", "serial": self.config.serial, "source": self.source.name,
                               "frame_number": int(color.get_frame_number()),
                               "device_timestamp_ms": float(color.get_timestamp())})
