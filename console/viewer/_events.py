"""What the viewer tells its listeners: one frozen event per operator action in the browser.

Programmatic changes (``Viewer.update``, ``Viewer.set_selected``) never emit events, so an app
that mirrors a selection back into the viewer cannot start a feedback loop. Every event carries
the viewer's state after the action, so a listener can adopt it whole.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from console.viewer._state import PickPurpose, ViewerState

if TYPE_CHECKING:
    from hardware.primitives import Action


@dataclass(frozen=True, eq=False)
class CandidateSelected:
    """The operator clicked candidate ``index`` (outside ranking and picking)."""

    index: int
    state: ViewerState


@dataclass(frozen=True, eq=False)
class RankingChanged:
    """The ranking changed by a click, an undo or 'rest unrankable'.

    ranking: best first; unrankable: set aside; done: every candidate is judged."""

    ranking: tuple[int, ...]
    unrankable: tuple[int, ...]
    done: bool
    state: ViewerState


@dataclass(frozen=True, eq=False)
class PointsPicked:
    """The operator confirmed two picked cloud points (float32 (2, 3), first = first role).

    action: the task's validated action from those points, or None when the state has no task."""

    purpose: PickPurpose
    points: np.ndarray
    action: Action | None
    state: ViewerState


@dataclass(frozen=True, eq=False)
class PickCancelled:
    purpose: PickPurpose
    state: ViewerState


@dataclass(frozen=True, eq=False)
class Refused:
    """An operator action was refused (repeat ranking click, a click off the cloud, an
    override off the table); ``reason`` is also shown in the panel. The state did not change
    except for its message."""

    reason: str
    state: ViewerState


@dataclass(frozen=True, eq=False)
class FrameChosen:
    """The operator moved the review timeline's Step slider to ``frame`` (0 = before the first step;
    ``last`` = the final state, after the trial's last step)."""

    frame: int
    last: int
    state: ViewerState

    @property
    def final(self) -> bool:
        return self.frame == self.last


ViewerEvent = CandidateSelected | RankingChanged | PointsPicked | PickCancelled | Refused | FrameChosen
