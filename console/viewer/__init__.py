"""The operator's 3-D viewer (viser): one ``ViewerState`` rendered, clicks turned into events.

    from console.viewer import Viewer, ViewerState
    viewer = Viewer(ViewerState(cloud=cloud, task=task, candidates=cands, rewards=r), port=0)
    viewer.on_select(lambda i: table.select(i))   # browser -> app
    viewer.set_selected(3)                        # app -> browser (no event back)

See docs/decisions/0060-0064 and 0072-0074 for the decisions.
"""

from console.viewer._events import (
    CandidateSelected,
    FrameChosen,
    PickCancelled,
    PointsPicked,
    RankingChanged,
    Refused,
    ViewerEvent,
)
from console.viewer._plan import PlanSketch, PlanSketcher
from console.viewer._state import (
    ViewerInputError,
    ViewerState,
    nearest_point_to_ray,
    pick_surface,
    ray_table_point,
)
from console.viewer._viewer import PanelHandles, SceneHandles, Viewer

__all__ = [
    "CandidateSelected",
    "FrameChosen",
    "PickCancelled",
    "PointsPicked",
    "RankingChanged",
    "Refused",
    "PanelHandles",
    "PlanSketch",
    "PlanSketcher",
    "SceneHandles",
    "Viewer",
    "ViewerEvent",
    "ViewerInputError",
    "ViewerState",
    "nearest_point_to_ray",
    "pick_surface",
    "ray_table_point",
]
