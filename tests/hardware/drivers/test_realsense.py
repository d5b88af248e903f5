"""``RealSenseCamera`` against the real librealsense (pyrealsense2), through its own ``rs.software_device``.

The device (tests/hardware/drivers/software_realsense.py) has a depth and a colour sensor with
different intrinsics and a registered depth-to-colour extrinsic; synthetic z16 and rgb8 frames of a
known scene (a table top and a box) are injected with ``on_video_frame``. What the adapter does with
them is librealsense's own work: the syncer pairs the frames, ``rs.align`` maps depth into the colour
camera, the depth sensor's depth units give metres. The one thing the software device cannot do here
is run behind an ``rs.pipeline`` (docs/HARDWARE.md), so the adapter reads it through ``SensorSource``;
the pipeline path is exercised as far as this machine allows (no camera attached).
"""

from __future__ import annotations

import re
import time

import numpy as np
import pytest
from scipy import ndimage

from hardware.cell import CameraConfig, load_cell
from hardware.cloud import CameraIntrinsics
from hardware.errors import CameraNotConnectedError, CameraTimeoutError, CellConfigError
from hardware.robot import Camera, make_camera
from tests.waiting import deadline

rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 is not installed: run `bash scripts/bootstrap.sh` "
                         "(it installs the realsense extra)")

from hardware.camera_spec import CameraSpec  # noqa: E402
from hardware.drivers.realsense import RealSenseCamera, SensorSource  # noqa: E402
from tests.hardware.drivers.software_realsense import (  # noqa: E402
    BOX_SIDE,
    BOX_TOP,
    COLORS,
    NONE,
    TABLE,
    Feeder,
    Scene,
    SoftwareRealSense,
    Unpluggable,
    rotation,
)

CELL = load_cell()
POSE = CELL.camera.spec.extrinsic()  # the colour camera's pose in the cell file
# The device's colour intrinsics differ from the cell file's (600, 319.5, 239.5): the frame must carry
# the device's. The depth sensor sees wider (as a D400's does) from 15 mm beside the colour camera.
COLOR_K = CameraIntrinsics(640, 480, 612.3, 611.8, 318.2, 243.7)
DEPTH_K = CameraIntrinsics(640, 480, 455.0, 455.0, 321.0, 238.5)
DEPTH_TO_COLOR = np.eye(4)
DEPTH_TO_COLOR[:3, :3] = rotation(0.002, -0.003, 0.001)
DEPTH_TO_COLOR[:3, 3] = [0.0148, 0.0003, -0.0005]
SCENE = Scene()
TIMEOUT_S = 0.5  # the capture timeout where a test waits for a frame that never comes


def device(units: float = 0.001) -> SoftwareRealSense:
    return SoftwareRealSense(COLOR_K, DEPTH_K, DEPTH_TO_COLOR, depth_units=units)


def camera(dev, timeout_s: float = 10.0) -> RealSenseCamera:
    """The adapter on the software device, built by the factory from the cell file as a cell's would be.
    The default timeout only catches a hang."""
    return make_camera(CELL, driver="realsense", source=SensorSource(dev, "software RealSense"),
                       timeout_s=deadline(timeout_s))


def world_points(frame) -> np.ndarray:
    """Every pixel's back-projected world point (H, W, 3), the way ``RGBDFrame.to_point_cloud`` does."""
    cam = frame.pixel_rays() * frame.depth[..., None].astype(np.float64)
    return cam @ frame.camera_to_world[:3, :3].T + frame.camera_to_world[:3, 3]


