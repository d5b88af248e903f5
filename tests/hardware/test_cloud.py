import numpy as np
import pytest

from hardware.cloud import CameraIntrinsics, PointCloud, RGBDFrame


def test_point_cloud_casts_to_float32_and_keeps_colours():
    pc = PointCloud(np.zeros((5, 3), dtype=np.float64), np.full((5, 3), 7))
    assert pc.points.dtype == np.float32 and pc.colors.dtype == np.uint8 and len(pc) == 5


@pytest.mark.parametrize("bad", [np.zeros((4, 2)), np.zeros(3), np.zeros((2, 3, 1))])
def test_point_cloud_rejects_wrong_shape(bad):
    with pytest.raises(ValueError, match="shape"):
        PointCloud(bad)


def test_point_cloud_rejects_nan_naming_the_index():
    pts = np.zeros((4, 3))
    pts[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"non-finite.*\(2, 1\)"):
        PointCloud(pts)


def test_empty_cloud_is_refused_where_points_are_required():
    pc = PointCloud(np.zeros((0, 3)))
    assert pc.is_empty
    with pytest.raises(ValueError, match="empty"):
        pc.require_points("segmented cloud")


def test_back_projection_recovers_a_plane_in_world_frame():
    k = CameraIntrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    # Camera 1 m above the table, looking straight down (camera z = world -z, camera y = world -y).
    t = np.eye(4)
    t[:3, :3] = np.diag([1.0, -1.0, -1.0])
    t[2, 3] = 1.0
    depth = np.full((48, 64), 1.0, dtype=np.float32)
    frame = RGBDFrame(np.zeros((48, 64, 3), np.uint8), depth, k, t)
    pc = frame.to_point_cloud()
    assert len(pc) == 64 * 48
    np.testing.assert_allclose(pc.points[:, 2], 0.0, atol=1e-6)
    # The pixel right of the principal point maps to +x, the one below it to -y.
    u, v = 40, 23
    p = pc.points[v * 64 + u]
    assert p[0] == pytest.approx((u - 31.5) / 50.0, abs=1e-5) and p[1] == pytest.approx(0.01, abs=1e-5)


def test_back_projection_skips_invalid_depth_and_honours_mask():
    k = CameraIntrinsics(4, 3, 10.0, 10.0, 1.5, 1.0)
    depth = np.ones((3, 4), np.float32)
    depth[0, 0] = 0.0
    depth[1, 1] = np.nan
    frame = RGBDFrame(np.zeros((3, 4, 3), np.uint8), depth, k, np.eye(4))
    assert len(frame.to_point_cloud()) == 10
    mask = np.zeros((3, 4), bool)
    mask[2, :2] = True
    assert len(frame.to_point_cloud(mask)) == 2


def test_frame_shape_mismatch_is_refused():
    k = CameraIntrinsics(4, 3, 10.0, 10.0, 1.5, 1.0)
    with pytest.raises(ValueError, match="depth must have shape"):
        RGBDFrame(np.zeros((3, 4, 3), np.uint8), np.zeros((4, 3), np.float32), k, np.eye(4))
