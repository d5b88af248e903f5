"""The fake RGB-D camera: geometry of what it renders, determinism, clutter, occlusion, interface."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy import ndimage

from hardware.cloud import RGBDFrame
from hardware.errors import InvalidCloudError
from hardware.sim.base import SimCell
from hardware.sim.camera import (
    DEFAULT_CAMERA_SPEC,
    CameraNotConnectedError,
    CameraSpec,
    FakeCamera,
)
from hardware.tasks import GRANULAR, TABLE, TASKS

NOISE = 0.001


class StubObject:
    """Only the part of SimObject the camera reads: dense coloured surface samples."""

    def __init__(self, points: np.ndarray, color=(30, 60, 200)):
        self.points = np.asarray(points, dtype=np.float32)
        self.colors = np.tile(np.asarray(color, dtype=np.uint8), (len(self.points), 1))

    def surface_samples(self) -> tuple[np.ndarray, np.ndarray]:
        return self.points, self.colors


def square(n: int, center=(0.05, -0.02), half=0.15, z=0.05, seed=0) -> np.ndarray:
    """n random samples of a horizontal square: random, not a grid, to provoke holes."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-half, half, (n, 2)) + np.asarray(center)
    return np.c_[xy, np.full(n, z)]


def capture(source, **kw) -> tuple[RGBDFrame, np.ndarray]:
    with FakeCamera(source, **kw) as cam:
        return cam.capture_with_truth()


def test_frame_shapes_and_dtypes():
    frame, mask = capture(StubObject(square(5000)))
    k = DEFAULT_CAMERA_SPEC.intrinsics
    assert (k.width, k.height) == (640, 480)
    assert frame.color.shape == (480, 640, 3) and frame.color.dtype == np.uint8
    assert frame.depth.shape == (480, 640) and frame.depth.dtype == np.float32
    assert frame.camera_to_world.shape == (4, 4) and frame.camera_to_world.dtype == np.float64
    assert frame.intrinsics == k
    assert mask.shape == (480, 640) and mask.dtype == bool
    assert np.all(frame.depth >= 0) and np.all(np.isfinite(frame.depth))
    assert frame.meta["capture_index"] == 0


def test_default_view_sees_every_task_workspace_corner():
    for task in TASKS.values():
        corners = np.array(list(itertools.product(*zip(task.workspace.lo, task.workspace.hi, strict=True))))
        assert DEFAULT_CAMERA_SPEC.sees(corners, margin_px=10).all(), task.name


def test_masked_back_projection_lies_on_the_stub_surface():
    frame, mask = capture(StubObject(square(30000)), depth_noise_std=NOISE)
    pts = frame.to_point_cloud(mask).points.astype(np.float64)
    assert len(pts) > 5000
    dz = np.abs(pts[:, 2] - 0.05)
    assert np.median(dz) < 1.5e-3
    assert dz.max() < 6 * NOISE
    # Inside the square, give or take a splat footprint at its edges.
    assert np.all(np.abs(pts[:, 0] - 0.05) < 0.15 + 0.006)
    assert np.all(np.abs(pts[:, 1] + 0.02) < 0.15 + 0.006)
    # The whole square shows: every 1 cm cell of it receives points.
    hist, _, _ = np.histogram2d(pts[:, 0], pts[:, 1], bins=30, range=[[-0.10, 0.20], [-0.17, 0.13]])
    assert np.all(hist > 0)