@pytest.mark.parametrize("units", [0.001, 0.0001])  # a D400's default depth units, and a finer setting
def test_a_captured_frame_is_the_known_scene_within_millimetres(units):
    dev = device(units)
    z16, rgb = dev.render(SCENE, POSE)
    with Feeder(dev, z16, rgb), camera(dev.device) as cam:
        frame = cam.capture()

    # What the colour camera sees, pixel by pixel, and where it lies in the world.
    _, surface, truth = SCENE.cast(POSE, COLOR_K)
    points, valid = world_points(frame), frame.depth > 0
    assert frame.depth.dtype == np.float32 and frame.depth.shape == (480, 640)
    beyond = ndimage.binary_erosion(surface == NONE, iterations=3)  # past the table's edge, off the edge itself
    assert not valid[beyond].any(), "a return where the colour camera sees nothing"
    for sid, what in ((TABLE, "table"), (BOX_TOP, "box top"), (BOX_SIDE, "box side")):
        inner = ndimage.binary_erosion(surface == sid, iterations=3)  # away from the edges, where align splats
        assert inner.sum() > 500, what
        assert valid[inner].mean() > 0.99, f"{what}: aligned depth has holes"
        assert (frame.color[inner] == COLORS[sid]).all(), f"{what}: colour is not registered to its pixels"
        err = np.linalg.norm(points[inner & valid] - truth[inner & valid], axis=1)
        assert err.mean() < 0.002 and err.max() < 0.006, (
            f"{what}: mean {err.mean() * 1e3:.2f} mm, max {err.max() * 1e3:.2f} mm from the true surface")

    cloud = frame.to_point_cloud()  # the public path: world points of every valid pixel
    top = cloud.points[(cloud.colors == COLORS[BOX_TOP]).all(axis=1)]
    assert abs(float(np.median(top[:, 2])) - SCENE.box_height) < 0.002
    centre = (top[:, :2].min(axis=0) + top[:, :2].max(axis=0)) / 2
    assert np.allclose(centre, SCENE.box_center, atol=0.004), centre
    table = cloud.points[(cloud.colors == COLORS[TABLE]).all(axis=1)]
    assert abs(float(np.median(table[:, 2]))) < 0.001

    # The depth sensor's own image, read with the colour intrinsics, is centimetres off: without the
    # alignment this test could not pass.
    raw = z16.astype(np.float32) * np.float32(units)
    unaligned = (frame.pixel_rays() * raw[..., None]) @ POSE[:3, :3].T + POSE[:3, 3]
    top_px = ndimage.binary_erosion(surface == BOX_TOP, iterations=3) & (raw > 0)
    assert np.linalg.norm(unaligned[top_px] - truth[top_px], axis=1).mean() > 0.02


def test_the_frame_carries_the_devices_intrinsics_depth_scale_and_extrinsics():
    dev = device(0.0001)
    cam = camera(dev.device)
    assert cam.intrinsics == CELL.camera.spec.intrinsics and cam.depth_to_color is None  # before connecting
    z16, rgb = dev.render(SCENE, POSE)
    with Feeder(dev, z16, rgb), cam:
        frame = cam.capture()
        assert cam.depth_scale == pytest.approx(0.0001, rel=1e-6)
        k = cam.intrinsics
        assert (k.width, k.height) == (640, 480)
        assert np.allclose([k.fx, k.fy, k.cx, k.cy], [COLOR_K.fx, COLOR_K.fy, COLOR_K.cx, COLOR_K.cy], atol=1e-4)
        assert frame.intrinsics == k
        # The extrinsics as librealsense itself applies them (not as this test's helper wrote them).
        e = dev.depth_profile.get_extrinsics_to(dev.color_profile)
        for p in np.random.default_rng(0).uniform(-2, 2, (5, 3)):
            mapped = cam.depth_to_color @ np.r_[p, 1.0]
            assert np.allclose(mapped[:3], rs.rs2_transform_point_to_point(e, [float(x) for x in p]), atol=1e-6)
        assert np.allclose(cam.depth_to_color, DEPTH_TO_COLOR, atol=1e-6)
    assert np.array_equal(frame.camera_to_world, POSE)  # the cell file's pose of the colour camera
    assert frame.meta["device"] == "realsense" and frame.meta["source"] == "software RealSense"


def test_each_capture_is_a_newer_frame_and_the_factory_builds_a_camera():
    dev = device()
    z16, rgb = dev.render(SCENE, POSE)
    cam = camera(dev.device)
    assert isinstance(cam, RealSenseCamera) and isinstance(cam, Camera)
    with Feeder(dev, z16, rgb), cam:
        first = cam.capture()
        second = cam.capture()
    assert second.meta["frame_number"] > first.meta["frame_number"]
    assert second.meta["device_timestamp_ms"] > first.meta["device_timestamp_ms"]


