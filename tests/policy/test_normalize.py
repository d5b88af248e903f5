import numpy as np
import pytest

from hardware.errors import InvalidCloudError
from hardware.tasks import get_task
from policy.normalize import Frame, Normalizer, fixed_count, voxel_dedup


@pytest.fixture
def cloud():
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.3, 0.05, 0.0], [0.1, 0.35, 0.04], size=(5000, 3)).astype(np.float32)
    return pts


def test_actions_round_trip_exactly(cloud):
    norm = Normalizer.for_task(get_task("tshirt"))
    frame = norm.frame(cloud)
    rng = np.random.default_rng(1)
    acts = rng.uniform(-0.5, 0.5, size=(200, 2, 3)).astype(np.float32)
    back = frame.to_world(frame.to_norm(acts))
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, acts)


def test_frame_recentres_on_bbox_and_scales_by_task(cloud):
    task = get_task("rope")
    norm = Normalizer.for_task(task)
    frame = norm.frame(cloud)
    lo, hi = cloud[:, :2].min(0), cloud[:, :2].max(0)
    np.testing.assert_allclose(frame.center, (lo + hi) / 2, atol=1e-7)
    n = frame.to_norm(cloud)
    np.testing.assert_allclose(n[:, :2].min(0), -n[:, :2].max(0), atol=1e-6)
    np.testing.assert_allclose(n[:, :2].max(0), (hi - lo) / 2 / task.xy_scale, rtol=1e-5)
    np.testing.assert_allclose(n[:, 2], cloud[:, 2] / task.xy_scale, rtol=1e-6)


def test_voxel_dedup_keeps_one_point_per_voxel(cloud):
    v = 0.01
    kept = voxel_dedup(cloud, v)
    keys = {tuple(k) for k in np.floor(cloud / v).astype(int)}
    assert len(kept) == len(keys)
    assert len({tuple(k) for k in np.floor(kept / v).astype(int)}) == len(kept)
    # Duplicating points changes nothing.
    np.testing.assert_array_equal(voxel_dedup(np.concatenate([cloud, cloud]), v), kept)


def test_fixed_count_is_seeded_and_exact(cloud):
    a = fixed_count(cloud, 3000, np.random.default_rng(5))
    b = fixed_count(cloud, 3000, np.random.default_rng(5))
    c = fixed_count(cloud, 3000, np.random.default_rng(6))
    assert a.shape == (3000, 3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert len(np.unique(a, axis=0)) == 3000  # subsample without replacement
    small = cloud[:100]
    padded = fixed_count(small, 3000, np.random.default_rng(0))
    assert padded.shape == (3000, 3)
    np.testing.assert_array_equal(padded[:100], small)  # every real point kept, repeats only pad
    assert len(np.unique(padded, axis=0)) == 100


def test_prepare_gives_configured_point_count(cloud):
    norm = Normalizer.for_task(get_task("granular"), n_points=1234)
    xyz, frame = norm.prepare(cloud, np.random.default_rng(0))
    assert xyz.shape == (1234, 3) and xyz.dtype == np.float32
    assert isinstance(frame, Frame)


def test_empty_cloud_is_refused():
    norm = Normalizer.for_task(get_task("rope"))
    with pytest.raises(InvalidCloudError):
        norm.prepare(np.zeros((0, 3), np.float32), np.random.default_rng(0))
