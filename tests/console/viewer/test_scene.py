"""The viewer's scene through its viser handles and events, without a browser."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import viser

from console.viewer import (
    CandidateSelected,
    PickCancelled,
    PointsPicked,
    RankingChanged,
    Refused,
    Viewer,
    ViewerState,
)
from console.viewer import _glyphs as g
from console.viewer._viewer import warn_if_exposed


def events_of(viewer: Viewer) -> list:
    got: list = []
    viewer.on_event(got.append)
    return got


def test_binds_to_loopback_and_reports_the_real_port(viewer):
    assert viewer.server.get_host() == "127.0.0.1"
    port = viewer.get_port()
    assert port > 0 and viewer.url == f"http://127.0.0.1:{port}/"


def test_a_busy_port_moves_to_the_next(rope_state):
    with Viewer(rope_state, port=0) as first, Viewer(rope_state, port=first.get_port()) as second:
        assert second.get_port() != first.get_port()


def test_non_loopback_hosts_get_a_warning(caplog):
    with caplog.at_level(logging.WARNING, logger="console.viewer"):
        assert warn_if_exposed("0.0.0.0")
        assert not warn_if_exposed("127.0.0.1")
    assert "no authentication" in caplog.text


def test_nothing_reaches_the_internet(viewer, caplog):
    # The client is served from the wheel's build (no npm build, no CDN) ...
    assert (Path(viser.__file__).parent / "client" / "build" / "index.html").exists()
    # ... and the share-URL tunnel is refused.
    with caplog.at_level(logging.WARNING, logger="console.viewer"):
        assert viewer.server.request_share_url() is None
    assert "share URL refused" in caplog.text


def test_cloud_is_float32_in_true_or_height_colours(viewer, rope_state):
    h = viewer.handles.cloud
    assert h.precision == "float32" and h.points.dtype == np.float32
    assert np.array_equal(h.points, rope_state.cloud.points)
    assert np.array_equal(h.colors, rope_state.cloud.colors)
    viewer.set_state(color_mode="height")
    z = rope_state.cloud.points[:, 2]
    low, high = h.colors[np.argmin(z)], h.colors[np.argmax(z)]
    assert not np.array_equal(low, high) and not np.array_equal(h.colors, rope_state.cloud.colors)


def test_target_overlay_toggles_and_workspace_box_is_drawn(viewer, rope_state):
    assert viewer.handles.target.visible
    viewer.set_state(show_target=False)
    assert not viewer.handles.target.visible
    ws = viewer.handles.workspace.points
    lo, hi = np.asarray(rope_state.task.workspace.lo), np.asarray(rope_state.task.workspace.hi)
    assert ws.shape == (12, 2, 3)
    assert np.allclose(ws.reshape(-1, 3).min(axis=0), lo) and np.allclose(ws.reshape(-1, 3).max(axis=0), hi)
    assert viewer.handles.table is not None


def test_one_glyph_per_candidate_arrow_from_start_to_end(viewer, rope_state):
    h = viewer.handles
    n = rope_state.n
    assert len(h.markers.batched_positions) == n and len(h.shafts.batched_positions) == n
    assert len(h.heads.batched_positions) == n and h.heads.visible
    assert len(h.labels) == n
    # Markers sit at the start points; the cone tips (base + length along z of each
    # instance's frame) reach the end points.
    assert np.allclose(h.markers.batched_positions, rope_state.candidates[:, 0], atol=1e-6)
    for i in range(n):
        w, x, y, z = h.heads.batched_wxyzs[i]
        axis = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
        tip = h.heads.batched_positions[i] + axis * h.heads.batched_scales[i][2]
        assert np.allclose(tip, rope_state.candidates[i, 1], atol=1e-4)


def test_fling_is_two_grasp_markers_joined_by_a_line(fling_state):
    with Viewer(fling_state, port=0) as v:
        h = v.handles
        assert len(h.markers.batched_positions) == 2 * fling_state.n
        assert np.allclose(h.markers.batched_positions, fling_state.candidates.reshape(-1, 3), atol=1e-6)
        assert not h.heads.visible
        assert v.candidate_at(h.markers, 5) == 2 and v.candidate_at(h.shafts, 3) == 3


def test_colours_follow_rewards_on_the_colour_map(viewer, rope_state):
    cols = viewer.handles.candidate_colors
    safe = [i for i in range(rope_state.n) if rope_state.safety_ok[i]]
    lo, hi = rope_state.rewards.min(), rope_state.rewards.max()
    for i in safe:
        assert np.array_equal(cols[i], g.colormap(g.REWARD_CMAP, rope_state.rewards[i : i + 1], lo, hi)[0])
    # Viridis runs dark to bright: higher reward, brighter glyph.
    brightness = cols[safe].astype(int).sum(axis=1)
    assert np.all(np.diff(brightness) > 0)
    # The meshes carry the same colours, linearised for the client.
    h = viewer.handles
    assert np.array_equal(h.shafts.batched_colors, g.srgb_to_linear(cols))
    assert np.array_equal(h.markers.batched_colors, g.srgb_to_linear(cols)[h.markers_of])
    # New rewards recolour the same handles (reused, not recreated).
    shafts = h.shafts
    viewer.set_state(rewards=rope_state.rewards[::-1].copy())
    assert viewer.handles.shafts is shafts
    assert np.array_equal(viewer.handles.candidate_colors[safe[0]], cols[safe[-1]])


def test_unsafe_candidates_are_grey_with_their_reason_in_the_panel(viewer, rope_state):
    cols = viewer.handles.candidate_colors
    for i in (2, 6):
        assert np.array_equal(cols[i], g.GREY)
        assert "unsafe" in viewer.handles.labels[i].text
        assert rope_state.safety_reasons[i] in viewer.panel.safety.content
    assert not any(np.array_equal(cols[i], g.GREY) for i in (0, 1, 3, 4, 5, 7))


def test_no_rewards_gives_one_neutral_colour(viewer, rope_state):
    viewer.set_state(rewards=None, safety_ok=None, safety_reasons=None)
    assert (viewer.handles.candidate_colors == g.NEUTRAL).all()
    assert "#" not in viewer.handles.labels[0].text


def test_rank_labels_show_the_reward_rank(viewer, rope_state):
    ranks = rope_state.reward_ranks
    for i, label in enumerate(viewer.handles.labels):
        assert label.text.startswith(f"[{i}] #{ranks[i]}")


def test_selection_highlight_follows_set_selected_without_an_event(viewer, rope_state):
    got = events_of(viewer)
    assert not viewer.handles.halo.visible
    viewer.set_selected(4)
    h = viewer.handles
    assert h.halo.visible and np.allclose(h.halo.batched_positions, rope_state.candidates[4])
    assert h.labels[4].text.startswith("▶") and not h.labels[3].text.startswith("▶")
    assert h.shafts.batched_scales[4][0] > h.shafts.batched_scales[3][0]
    assert "[4]" in viewer.panel.selected.content
    assert got == []  # programmatic: nothing echoes back to the app


def test_clicking_a_candidate_selects_it_and_calls_on_select(viewer):
    picked: list[int] = []
    viewer.on_select(picked.append)
    got = events_of(viewer)
    # A click on marker instance 5 of the batched mesh, as viser's callback would deliver it.
    viewer._on_glyph_click(type("E", (), {"target": viewer.handles.markers, "instance_index": 5})())
    assert picked == [5] and viewer.state.selected == 5
    assert isinstance(got[0], CandidateSelected) and got[0].state.selected == 5
    viewer.click_candidate(1)
    assert picked == [5, 1] and viewer.handles.halo.visible


def test_ranking_in_the_viewer_with_undo_rest_and_repeat_refusal(viewer):
    changes: list[RankingChanged] = []
    viewer.on_ranking(changes.append)
    got = events_of(viewer)
    viewer.start_ranking()
    assert viewer.panel.ranking_folder.visible
    for i in (7, 3, 5):
        viewer.click_candidate(i)
    assert viewer.state.ranking == (7, 3, 5) and changes[-1].ranking == (7, 3, 5)
    assert viewer.handles.labels[3].text.startswith("[3] rank 2")
    assert viewer.state.selected is None  # ranking clicks do not select

    viewer.click_candidate(3)  # a repeat: refused, nothing changes but the message
    assert isinstance(got[-1], Refused) and "already ranked #2" in got[-1].reason
    assert viewer.state.ranking == (7, 3, 5) and "already ranked" in viewer.panel.message.content

    viewer.undo_rank()
    assert viewer.state.ranking == (7, 3) and "rank" not in viewer.handles.labels[5].text

    viewer.rest_unrankable()
    ev = changes[-1]
    assert ev.done and ev.ranking == (7, 3) and set(ev.unrankable) == {0, 1, 2, 4, 5, 6}
    assert viewer.handles.labels[0].text.startswith("[0] unrankable")
    assert viewer.panel.rest.disabled and not viewer.panel.undo.disabled
    viewer.click_candidate(2)  # after the ranking, a click selects again
    assert viewer.state.selected == 2


def _ray_at(point, origin=(0.0, -0.8, 0.8)):
    o = np.asarray(origin, float)
    return o, np.asarray(point, float) - o


def test_override_picks_the_nearest_cloud_points_and_shows_them_before_confirming(viewer, rope_state):
    confirmed: list[PointsPicked] = []
    viewer.on_pick(confirmed.append)
    pts = rope_state.cloud.points
    a, b = pts[10], pts[np.argmax(pts[:, 2])]  # b: the top of the rope, seen from any camera above
    viewer.start_pick("override")
    assert viewer.panel.pick_folder.visible and viewer.panel.confirm.disabled
    viewer.click_candidate(0)  # candidate clicks are ignored while picking
    assert viewer.state.selected is None
    viewer.click_ray(*_ray_at(a + np.array([0.002, 0.0, 0.0])))
    viewer.click_ray(*_ray_at(b))
    s = viewer.state
    assert s.picked.shape == (2, 3)
    assert np.linalg.norm(s.picked[0] - a) < 0.03  # the visible surface point near the click
    assert any(np.array_equal(s.picked[0], p) for p in pts)  # the pick: always a point of the cloud
    o, d = _ray_at(b)
    np.testing.assert_allclose(s.picked[1], o + d * (-o[2] / d[2]), atol=1e-5)  # the place: on the table
    h = viewer.handles
    assert np.allclose(h.picks.batched_positions, s.picked) and h.pick_line is not None
    assert [lbl.text for lbl in h.pick_labels] == ["pick", "place"]
    assert confirmed == []  # shown, not yet confirmed
    viewer.confirm_pick()
    ev = confirmed[0]
    assert ev.purpose == "override" and np.allclose(ev.points, s.picked)
    assert ev.action is not None and ev.action.primitive.value == "pick_place"
    assert viewer.state.picking is None and viewer.handles.picks is None


def test_a_click_off_the_cloud_and_an_override_off_the_table_are_refused(viewer, rope_state):
    got = events_of(viewer)
    viewer.start_pick("a0")
    viewer.click_ray((0.0, 0.0, 1.0), (0.0, 1.0, 0.0))  # parallel to the table, far above it
    assert isinstance(got[-1], Refused) and "missed the cloud" in got[-1].reason
    assert len(viewer.state.picked) == 0
    # Points off the task's workspace (a cloud point outside it) are refused on confirm.
    far = np.concatenate([rope_state.cloud.points, [[0.7, 0.0, 0.01]]]).astype(np.float32)
    from hardware.cloud import PointCloud

    viewer.set_state(cloud=PointCloud(far))
    viewer.click_ray(*_ray_at(far[0]))
    viewer.click_ray(*_ray_at(far[-1]))
    viewer.confirm_pick()
    assert isinstance(got[-1], Refused) and "off the table" in got[-1].reason
    assert viewer.state.picking == "a0" and len(viewer.state.picked) == 2  # nothing changed
    viewer.cancel_pick()
    assert isinstance(got[-1], PickCancelled) and viewer.state.picking is None


def _empty_table_spot(points: np.ndarray, clear: float = 0.06) -> np.ndarray:
    """A spot of the rope's workspace at least ``clear`` from every cloud point (in xy)."""
    grid = np.stack(np.meshgrid(np.linspace(-0.35, 0.35, 29), np.linspace(-0.35, 0.35, 29)), -1).reshape(-1, 2)
    gap = np.linalg.norm(grid[:, None, :] - points[None, :, :2], axis=2).min(axis=1)
    return np.array([*grid[np.argmax(gap)], 0.0]) if gap.max() >= clear else pytest.skip("no empty spot")


