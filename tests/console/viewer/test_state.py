"""ViewerState: validation, the ranking and picking rules, and ray picking, without a server."""

from __future__ import annotations

import numpy as np
import pytest

from console.viewer import ViewerInputError, ViewerState, nearest_point_to_ray
from hardware.cloud import PointCloud
from hardware.primitives import PrimitiveKind
from hardware.tasks import ROPE
from tests.console.viewer.conftest import ring_candidates


def ranking_state(n: int = 5) -> ViewerState:
    return ViewerState(task=ROPE, candidates=ring_candidates(n)).start_ranking()


def test_ranking_clicks_build_the_order_best_first():
    s = ranking_state()
    for i in (3, 0, 4):
        s = s.rank(i)
    assert s.ranking == (3, 0, 4) and s.ranking_active and not s.ranking_done
    assert "#3" in s.message or "ranked #3" in s.message


def test_ranking_refuses_a_repeat_and_names_its_rank():
    s = ranking_state().rank(2).rank(1)
    with pytest.raises(ViewerInputError, match="candidate 2 is already ranked #1"):
        s.rank(2)
    with pytest.raises(ViewerInputError, match="no candidate 9"):
        s.rank(9)


def test_rest_unrankable_ends_the_ranking_and_undo_reopens_it():
    s = ranking_state().rank(4).rank(1).rest_unrankable()
    assert s.ranking == (4, 1) and s.unrankable == (0, 2, 3)
    assert s.ranking_done and not s.ranking_active
    s = s.undo_rank()  # undoes the set-aside step first
    assert s.ranking == (4, 1) and s.unrankable == () and s.ranking_active
    s = s.undo_rank()
    assert s.ranking == (4,)
    s = s.undo_rank()
    with pytest.raises(ViewerInputError, match="nothing to undo"):
        s.undo_rank()


def test_ranking_every_candidate_completes_it():
    s = ranking_state(3).rank(2).rank(0).rank(1)
    assert s.ranking_done and not s.ranking_active and s.unrankable == ()
    with pytest.raises(ViewerInputError, match="not ranking"):
        s.rank(0)


def test_pick_two_points_then_refuse_a_third():
    cloud = PointCloud(np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]], np.float32))
    s = ViewerState(cloud=cloud, task=ROPE).start_pick("a0")
    assert s.picking == "a0" and "pick point" in s.message
    s = s.add_pick(cloud.points[0]).add_pick(cloud.points[2])
    assert s.picked.shape == (2, 3)
    with pytest.raises(ViewerInputError, match="two points are picked"):
        s.add_pick(cloud.points[1])
    assert len(s.undo_pick().picked) == 1
    assert s.end_pick().picking is None and len(s.end_pick().picked) == 0


def test_state_refuses_bad_fields_naming_them():
    with pytest.raises(ValueError, match=r"candidates must have shape \(n, 2, 3\)"):
        ViewerState(task=ROPE, candidates=np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"rewards must have shape \(8,\)"):
        ViewerState(task=ROPE, candidates=ring_candidates(), rewards=np.zeros(7))
    with pytest.raises(ValueError, match="selected=8"):
        ViewerState(task=ROPE, candidates=ring_candidates(), selected=8)
    with pytest.raises(ValueError, match="appears twice"):
        ViewerState(task=ROPE, candidates=ring_candidates(), ranking=(1, 2), unrankable=(2,))
    with pytest.raises(ValueError, match="need a primitive"):
        ViewerState(candidates=ring_candidates())
    with pytest.raises(ValueError, match="non-finite"):
        ViewerState(task=ROPE, candidates=ring_candidates(), rewards=np.full(8, np.nan))


def test_reward_ranks_and_kind_are_derived():
    s = ViewerState(task=ROPE, candidates=ring_candidates(4), rewards=[0.1, 0.9, -0.5, 0.3])
    assert s.reward_ranks == (3, 1, 4, 2)
    assert s.kind is PrimitiveKind.PICK_PLACE
    assert s.replace(ranks=(1, 2, 3, 4)).reward_ranks == (1, 2, 3, 4)


def test_floating_target_follows_the_cloud_centroid():
    pts = np.array([[0.2, 0.1, 0.0], [0.3, 0.1, 0.0]], np.float32)
    s = ViewerState(cloud=PointCloud(pts), task=ROPE)
    assert np.allclose(s.target_points[:, :2].mean(axis=0), [0.25, 0.1], atol=1e-5)


def test_metrics_accept_objects_with_to_dict():
    class M:
        def to_dict(self):
            return {"iou": 0.5, "coverage": 0.6, "emd": 0.01}

    s = ViewerState(metrics_history=[M()])
    assert s.metrics_history[0]["coverage"] == pytest.approx(0.6)


def test_nearest_point_to_ray_picks_the_visible_point_on_the_ray():
    pts = np.array(
        [
            [0.0, 0.0, 0.00],  # on the ray, behind the top point
            [0.0, 0.0, 0.05],  # on the ray, nearest the camera
            [0.1, 0.0, 0.05],  # 10 cm off the ray
            [0.0, 0.0, 2.00],  # behind the camera
        ]
    )
    origin, down = (0.0, 0.0, 1.0), (0.0, 0.0, -1.0)
    assert nearest_point_to_ray(pts, origin, down) == 1
    # An oblique ray through (0.1, 0, 0.05).
    o = np.array([0.6, 0.0, 1.0])
    d = np.array([0.1, 0.0, 0.05]) - o
    assert nearest_point_to_ray(pts, o, d) == 2
    # A ray that passes 5 cm from every point misses the cloud.
    assert nearest_point_to_ray(pts, (0.05, 0.05, 1.0), (0.0, 1.0, 0.0)) is None
    assert nearest_point_to_ray(np.zeros((0, 3)), origin, down) is None
    with pytest.raises(ValueError, match="non-zero"):
        nearest_point_to_ray(pts, origin, (0, 0, 0))
