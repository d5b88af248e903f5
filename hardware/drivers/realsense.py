"""Intel RealSense RGB-D cameras through ``pyrealsense2`` (``pip install 'deformpam[realsense]'``).

A thin adapter onto the ``Camera`` protocol: depth aligned to colour, metres, and the
cell file's extrinsics as ``camera_to_world``; the intrinsics come from the device.
"""

from __future__ import annotations

import time

import numpy as np

from hardware.cell import CameraConfig
from hardware.cloud import CameraIntrinsics, RGBDFrame
from hardware.errors import CameraNotConnectedError, MissingDriverError


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise MissingDriverError(
            "the 'realsense' camera driver needs Intel's 'pyrealsense2' package: "
            "pip install 'deformpam[realsense]' (or use driver 'fake')") from exc
    return rs


class RealSenseCamera:
    """One RealSense (by serial, or the first found), streaming at the cell file's resolution."""

    def __init__(self, config: CameraConfig, fps: int = 30):
        self._rs = _rs()
        self.config = config
        self.fps = int(fps)
        self._pipeline = None
        self._align = None
        self._scale = 0.001
        self._intrinsics = config.spec.intrinsics

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def is_connected(self) -> bool:
        return self._pipeline is not None

    def connect(self) -> None:
        rs = self._rs
        k = self.config.spec.intrinsics
        cfg = rs.config()
        if self.config.serial:
            cfg.enable_device(self.config.serial)
        cfg.enable_stream(rs.stream.depth, k.width, k.height, rs.format.z16, self.fps)
        cfg.enable_stream(rs.stream.color, k.width, k.height, rs.format.rgb8, self.fps)
        pipeline = rs.pipeline()
        profile = pipeline.start(cfg)
        self._scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self._align = rs.align(rs.stream.color)
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self._intrinsics = CameraIntrinsics(intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy)
        self._pipeline = pipeline

    def disconnect(self) -> None:
        if self._pipeline is not None:
            self._pipeline.stop()
        self._pipeline = None

    def __enter__(self) -> RealSenseCamera:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()

    def capture(self) -> RGBDFrame:
        if self._pipeline is None:
            raise CameraNotConnectedError("RealSenseCamera is not connected: call connect() first")
        frames = self._align.process(self._pipeline.wait_for_frames())
        depth = np.asanyarray(frames.get_depth_frame().get_data()).astype(np.float32) * self._scale
        color = np.ascontiguousarray(np.asanyarray(frames.get_color_frame().get_data()), dtype=np.uint8)
        return RGBDFrame(color=color, depth=depth, intrinsics=self._intrinsics,
                         camera_to_world=self.config.spec.extrinsic(), timestamp=time.time(),
                         meta={"device": "realsense", "serial": self.config.serial})