def test_a_place_goes_on_the_empty_table_and_a_grasp_on_the_object(viewer, rope_state):
    """Issue 17: the rope's place point could not be put on the empty target ring ("missed the cloud")."""
    got = events_of(viewer)
    pts = rope_state.cloud.points
    spot = _empty_table_spot(pts)
    above = lambda p: (np.asarray(p, float) + [0.0, 0.0, 0.5], (0.0, 0.0, -1.0))  # noqa: E731  a click from above
    viewer.start_pick("override")
    assert "on the object" in viewer.state.message and "pick on the object, then the place on the table" in (
        viewer.panel.pick.content)
    viewer.click_ray(*above(spot))  # the pick must be on the rope
    assert isinstance(got[-1], Refused) and "missed the cloud" in got[-1].reason and "for the pick" in got[-1].reason
    viewer.click_ray(*above(pts[0]))
    assert "place point on the table" in viewer.state.message
    viewer.click_ray(*above(spot))  # the place: the empty table
    np.testing.assert_allclose(viewer.state.picked[1], spot, atol=1e-6)
    viewer.confirm_pick()
    assert isinstance(got[-1], PointsPicked) and got[-1].action is not None
    np.testing.assert_allclose(got[-1].action.points[1], spot, atol=1e-6)
    viewer.start_pick("a0")
    viewer.click_ray(*above(pts[0]))
    viewer.click_ray((0.0, 0.0, 0.5), (0.0, 1.0, 0.2))  # up and away: never meets the table
    assert isinstance(got[-1], Refused) and "missed the table" in got[-1].reason