def test_no_frame_within_the_timeout_is_a_clear_error_in_that_time():
    dev = device()
    with camera(dev.device, timeout_s=TIMEOUT_S) as cam:  # connected, but nothing is injected
        t0 = time.monotonic()
        waiting = re.escape(f"software RealSense: no frame within {deadline(TIMEOUT_S):g} s")
        with pytest.raises(CameraTimeoutError, match=waiting) as err:
            cam.capture()
        waited = time.monotonic() - t0
        assert "not streaming depth and colour" in str(err.value) and "USB 3" in str(err.value)
        assert cam.is_connected  # a timeout is not a disconnect: the next capture may work
    # It waited for the frame (librealsense's own wait, not a busy loop), and not much longer: the margin
    # only catches a hang, whatever the machine's speed.
    assert deadline(TIMEOUT_S) * 0.9 <= waited < deadline(TIMEOUT_S) + deadline(10.0)


def test_a_silent_depth_sensor_is_named():
    dev = device()
    _, rgb = dev.render(SCENE, POSE)
    # 2 s: long enough that colour frames surely came (the feeder sends 30 a second), whatever the load.
    with (Feeder(dev, None, rgb) as feeder, camera(dev.device, timeout_s=2.0) as cam,
          pytest.raises(CameraTimeoutError, match=r"only colour frames \(no depth\) within")):
        cam.capture()
    assert feeder.sent > 0


def test_an_unplugged_camera_reads_as_disconnected_and_connects_again():
    dev = device()
    z16, rgb = dev.render(SCENE, POSE)
    plug = Unpluggable(dev.device)
    cam = camera(plug, timeout_s=TIMEOUT_S)
    with Feeder(dev, z16, rgb):
        cam.connect()
        assert cam.capture().depth.any()
    plug.plugged = False  # the cable is pulled: the frames stop and the device says it is gone
    with pytest.raises(CameraNotConnectedError, match="software RealSense was disconnected.*call connect"):
        cam.capture()
    assert not cam.is_connected
    with pytest.raises(CameraNotConnectedError, match="is not connected: call connect"):
        cam.capture()
    plug.plugged = True
    with Feeder(dev, z16, rgb):
        cam.connect()
        assert cam.capture().depth.any()
    cam.disconnect()


def test_capture_needs_a_connection_and_disconnect_is_idempotent():
    dev = device()
    cam = camera(dev.device)
    with pytest.raises(CameraNotConnectedError, match="RealSenseCamera .*not connected"):
        cam.capture()
    cam.connect()
    cam.connect()  # already connected: nothing happens
    cam.disconnect()
    cam.disconnect()
    assert not cam.is_connected
    with pytest.raises(CameraNotConnectedError):
        cam.capture()


def test_a_resolution_the_device_does_not_stream_is_named():
    dev = device()
    spec = CameraSpec(CameraIntrinsics(1280, 720, 900.0, 900.0, 639.5, 359.5), CELL.camera.spec.camera_to_world)
    cam = RealSenseCamera(CameraConfig(driver="realsense", spec=spec), source=SensorSource(dev.device, "software RealSense"))
    with pytest.raises(CellConfigError, match=r"no depth stream z16 at 1280x720 @ 30 fps.*offers: z16 640x480 @ 30"):
        cam.connect()
    assert not cam.is_connected


def test_the_pipeline_path_without_a_camera_says_which_camera_is_missing():
    """The production path (rs.pipeline on the cell file's serial) on this machine, which has no camera:
    told at once, not after librealsense's 15 s wait for a device."""
    if len(rs.context().query_devices()):  # pragma: no cover - only on a machine with a RealSense attached
        pytest.skip("a RealSense camera is attached")
    cam = make_camera(CELL, driver="realsense")
    assert cam.source.name == "RealSense (first found)"
    with pytest.raises(CameraNotConnectedError, match=r"no such camera is connected \(RealSense cameras connected: none\)"):
        cam.connect()
    serial = RealSenseCamera(CameraConfig(driver="realsense", serial="123456789012"))
    with pytest.raises(CameraNotConnectedError, match="RealSense 123456789012: no such camera"):
        serial.connect()
    assert not serial.is_connected
