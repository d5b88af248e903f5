"""Review mode: a slider over a recorded trial's states, each shown with the state after it."""

from __future__ import annotations

import numpy as np
import pytest

from console.viewer import ViewerInputError
from hardware.cloud import PointCloud


def frames_of(rope_state, k: int = 3):
    """k recorded states: the rope moved 2 cm further in x at each step."""
    pts, cols = rope_state.cloud.points, rope_state.cloud.colors
    return [rope_state.replace(cloud=PointCloud(pts + np.float32([0.02 * j, 0, 0]), cols), step=j) for j in range(k)]


def test_the_timeline_shows_each_state_with_the_one_after(viewer, rope_state):
    frames = frames_of(rope_state)
    assert not viewer.panel.review_folder.visible and viewer.handles.after is None
    viewer.set_timeline(frames)
    p, h = viewer.panel, viewer.handles
    assert p.review_folder.visible and p.timeline.max == 2 and p.timeline.value == 0
    assert np.array_equal(h.cloud.points, frames[0].cloud.points)
    assert np.array_equal(h.after.points, frames[1].cloud.points)
    assert viewer.state.mode == "review" and "Before step 1 of 2" in p.review.content
    viewer.show_frame(1)
    assert viewer.frame == 1 and p.timeline.value == 1 and viewer.state.step == 1
    assert np.array_equal(h.cloud.points, frames[1].cloud.points)
    assert np.array_equal(viewer.handles.after.points, frames[2].cloud.points)
    viewer.show_frame(9)  # clamped to the final state: nothing after it
    assert viewer.frame == 2 and viewer.handles.after is None and "Final state" in p.review.content


def test_the_slider_scrubs_and_an_empty_timeline_leaves_review(viewer, rope_state):
    viewer.set_timeline(frames_of(rope_state))

    class Moved:  # what viser passes when the operator drags the slider
        client = object()

    viewer.panel.timeline.value = 2
    viewer._on_timeline(Moved())
    assert viewer.frame == 2
    viewer.set_timeline([])
    assert not viewer.panel.review_folder.visible
    with pytest.raises(ViewerInputError, match="no recorded trial"):
        viewer.show_frame(0)
    with pytest.raises(TypeError, match="ViewerState"):
        viewer.set_timeline(["state"])
    with pytest.raises(ValueError, match="after must be"):
        rope_state.replace(after="cloud")


def test_dragging_the_slider_tells_the_listeners_and_the_program_does_not(viewer, rope_state):
    from console.viewer import FrameChosen

    chosen: list[FrameChosen] = []
    everything: list = []

    def on_frame(event: FrameChosen) -> None:
        chosen.append(event)

    viewer.on_frame(on_frame)
    viewer.on_event(everything.append)

    class Dragged:  # what viser passes when the operator drags the slider
        client = object()

    class Programmatic:  # a value set by the program (show_frame moves the slider too)
        client = None

    assert viewer.scrub(1) == -1 and chosen == []  # no timeline: nothing to scrub
    viewer.set_timeline(frames_of(rope_state))
    viewer.show_frame(1)
    viewer._on_timeline(Programmatic())
    assert chosen == [] and everything == []  # programmatic changes emit nothing
    viewer.panel.timeline.value = 2
    viewer._on_timeline(Dragged())
    [e] = chosen
    assert (e.frame, e.last, e.final) == (2, 2, True) and viewer.frame == 2 and e.state is viewer.state
    viewer.panel.timeline.value = 0
    viewer._on_timeline(Dragged())
    assert [(c.frame, c.final) for c in chosen] == [(2, True), (0, False)] and everything == chosen
    viewer.remove_listener(on_frame)
    viewer.scrub(1)
    assert len(chosen) == 2 and len(everything) == 3