def test_both_fling_grasps_and_a_sweep_start_lie_on_the_object(viewer, fling_state):
    from console.viewer import pick_surface, ray_table_point
    from hardware.primitives import PrimitiveKind
    from hardware.tasks import GRANULAR

    assert [pick_surface(PrimitiveKind.FLING, k) for k in (0, 1)] == ["object", "object"]
    assert [pick_surface(PrimitiveKind.SWEEP, k) for k in (0, 1)] == ["either", "table"]
    assert ray_table_point((0.0, 0.0, 1.0), (0.0, 0.0, 1.0)) is None  # pointing up
    assert ray_table_point((0.0, 0.0, 1.0), (1.0, 0.0, -0.5)) is None  # lands beside the table (x = 2 m)
    got = events_of(viewer)
    viewer.update(fling_state)
    viewer.start_pick("override")
    pts = fling_state.cloud.points
    viewer.click_ray(pts[0] + [0.0, 0.0, 0.5], (0.0, 0.0, -1.0))
    viewer.click_ray((0.45, 0.45, 0.5), (0.0, 0.0, -1.0))  # off the shirt: a grasp needs cloth
    assert isinstance(got[-1], Refused) and "missed the cloud" in got[-1].reason and "for the right" in got[-1].reason
    # A sweep starts where the click hits the pile, or on the table before it.
    viewer.update(fling_state.replace(task=GRANULAR, candidates=np.zeros((0, 2, 3), np.float32), rewards=None))
    viewer.start_pick("override")
    viewer.click_ray(pts[0] + [0.0, 0.0, 0.5], (0.0, 0.0, -1.0))
    assert any(np.array_equal(viewer.state.picked[0], p) for p in pts)
    viewer.undo_pick()
    viewer.click_ray((0.45, 0.45, 0.5), (0.0, 0.0, -1.0))
    np.testing.assert_allclose(viewer.state.picked[0], (0.45, 0.45, 0.0), atol=1e-6)