def box_surface(n: int, lo, hi, seed=0) -> np.ndarray:
    """n random samples on the top and four sides of an axis-aligned box."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    size = hi - lo
    faces = [(2, 1)] + [(axis, side) for axis in (0, 1) for side in (0, 1)]
    areas = np.array([np.prod(np.delete(size, axis)) for axis, _ in faces])
    parts = []
    for (axis, side), m in zip(faces, rng.multinomial(n, areas / areas.sum()), strict=True):
        p = lo + rng.random((m, 3)) * size
        p[:, axis] = hi[axis] if side else lo[axis]
        parts.append(p)
    return np.concatenate(parts)


def test_masked_back_projection_of_a_box_lies_on_its_faces():
    lo, hi = np.array([-0.05, -0.10, 0.0]), np.array([0.07, 0.02, 0.08])
    frame, mask = capture(StubObject(box_surface(30000, lo, hi)), depth_noise_std=NOISE)
    pts = frame.to_point_cloud(mask).points.astype(np.float64)
    assert len(pts) > 2000
    outside = np.linalg.norm(np.maximum(np.maximum(lo - pts, pts - hi), 0.0), axis=1)
    inside = np.where(np.all((pts >= lo) & (pts <= hi), axis=1), np.minimum(pts - lo, hi - pts).min(axis=1), 0.0)
    dist = np.maximum(outside, inside)
    assert np.median(dist) < 1.5e-3
    assert dist.max() < 0.008
    # Both the top and the side facing the camera (-y) are seen.
    assert (np.abs(pts[:, 2] - hi[2]) < 0.003).sum() > 500
    assert (np.abs(pts[:, 1] - lo[1]) < 0.003).sum() > 300


def test_dense_random_samples_render_without_holes():
    _, mask = capture(StubObject(square(30000)))
    assert np.array_equal(ndimage.binary_fill_holes(mask), mask)


def test_table_only_scene_back_projects_onto_the_table_plane():
    frame, mask = capture(None, distractors=False, depth_noise_std=NOISE)
    assert not mask.any()
    pts = frame.to_point_cloud().points.astype(np.float64)
    on_table = np.all(np.abs(pts[:, :2]) < np.asarray(TABLE.hi[:2]) - 0.005, axis=1)
    assert on_table.sum() > 0.6 * frame.depth.size
    z = pts[on_table, 2]
    assert np.all(np.abs(z) < 6 * NOISE)
    assert 0.7 * NOISE < z.std() < 1.3 * NOISE
    # Everything else is the table's edge or the floor below it, never something floating.
    near_table = np.abs(pts[:, 2]) < 6 * NOISE
    assert np.all(np.abs(pts[near_table, :2]) < np.asarray(TABLE.hi[:2]) + 0.01)
    assert np.all(pts[~near_table, 2] < -0.5)


def test_same_seed_gives_identical_frames_and_noise_varies_per_capture():
    stub = StubObject(square(8000))
    with FakeCamera(stub, seed=7) as a, FakeCamera(stub, seed=7) as b:
        a1, b1 = a.capture(), b.capture()
        a2, b2 = a.capture(), b.capture()
    for x, y in ((a1, b1), (a2, b2)):
        assert np.array_equal(x.depth, y.depth) and np.array_equal(x.color, y.color)
    assert not np.array_equal(a1.depth, a2.depth)  # fresh noise each capture
    assert np.array_equal(a1.color, a2.color)
    with FakeCamera(stub, seed=8) as c:
        assert not np.array_equal(c.capture().depth, a1.depth)


def test_distractors_are_seeded_visible_and_never_part_of_the_object():
    stub = StubObject(square(20000, half=0.3, center=(0.0, 0.0), z=0.02))
    plain, _ = capture(stub, distractors=False, depth_noise_std=0.0, seed=3)
    cam = FakeCamera(stub, distractors=True, depth_noise_std=0.0, seed=3)
    assert len(cam.distractors) >= 3
    assert cam.distractors == FakeCamera(None, seed=3).distractors
    assert cam.distractors != FakeCamera(None, seed=4).distractors
    for d in cam.distractors:
        for task in TASKS.values():
            lo, hi = np.asarray(task.workspace.lo[:2]), np.asarray(task.workspace.hi[:2])
            assert not np.all((np.asarray(d.center) > lo) & (np.asarray(d.center) < hi))
    with cam:
        frame, mask = cam.capture_with_truth()
    clutter = plain.depth != frame.depth
    assert clutter.sum() > 300
    assert not (clutter & mask).any()
    assert np.all(frame.depth[clutter] < plain.depth[clutter])  # they stand on the table


def test_a_point_behind_another_along_its_ray_is_hidden():
    eye = DEFAULT_CAMERA_SPEC.extrinsic()[:3, 3]
    front = square(6000, half=0.08, z=0.20, seed=1)
    back = eye + 1.1 * (front - eye)  # the same rays, 10 % further: a copy at z = 0.10
    assert np.allclose(back[:, 2], 0.10)
    front_only, _ = capture(StubObject(front), depth_noise_std=0.0)
    back_only, back_mask = capture(StubObject(back), depth_noise_std=0.0)
    assert back_mask.sum() > 1000  # visible on its own
    for pts in (np.r_[front, back], np.r_[back, front]):
        frame, mask = capture(StubObject(pts), depth_noise_std=0.0)
        assert np.array_equal(frame.depth, front_only.depth)
        seen = frame.to_point_cloud(mask).points
        assert np.all(np.abs(seen[:, 2] - 0.20) < 1e-3)


def test_capture_requires_a_connection():
    cam = FakeCamera(StubObject(square(100)))
    assert not cam.is_connected
    with pytest.raises(CameraNotConnectedError, match="connect"):
        cam.capture()
    with cam:
        assert cam.is_connected
        cam.capture()
    assert not cam.is_connected
    with pytest.raises(CameraNotConnectedError):
        cam.capture_with_truth()
    cam.connect()
    cam.connect()  # idempotent
    assert cam.capture().meta["capture_index"] == 1
    cam.disconnect()
    cam.disconnect()


def test_source_may_be_a_cell_a_callable_or_an_object():
    a = StubObject(square(4000, center=(-0.1, 0.0), half=0.08))
    b = StubObject(square(4000, center=(0.15, 0.1), half=0.08))
    cell = SimCell(GRANULAR, a, seed=0)
    with FakeCamera(cell) as cam:
        mask_a = cam.capture_with_truth()[1]
        cell.obj = b  # the camera reads the cell at every capture
        mask_b = cam.capture_with_truth()[1]
    assert mask_a.any() and mask_b.any() and not (mask_a & mask_b).any()
    assert np.array_equal(capture(a)[1], mask_a)
    assert np.array_equal(capture(lambda: b)[1], mask_b)
    with pytest.raises(TypeError):
        FakeCamera(42)


def test_bad_surface_samples_raise_a_clear_error():
    stub = StubObject(square(100))
    stub.points[3, 1] = np.nan
    with FakeCamera(stub) as cam, pytest.raises(InvalidCloudError, match="non-finite"):
        cam.capture()


def test_spec_looking_at_puts_the_target_at_the_image_centre():
    spec = CameraSpec.looking_at((0.2, -0.7, 1.1), (0.1, 0.05, 0.0))
    uv, depth = spec.project([(0.1, 0.05, 0.0)])
    k = spec.intrinsics
    assert np.allclose(uv[0], (k.cx, k.cy)) and depth[0] > 0
    # Image right is world +x for a camera on the -y side.
    uv2, _ = spec.project([(0.3, 0.05, 0.0)])
    assert uv2[0, 0] > uv[0, 0]
    with pytest.raises(ValueError):
        CameraSpec(camera_to_world=np.diag([1.0, 1.0, 2.0, 1.0]))


def test_an_object_lying_on_the_table_top_is_not_hidden_by_it():
    _, raised = capture(StubObject(square(20000, z=0.002)), depth_noise_std=0.0)
    _, flat = capture(StubObject(square(20000, z=0.0)), depth_noise_std=0.0)
    assert flat.sum() > 0.9 * raised.sum()
