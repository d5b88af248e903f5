"""The annotated a0 in the viewer: part of the state, drawn as its own glyph, named in the panel."""

from __future__ import annotations

import numpy as np
import pytest

from console.viewer import ViewerState
from console.viewer._viewer import A0_COLOR, PICK_BRIDGE
from hardware.tasks import ROPE
from tests.console.viewer.conftest import ring_candidates

A0 = np.array([[-0.1, 0.05, 0.01], [0.12, -0.02, 0.01]], np.float32)


def test_a0_is_validated_with_the_state():
    s = ViewerState(task=ROPE, candidates=ring_candidates(4), a0=A0, a0_better=True)
    np.testing.assert_array_equal(s.a0, A0)
    assert not s.a0.flags.writeable
    with pytest.raises(ValueError, match=r"a0 must be finite with shape \(2, 3\)"):
        ViewerState(a0=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="a0 must be finite"):
        ViewerState(a0=[[np.nan, 0, 0], [0, 0, 0]])
    with pytest.raises(ValueError, match="a0_better is set but there is no a0"):
        ViewerState(a0_better=True)


def test_a0_is_drawn_above_its_points_and_labelled(viewer):
    assert viewer.handles.a0_line is None and viewer.handles.a0_label is None
    viewer.set_state(a0=A0, mode="ranking")
    line = viewer.handles.a0_line
    seg = np.asarray(line.points)
    assert seg.shape == (3, 2, 3)
    np.testing.assert_allclose(seg[0, 0], A0[0])  # up from the first point ...
    np.testing.assert_allclose(seg[1, 1], A0[1] + [0, 0, PICK_BRIDGE])  # ... across ...
    np.testing.assert_allclose(seg[2, 1], A0[1])  # ... and down onto the second
    assert tuple(np.asarray(line.colors).reshape(-1, 3)[0]) == A0_COLOR
    assert viewer.handles.a0_label.text == "a0"
    assert "**a0** annotated" in viewer.panel.ranking.content
    viewer.set_state(a0_better=True)
    assert viewer.handles.a0_label.text == "a0 (better than all)"
    assert "judged better than every candidate" in viewer.panel.ranking.content
    viewer.set_state(a0=None, a0_better=False)
    assert viewer.handles.a0_line is None and viewer.handles.a0_label is None
    assert "**a0** not annotated yet" in viewer.panel.ranking.content