def test_side_panel_shows_task_step_mode_and_metric_history(viewer, rope_state):
    status = viewer.panel.status.content
    assert "rope" in status and "2 / 20" in status and "guided" in status
    assert "iou" in viewer.panel.metrics.content and "+0.100" in viewer.panel.metrics.content
    assert viewer.panel.plot.visible
    x, iou, cov, thr = viewer.panel.plot.data
    assert list(x) == [0, 1] and np.allclose(iou, [0.1, 0.2]) and np.allclose(thr, 0.7)
    viewer.set_state(
        metrics_history=[*rope_state.metrics_history, {"iou": 0.4, "coverage": 0.5, "emd": 0.02}]
    )
    assert len(viewer.panel.plot.data[0]) == 3


def test_updates_reuse_handles_and_resize_when_n_changes(viewer, rope_state):
    h = viewer.handles
    cloud, markers = h.cloud, h.markers
    viewer.update(rope_state.replace(candidates=rope_state.candidates + 0.01))
    assert viewer.handles.cloud is cloud and viewer.handles.markers is markers
    viewer.update(
        ViewerState(cloud=rope_state.cloud, task=rope_state.task, candidates=rope_state.candidates[:3])
    )
    assert len(viewer.handles.markers.batched_positions) == 3 and len(viewer.handles.labels) == 3
    viewer.update(ViewerState(cloud=rope_state.cloud, task=rope_state.task))
    assert viewer.handles.markers is None and viewer.handles.labels == []


def test_a_failing_listener_does_not_break_the_viewer(viewer, caplog):
    def boom(_):
        raise RuntimeError("listener bug")

    viewer.on_event(boom)
    with caplog.at_level(logging.ERROR, logger="console.viewer"):
        viewer.click_candidate(3)
    assert viewer.state.selected == 3 and "listener" in caplog.text
    viewer.remove_listener(boom)


def test_update_takes_only_a_viewer_state(viewer):
    with pytest.raises(TypeError, match="ViewerState"):
        viewer.update({"selected": 1})
