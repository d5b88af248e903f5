import numpy as np
import pytest

from hardware.geometry import Frame2D
from hardware.metrics import emd, evaluate, iou_of, occupancy
from hardware.tasks import get_task


@pytest.fixture(params=["granular", "rope", "tshirt"])
def task(request):
    return get_task(request.param)


def test_identical_state_scores_perfectly(task):
    tgt = task.target_points()
    m = evaluate(tgt, task)
    assert m.iou == pytest.approx(1.0) and m.coverage == pytest.approx(1.0) and m.emd == pytest.approx(0.0, abs=1e-6)


def test_disjoint_occupancies_have_zero_iou():
    frame = Frame2D((0, 0), 1.0, 100)
    a = occupancy(np.array([[-0.3, -0.3, 0]]), frame, 0.02)
    b = occupancy(np.array([[0.3, 0.3, 0]]), frame, 0.02)
    assert a.sum() > 1 and iou_of(a, b) == 0.0


def test_disjoint_state_has_zero_iou_and_coverage():
    task = get_task("granular")  # fixed target: a pile far from the T scores nothing
    far = np.column_stack([np.full(50, 0.30), np.linspace(-0.3, -0.25, 50), np.zeros(50)])
    m = evaluate(far, task)
    assert m.iou == 0.0 and m.coverage == 0.0 and m.emd > 0.2


@pytest.mark.parametrize("d", [0.01, 0.05, 0.1])
def test_shifted_copy_has_emd_equal_to_the_shift(d):
    rng = np.random.default_rng(1)
    a = rng.uniform(-0.2, 0.2, size=(800, 2))
    assert emd(a, a + [d, 0.0]) == pytest.approx(d, rel=1e-6)
    assert emd(a, a + [0.0, -d]) == pytest.approx(d, rel=1e-6)


def test_emd_subsamples_large_sets_and_refuses_empty():
    rng = np.random.default_rng(2)
    a = rng.uniform(size=(3000, 2))
    assert emd(a, a) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="non-empty"):
        emd(a, np.zeros((0, 2)))


def test_hand_computed_iou_of_two_squares():
    frame = Frame2D((0.5, 0.5), 1.0, 10)  # 10 x 10 cells of 0.1 m
    a = np.array([[x + 0.05, y + 0.05, 0] for x in (0.0, 0.1) for y in (0.0, 0.1)])  # 4 cells
    b = a + [0.1, 0, 0]  # shifted by one cell: overlap 2, union 6
    ia, ib = occupancy(a, frame, 0.0), occupancy(b, frame, 0.0)
    assert ia.sum() == 4 and iou_of(ia, ib) == pytest.approx(2 / 6)


def test_centroid_aligned_target_follows_the_object():
    task = get_task("rope")
    tgt = task.target_points() + np.array([0.1, -0.05, 0], np.float32)
    assert evaluate(tgt, task).iou == pytest.approx(1.0)


def test_rotation_tolerance_finds_a_rotated_shirt():
    task = get_task("tshirt")
    tgt = task.target_points()[:, :2]
    rot = tgt @ np.array([[0.0, -1.0], [1.0, 0.0]]).T  # 90 degrees about the origin
    pts = np.column_stack([rot, np.zeros(len(rot))])
    plain, tolerant = evaluate(pts, task), evaluate(pts, task, rotation_tolerant=True)
    assert tolerant.iou > 0.95 > plain.iou


def test_area_coverage_of_half_a_shirt():
    task = get_task("tshirt")
    tgt = task.target_points()
    half = tgt[tgt[:, 0] < 0]
    assert evaluate(half, task).coverage == pytest.approx(0.5, abs=0.06)


def test_nan_points_are_refused():
    task = get_task("granular")
    pts = task.target_points().copy()
    pts[3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        evaluate(pts, task)
