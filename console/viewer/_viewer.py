"""``Viewer``: renders a ``ViewerState`` into a viser server and turns clicks into events.

Design (see docs/decisions/0060-viewer-one-frozen-state.md and the viewer decisions after it):
* The state is the single source of truth. ``update(state)`` re-renders by assigning to
  handles created once (a point cloud, three batched meshes for all candidates, labels, GUI
  elements); handles are re-created only when an instance count changes.
* Operator actions in the browser go through the pure transitions of ``ViewerState`` and are
  delivered to listeners as events, after the viewer's lock is released, on viser's thread.
* Nothing here needs the internet: the client build ships in the viser wheel, the share
  button is hidden and the share-URL request handler is replaced by a refusal.
"""

from __future__ import annotations

import contextlib
import io
import logging
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
import viser

from console.judgement import Refusal
from console.viewer import _glyphs as g
from console.viewer._events import (
    CandidateSelected,
    FrameChosen,
    PickCancelled,
    PointsPicked,
    RankingChanged,
    Refused,
    ViewerEvent,
)
from console.viewer._labels import leader_segments, spread_labels
from console.viewer._plan import PlanSketch
from console.viewer._state import (
    METRIC_NAMES,
    SURFACE_WORDS,
    PickPurpose,
    ViewerState,
    nearest_point_to_ray,
    pick_surface,
    ray_table_point,
)
from hardware.primitives import PrimitiveKind
from hardware.tasks import TABLE

logger = logging.getLogger("console.viewer")

LOOPBACK = ("127.0.0.1", "localhost", "::1")
CLOUD_FALLBACK = np.array([200, 80, 60], np.uint8)  # a cloud without colours
TARGET_COLOR = (40, 190, 90)
TARGET_MAX_POINTS = 1200
PICK_BRIDGE = 0.04  # height (m) of the line joining two picked points
A0_COLOR = (220, 20, 60)  # the annotated optimal action: a colour no candidate or pick uses
WORKSPACE_COLOR = (60, 100, 200)
LEADER_COLOR = (90, 90, 90)  # glyph-to-label lines
PLAN_COLORS = ((0, 160, 200), (150, 60, 200))  # the checked plan, per arm in the cell's order (left, right)
ARM_SLOTS = ("left", "right")  # the shipped cell's arm names: each arm keeps its colour
ARM_DIM = 0.55  # the arm chains are drawn darker than their tool paths
TABLE_COLOR = (214, 210, 200)
CLOUD_POINT_SIZE = 0.005
AFTER_COLOR = (255, 150, 40)  # review mode: the state after the step, over the one before
DEFAULT_CAMERA = ((0.12, -0.78, 0.72), (0.12, -0.02, 0.0))  # position, look_at (m); x offset clears the panel
DEFAULT_FOV_DEG = 55.0

F = TypeVar("F", bound=Callable[..., Any])


def warn_if_exposed(host: str) -> bool:
    """Log a warning when ``host`` is not a loopback address; returns whether it warned."""
    if host in LOOPBACK:
        return False
    logger.warning(
        "viewer bound to %s: viser has no authentication, anyone who can reach this address "
        "can watch the cell and click candidates; bind to 127.0.0.1 unless you need otherwise",
        host,
    )
    return True


@contextlib.contextmanager
def _quiet(enabled: bool) -> Iterator[None]:
    """Swallow viser's banner prints (rich panel on start, 'Server stopped'), which would
    draw over a Textual screen."""
    if not enabled:
        yield
        return
    with contextlib.redirect_stdout(io.StringIO()):
        yield


@dataclass
class SceneHandles:
    """The viser handles the viewer keeps; tests read their props (colours, positions).

    markers / shafts / heads: batched meshes, instance i of shafts and heads = candidate i;
    labels: one per candidate, spread apart (``spread_labels``); leaders: lines from a glyph to
    its label where the label had to move (None when none moved).
    plan_path / plan_arms: the selected candidate's checked plan (tool path per arm, the arms'
    chains at the start pose; colours per arm, ``PLAN_COLORS``); None when there is none.
    ``markers_of[j]`` is the candidate of marker instance j (fling has two markers each).
    candidate_colors: (n, 3) uint8 sRGB, the colour each candidate is meant to appear in; the
    meshes' ``batched_colors`` hold the same colours in linear RGB (see ``srgb_to_linear``).
    """

    cloud: viser.PointCloudHandle | None = None
    after: viser.PointCloudHandle | None = None
    target: viser.PointCloudHandle | None = None
    table: viser.BoxHandle | None = None
    workspace: viser.LineSegmentsHandle | None = None
    markers: viser.BatchedMeshHandle | None = None
    shafts: viser.BatchedMeshHandle | None = None
    heads: viser.BatchedMeshHandle | None = None
    halo: viser.BatchedMeshHandle | None = None
    labels: list[viser.LabelHandle] = field(default_factory=list)
    leaders: viser.LineSegmentsHandle | None = None
    picks: viser.BatchedMeshHandle | None = None
    pick_line: viser.LineSegmentsHandle | None = None
    pick_labels: list[viser.LabelHandle] = field(default_factory=list)
    a0_line: viser.LineSegmentsHandle | None = None
    plan_path: viser.LineSegmentsHandle | None = None
    plan_arms: viser.LineSegmentsHandle | None = None
    plan_of: PlanSketch | None = None
    a0_label: viser.LabelHandle | None = None
    markers_of: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    candidate_colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    glyph_key: tuple = ()


@dataclass
class PanelHandles:
    """The side panel's viser GUI handles (markdown ``.content``, buttons ``.disabled``,
    folders ``.visible``, the metric plot ``.data``); tests and the app may read them."""

    status: Any = None
    message: Any = None
    legend_bar: Any = None
    legend: Any = None
    selected: Any = None
    safety: Any = None
    ranking_folder: Any = None
    ranking: Any = None
    undo: Any = None
    rest: Any = None
    pick_folder: Any = None
    pick: Any = None
    confirm: Any = None
    undo_pick: Any = None
    cancel: Any = None
    show_target: Any = None
    colors: Any = None
    metrics: Any = None
    plot: Any = None
    review_folder: Any = None
    timeline: Any = None
    review: Any = None


class Viewer:
    """The operator's 3-D view of one step, served by viser at ``url``.

    host: bind address; 127.0.0.1 unless told otherwise (viser has no authentication, so
        any other address logs a warning). port: preferred port; viser moves to the next free
        one, read the real one with ``get_port()`` (0 = any free port).
    quiet: keep viser's banner off stdout (it would draw over a Textual screen).
    """

    def __init__(
        self,
        state: ViewerState | None = None,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        label: str = "deformpam",
        quiet: bool = True,
    ) -> None:
        warn_if_exposed(host)
        self._host = host
        self.requested_port = int(port)
        self._quiet = quiet
        self._lock = threading.RLock()
        self._listeners: list[Callable[[ViewerEvent], None]] = []
        self._closed = False
        with _quiet(quiet):
            self._server = viser.ViserServer(host=host, port=port, label=label, verbose=not quiet)
        try:
            # The share URL is the one feature that reaches the internet: hide its button and
            # refuse the request a client could still send (the handler looks it up by name).
            self._server.request_share_url = self._refuse_share_url  # type: ignore[method-assign]
            self._server.gui.configure_theme(show_share_button=False, control_width="medium")
            self.set_camera(*DEFAULT_CAMERA, fov_deg=DEFAULT_FOV_DEG)
            # Dimmer image-based light keeps shaded glyphs close to their colour-map colour;
            # no shadows, they only clutter a table-top view.
            self._server.scene.configure_environment_map("warehouse", environment_intensity=0.3)
            self._server.scene.configure_default_lights(enabled=True, cast_shadow=False)
            self._h = SceneHandles()
            self._scene_click_on = False
            self._build_gui()
            self._build_static_scene()
            self._state = ViewerState()
            self._rendered: ViewerState | None = None
            self.update(state if state is not None else ViewerState())
        except BaseException:
            self.close()  # never leave a listening server behind a failed constructor
            raise

    # ----- server -------------------------------------------------------------------------
    @property
    def server(self) -> viser.ViserServer:
        return self._server

    def get_port(self) -> int:
        """The port actually bound (viser moves on when the preferred one is taken)."""
        return self._server.get_port()

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self._host in ("0.0.0.0", "::") else self._host
        return f"http://{host}:{self.get_port()}/"

    @property
    def port_note(self) -> str:
        """"" on the requested port (or any, for port 0); else a sentence saying where the viewer went,
        since a URL read elsewhere (the README, another console's) would show another cell."""
        if self.requested_port in (0, self.get_port()):
            return ""
        return f"port {self.requested_port} was taken: the viewer is on port {self.get_port()}"

    def close(self) -> None:
        """Stop the server (idempotent)."""
        if self._closed:
            return
        self._closed = True
        with _quiet(self._quiet):
            self._server.stop()

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _refuse_share_url(self, *args: Any, **kwargs: Any) -> None:
        logger.warning("share URL refused: the viewer stays on the local network")
        return None

    def set_camera(
        self,
        position: tuple[float, float, float],
        look_at: tuple[float, float, float],
        fov_deg: float | None = None,
    ) -> None:
        """Camera pose for new browser tabs and every connected one (z is up)."""
        cam = self._server.initial_camera
        cam.position = position
        cam.look_at = look_at
        cam.up = (0.0, 0.0, 1.0)
        if fov_deg is not None:
            cam.fov = float(np.deg2rad(fov_deg))
        for client in self._server.get_clients().values():
            client.camera.position = position
            client.camera.look_at = look_at
            if fov_deg is not None:
                client.camera.fov = float(np.deg2rad(fov_deg))

    # ----- listeners ----------------------------------------------------------------------
    def on_event(self, callback: F) -> F:
        """Call ``callback(event)`` for every operator action (any ``ViewerEvent``).

        Called on viser's worker thread for browser clicks (a Textual app should hand it on
        with ``App.call_from_thread``), after the viewer's lock is released, so the callback
        may call back into the viewer."""
        self._listeners.append(callback)
        return callback

    def on_select(self, callback: Callable[[int], None]) -> Callable[[int], None]:
        """Call ``callback(index)`` when the operator clicks a candidate to select it."""

        def relay(e: ViewerEvent) -> None:
            if isinstance(e, CandidateSelected):
                callback(e.index)

        relay.__wrapped__ = callback  # type: ignore[attr-defined]
        self._listeners.append(relay)
        return callback

    def on_ranking(self, callback: Callable[[RankingChanged], None]) -> Callable[[RankingChanged], None]:
        """Call ``callback(event)`` whenever the ranking changes (click, undo, rest unrankable)."""
        return self._on_type(RankingChanged, callback)

    def on_pick(self, callback: Callable[[PointsPicked], None]) -> Callable[[PointsPicked], None]:
        """Call ``callback(event)`` when the operator confirms two picked points."""
        return self._on_type(PointsPicked, callback)

    def on_frame(self, callback: Callable[[FrameChosen], None]) -> Callable[[FrameChosen], None]:
        """Call ``callback(event)`` when the operator moves the review timeline's Step slider."""
        return self._on_type(FrameChosen, callback)

    def _on_type(self, cls: type, callback: F) -> F:
        def relay(e: ViewerEvent) -> None:
            if isinstance(e, cls):
                callback(e)

        relay.__wrapped__ = callback  # type: ignore[attr-defined]
        self._listeners.append(relay)
        return callback

    def remove_listener(self, callback: Callable) -> None:
        self._listeners = [
            f
            for f in self._listeners
            if f is not callback and getattr(f, "__wrapped__", None) is not callback
        ]

    def _emit(self, events: list[ViewerEvent]) -> None:
        for e in events:
            for cb in list(self._listeners):
                try:
                    cb(e)
                except Exception:  # a broken listener must not break the viewer
                    logger.exception("viewer listener %r failed on %s", cb, type(e).__name__)

    # ----- state (programmatic: no events) -------------------------------------------------
    @property
    def state(self) -> ViewerState:
        return self._state

    @property
    def handles(self) -> SceneHandles:
        """The scene's viser handles (read their props; do not assign)."""
        return self._h

    @property
    def panel(self) -> PanelHandles:
        """The side panel's GUI handles."""
        return self._p

    def update(self, state: ViewerState) -> None:
        """Show ``state`` (replaces the whole state; no events are emitted)."""
        if not isinstance(state, ViewerState):
            raise TypeError(f"update() takes a ViewerState, got {type(state).__name__}")
        with self._lock:
            self._state = state
            self._render(state)

    def set_state(self, **changes: Any) -> ViewerState:
        """Change some fields of the current state and show it; returns the new state."""
        with self._lock:
            new = self._state.replace(**changes)
            self.update(new)
            return new

    def set_selected(self, index: int | None) -> None:
        """Select (highlight) candidate ``index`` from the app side; emits no event."""
        with self._lock:
            self.update(self._state.select(index))

    def start_ranking(self) -> None:
        """Begin a fresh ranking in the viewer (clicks then rank, best first)."""
        with self._lock:
            self.update(self._state.start_ranking())

    def start_pick(self, purpose: PickPurpose = "override") -> None:
        """Begin picking two cloud points for an override or the a0 annotation."""
        with self._lock:
            self.update(self._state.start_pick(purpose))

    # ----- review: a recorded trial's states on a timeline -------------------------------
    def set_timeline(self, frames: Any) -> None:
        """Review a recorded trial: ``frames`` are its states (``ViewerState``) before each step, then
        the final one. A "Step" slider scrubs through them; each shows the state before the step and,
        over it, the cloud after (``ViewerState.after``). An empty sequence leaves review."""
        frames = tuple(frames)
        if any(not isinstance(f, ViewerState) for f in frames):
            raise TypeError("set_timeline() takes ViewerState frames")
        with self._lock:
            self._frames = frames
            self._p.review_folder.visible = bool(frames)
            if frames:
                self._p.timeline.max = max(len(frames) - 1, 1)
                self._p.timeline.disabled = len(frames) < 2
                self.show_frame(0)

    @property
    def frame(self) -> int:
        """The timeline position shown (0 = before the first step)."""
        return self._frame

    def show_frame(self, i: int) -> None:
        """Show timeline position ``i``: the state before step ``i + 1`` with the state after it."""
        with self._lock:
            if not self._frames:
                raise Refusal("no recorded trial to review")
            i = int(min(max(i, 0), len(self._frames) - 1))
            self._frame = i
            nxt = self._frames[i + 1] if i + 1 < len(self._frames) else None
            last = len(self._frames) - 1
            self.update(self._frames[i].replace(after=None if nxt is None else nxt.cloud, mode="review"))
            self._p.timeline.value = i
            text = (f"Before step {i + 1} of {last}; after it in orange." if nxt is not None
                    else f"Final state, after {last} step(s).")
            self._p.review.content = text

    # ----- operator actions (what browser clicks and buttons do; these emit events) ---------
    def scrub(self, i: int) -> int:
        """What dragging the Step slider to ``i`` does: show that timeline position (``show_frame``) and
        tell the listeners (``FrameChosen``), so a review screen can select the same step. Returns the
        position shown (clamped); without a timeline nothing happens (-1)."""
        with self._lock:
            if not self._frames:
                return -1
            self.show_frame(i)
            event = FrameChosen(self._frame, len(self._frames) - 1, self._state)
        self._emit([event])
        return event.frame

    def _operate(self, fn: Callable[[ViewerState], tuple[ViewerState, list[ViewerEvent]]]) -> ViewerState:
        with self._lock:
            old = self._state
            try:
                new, events = fn(old)
            except Refusal as exc:
                new = old.replace(message=str(exc))
                events = [Refused(str(exc), new)]
            self._state = new
            self._render(new)
        self._emit(events)
        return new

    def click_candidate(self, index: int) -> ViewerState:
        """What a click on candidate ``index`` does: rank it while ranking, ignore it while
        picking points (the click lands on the cloud instead), otherwise select it."""

        def act(s: ViewerState) -> tuple[ViewerState, list[ViewerEvent]]:
            if s.picking is not None:
                return s, []
            if s.ranking_active:
                new = s.rank(index)
                return new, [RankingChanged(new.ranking, new.unrankable, new.ranking_done, new)]
            new = s.select(index)
            return new, [CandidateSelected(int(index), new)]

        return self._operate(act)

    def click_ray(self, origin, direction) -> ViewerState:
        """What a click on the scene does while picking: the next point on its surface
        (``pick_surface``): the cloud point nearest the ray, or where the ray meets the table."""

        def act(s: ViewerState) -> tuple[ViewerState, list[ViewerEvent]]:
            if s.picking is None:
                return s, []
            if s.cloud is None:
                raise Refusal("there is no cloud to pick points on")
            k = min(len(s.picked), 1)
            surface = pick_surface(s.kind, k)
            point = None
            if surface in ("object", "either"):
                i = nearest_point_to_ray(s.cloud.points, origin, direction)
                point = None if i is None else s.cloud.points[i]
            if point is None and surface in ("table", "either"):
                point = ray_table_point(origin, direction)
            if point is None:
                where = "cloud: click on a point of the object" if surface == "object" else "table: click on its top"
                raise Refusal(f"the click missed the {where} for the {s.role(k)}")
            return s.add_pick(point), []

        return self._operate(act)

    def undo_rank(self) -> ViewerState:
        """The 'Undo last' button: undo the last ranking click (or the 'rest unrankable')."""

        def act(s: ViewerState) -> tuple[ViewerState, list[ViewerEvent]]:
            new = s.undo_rank()
            return new, [RankingChanged(new.ranking, new.unrankable, new.ranking_done, new)]

        return self._operate(act)

    def rest_unrankable(self) -> ViewerState:
        """The 'Rest unrankable' button: set aside what is not ranked; the ranking is done."""

        def act(s: ViewerState) -> tuple[ViewerState, list[ViewerEvent]]:
            new = s.rest_unrankable()
            return new, [RankingChanged(new.ranking, new.unrankable, new.ranking_done, new)]

        return self._operate(act)

    def undo_pick(self) -> ViewerState:
        return self._operate(lambda s: (s.undo_pick(), []))

    def confirm_pick(self) -> ViewerState:
        """The 'Confirm' button: emit the two points (validated against the task's workspace)."""

        def act(s: ViewerState) -> tuple[ViewerState, list[ViewerEvent]]:
            if s.picking is None:
                raise Refusal("not picking points now")
            if len(s.picked) != 2:
                raise Refusal(f"pick two points first ({len(s.picked)} picked)")
            action = None
            if s.task is not None:
                try:
                    action = s.task.make_action(s.picked)
                except ValueError as exc:
                    raise Refusal(f"{s.picking} refused: {exc}") from None
            points = s.picked.copy()
            new = s.end_pick(f"{s.picking} points confirmed")
            return new, [PointsPicked(s.picking, points, action, new)]

        return self._operate(act)

    def cancel_pick(self) -> ViewerState:
        def act(s: ViewerState) -> tuple[ViewerState, list[ViewerEvent]]:
            if s.picking is None:
                return s, []
            new = s.end_pick(f"{s.picking} cancelled")
            return new, [PickCancelled(s.picking, new)]

        return self._operate(act)

    def candidate_at(self, handle: Any, instance_index: int | None) -> int | None:
        """The candidate a click on ``handle`` (instance ``instance_index``) means."""
        h = self._h
        if instance_index is None:
            return None
        if handle is h.markers and 0 <= instance_index < len(h.markers_of):
            return int(h.markers_of[instance_index])
        if handle is h.shafts or handle is h.heads:
            return int(instance_index) if 0 <= instance_index < self._state.n else None
        return None

    # ----- viser callbacks -----------------------------------------------------------------
    def _on_glyph_click(self, event: Any) -> None:
        i = self.candidate_at(event.target, event.instance_index)
        if i is not None:
            self.click_candidate(i)

    def _on_scene_click(self, event: Any) -> None:
        self.click_ray(event.ray_origin, event.ray_direction)

    def _on_gui(self, fn: Callable[[], Any]) -> Callable[[Any], None]:
        def cb(event: Any) -> None:
            if getattr(event, "client", None) is None:  # a programmatic value change
                return
            fn()

        return cb

    def _on_timeline(self, event: Any) -> None:
        if getattr(event, "client", None) is None or not self._frames:
            return  # a programmatic value change (show_frame sets the slider): no event
        self.scrub(int(round(self._p.timeline.value)))

    def _on_display(self, _event: Any) -> None:
        if getattr(_event, "client", None) is None:
            return
        mode = "height" if self._p.colors.value == "height" else "true"
        self._operate(lambda s: (s.replace(show_target=bool(self._p.show_target.value), color_mode=mode), []))

    # ----- building ------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self._server.gui
        self._p = PanelHandles()
        self._p.status = gui.add_markdown("")
        self._p.message = gui.add_markdown("")
        with gui.add_folder("Candidates"):
            self._p.legend_bar = gui.add_image(g.colorbar(), label="reward", format="png")
            self._p.legend = gui.add_markdown("")
            self._p.selected = gui.add_markdown("")
            self._p.safety = gui.add_markdown("")
        self._p.ranking_folder = gui.add_folder("Ranking", visible=False)
        with self._p.ranking_folder:
            self._p.ranking = gui.add_markdown("")
            self._p.undo = gui.add_button("Undo last", icon=viser.Icon.ARROW_BACK_UP)
            self._p.rest = gui.add_button("Rest unrankable", icon=viser.Icon.CHECKS)
        self._p.pick_folder = gui.add_folder("Pick points", visible=False)
        with self._p.pick_folder:
            self._p.pick = gui.add_markdown("")
            self._p.confirm = gui.add_button("Confirm", icon=viser.Icon.CHECK, color="green")
            self._p.undo_pick = gui.add_button("Undo point", icon=viser.Icon.ARROW_BACK_UP)
            self._p.cancel = gui.add_button("Cancel", icon=viser.Icon.X, color="red")
        with gui.add_folder("Display"):
            self._p.show_target = gui.add_checkbox("Target overlay", initial_value=True)
            self._p.colors = gui.add_dropdown("Cloud colours", ("true", "height"), initial_value="true")
        self._p.review_folder = gui.add_folder("Review", visible=False)
        with self._p.review_folder:
            self._p.timeline = gui.add_slider("Step", min=0, max=1, step=1, initial_value=0)
            self._p.review = gui.add_markdown("")
        self._frames: tuple[ViewerState, ...] = ()
        self._frame = 0
        with gui.add_folder("Metrics"):
            self._p.metrics = gui.add_markdown("")
            self._p.plot = gui.add_uplot(
                data=(np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1)),
                series=(
                    viser.uplot.Series(label="step"),
                    viser.uplot.Series(label="iou", stroke="#1f77b4", width=2),
                    viser.uplot.Series(label="coverage", stroke="#ff7f0e", width=2),
                    viser.uplot.Series(label="success", stroke="#2ca02c", width=1, dash=[6, 4]),
                ),
                scales={
                    "x": viser.uplot.Scale(time=False, auto=True),
                    "y": viser.uplot.Scale(range=(0.0, 1.0)),
                },
                legend=viser.uplot.Legend(show=True),
                aspect=1.6,
                visible=False,
            )
        self._p.undo.on_click(self._on_gui(self.undo_rank))
        self._p.rest.on_click(self._on_gui(self.rest_unrankable))
        self._p.confirm.on_click(self._on_gui(self.confirm_pick))
        self._p.undo_pick.on_click(self._on_gui(self.undo_pick))
        self._p.cancel.on_click(self._on_gui(self.cancel_pick))
        self._p.show_target.on_update(self._on_display)
        self._p.timeline.on_update(self._on_timeline)
        self._p.colors.on_update(self._on_display)
        self._gui_text: dict[str, str] = {}

    def _build_static_scene(self) -> None:
        scene = self._server.scene
        lo, hi = np.asarray(TABLE.lo), np.asarray(TABLE.hi)
        thick = 0.02
        self._h.table = scene.add_box(
            "/table",
            color=TABLE_COLOR,
            dimensions=(float(hi[0] - lo[0]), float(hi[1] - lo[1]), thick),
            position=(float(lo[0] + hi[0]) / 2, float(lo[1] + hi[1]) / 2, float(hi[2]) - thick / 2 - 0.001),
            cast_shadow=False,
            receive_shadow=False,
        )
        sv, sf = g.unit_sphere()
        self._h.halo = scene.add_batched_meshes_simple(
            "/candidates/halo",
            sv,
            sf,
            batched_wxyzs=np.tile([1.0, 0, 0, 0], (2, 1)),
            batched_positions=np.zeros((2, 3)),
            batched_scales=np.full(2, g.MARKER_R * g.HALO_SCALE),
            batched_colors=g.srgb_to_linear(g.HIGHLIGHT),
            opacity=0.45,
            cast_shadow=False,
            receive_shadow=False,
            lod="off",
            visible=False,
        )
        # Not clickable on purpose: the client raycasts only clickable nodes, so the halo never
        # steals a click meant for a neighbouring candidate.

    # ----- rendering -----------------------------------------------------------------------
    def _render(self, s: ViewerState) -> None:
        if self._closed:
            return
        with self._server.atomic():
            self._render_cloud(s)
            self._render_after(s)
            self._render_target(s)
            self._render_workspace(s)
            self._render_glyphs(s)
            self._render_picks(s)
            self._render_a0(s)
            self._render_plan(s)
            self._render_panel(s)
            self._sync_scene_click(s)
        self._rendered = s

    def _render_cloud(self, s: ViewerState) -> None:
        h = self._h
        if s.cloud is None or len(s.cloud) == 0:
            if h.cloud is not None:
                h.cloud.visible = False
            return
        pts = s.cloud.points
        if s.color_mode == "height":
            cols = g.height_colors(pts)
        elif s.cloud.colors is not None:
            cols = s.cloud.colors
        else:
            cols = np.broadcast_to(CLOUD_FALLBACK, pts.shape)
        if h.cloud is None or len(h.cloud.points) != len(pts):
            if h.cloud is not None:
                h.cloud.remove()
            h.cloud = self._server.scene.add_point_cloud(
                "/cloud",
                pts,
                np.ascontiguousarray(cols),
                point_size=CLOUD_POINT_SIZE,
                point_shape="circle",
                precision="float32",
            )
            return
        h.cloud.points = pts
        h.cloud.colors = np.ascontiguousarray(cols)
        h.cloud.visible = True

    def _render_after(self, s: ViewerState) -> None:
        """Review's after-view: the next state's cloud in one colour, so what moved stands out."""
        h = self._h
        if s.after is None or len(s.after) == 0:
            if h.after is not None:
                h.after.remove()
                h.after = None
            return
        if h.after is not None and len(h.after.points) == len(s.after):
            h.after.points = s.after.points
            return
        if h.after is not None:
            h.after.remove()
        h.after = self._server.scene.add_point_cloud(
            "/after", s.after.points, AFTER_COLOR, point_size=CLOUD_POINT_SIZE * 0.8, point_shape="circle",
            precision="float32",
        )  # fmt: skip

    def _render_target(self, s: ViewerState) -> None:
        h = self._h
        prev = self._rendered
        same = (
            prev is not None
            and h.target is not None
            and prev.target is s.target
            and prev.task is s.task
            and (s.task is None or s.task.align != "centroid" or prev.cloud is s.cloud)
        )
        if not same:
            tgt = s.target_points
            if tgt is None:
                if h.target is not None:
                    h.target.remove()
                    h.target = None
            else:
                if len(tgt) > TARGET_MAX_POINTS:  # an overlay, not data: keep it light and see-through
                    tgt = tgt[np.linspace(0, len(tgt) - 1, TARGET_MAX_POINTS).astype(int)]
                tgt = tgt.copy()
                tgt[:, 2] = np.minimum(tgt[:, 2], 0.0) + 0.0005  # on the table, under the cloud
                if h.target is None or len(h.target.points) != len(tgt):
                    if h.target is not None:
                        h.target.remove()
                    h.target = self._server.scene.add_point_cloud(
                        "/target", tgt, TARGET_COLOR, point_size=0.005, point_shape="circle",
                        precision="float32", point_shading="flat",
                    )  # fmt: skip
                else:
                    h.target.points = tgt
        if h.target is not None:
            h.target.visible = bool(s.show_target)

    def _render_workspace(self, s: ViewerState) -> None:
        h = self._h
        if s.task is None:
            if h.workspace is not None:
                h.workspace.visible = False
            return
        edges = g.box_edges(s.task.workspace.lo, s.task.workspace.hi)
        if h.workspace is None:
            h.workspace = self._server.scene.add_line_segments(
                "/workspace", edges, WORKSPACE_COLOR, thickness=2.0, thickness_units="screen"
            )
        else:
            h.workspace.points = edges
        h.workspace.visible = True

    def _render_glyphs(self, s: ViewerState) -> None:
        h = self._h
        scene = self._server.scene
        n, kind = s.n, s.kind
        key = (n, kind)
        if key != h.glyph_key:
            for handle in (h.markers, h.shafts, h.heads):
                if handle is not None:
                    handle.remove()
            h.markers = h.shafts = h.heads = None
            h.markers_of = np.zeros(0, int)
            h.glyph_key = key
        if n == 0 or kind is None:
            h.halo.visible = False
            self._sync_labels([], np.zeros((0, 3)))
            self._sync_leaders(np.zeros((0, 2, 3), np.float32))
            return
        lay = g.layout(s.candidates, kind, s.selected)
        unsafe = np.array([s.is_unsafe(i) for i in range(n)], bool)
        h.candidate_colors = g.candidate_colors(s.rewards, unsafe)
        cols = g.srgb_to_linear(h.candidate_colors)
        if h.markers is None:
            sv, sf = g.unit_sphere()
            cv, cf = g.unit_cylinder()
            kv, kf = g.unit_cone()
            common = dict(cast_shadow=False, receive_shadow=False, lod="off", material="toon3")
            h.markers = scene.add_batched_meshes_simple(
                "/candidates/markers", sv, sf, batched_wxyzs=np.tile([1.0, 0, 0, 0], (len(lay.marker_pos), 1)),
                batched_positions=lay.marker_pos, batched_scales=lay.marker_scale,
                batched_colors=cols[lay.markers_of], **common,
            )  # fmt: skip
            h.shafts = scene.add_batched_meshes_simple(
                "/candidates/shafts", cv, cf, batched_wxyzs=lay.shaft_wxyz, batched_positions=lay.shaft_pos,
                batched_scales=lay.shaft_scale, batched_colors=cols, **common,
            )  # fmt: skip
            h.heads = scene.add_batched_meshes_simple(
                "/candidates/heads", kv, kf, batched_wxyzs=lay.head_wxyz, batched_positions=lay.head_pos,
                batched_scales=lay.head_scale, batched_colors=cols, visible=lay.has_heads, **common,
            )  # fmt: skip
            for handle in (h.markers, h.shafts, h.heads):
                handle.on_click(self._on_glyph_click)
        else:
            h.markers.batched_positions = lay.marker_pos
            h.markers.batched_scales = lay.marker_scale
            h.markers.batched_colors = cols[lay.markers_of]
            h.shafts.batched_positions = lay.shaft_pos
            h.shafts.batched_wxyzs = lay.shaft_wxyz
            h.shafts.batched_scales = lay.shaft_scale
            h.shafts.batched_colors = cols
            h.heads.batched_positions = lay.head_pos
            h.heads.batched_wxyzs = lay.head_wxyz
            h.heads.batched_scales = lay.head_scale
            h.heads.batched_colors = cols
        h.markers_of = lay.markers_of
        if s.selected is not None:
            c = s.candidates[s.selected]
            r = (g.GRASP_R if kind is PrimitiveKind.FLING else g.MARKER_R) * 1.6 * g.HALO_SCALE
            h.halo.batched_positions = c
            h.halo.batched_scales = np.full(2, r, np.float32)
            h.halo.visible = True
        else:
            h.halo.visible = False
        order = ([s.selected] if s.selected is not None else []) + [i for i in range(n) if i != s.selected]
        pos = spread_labels(lay.label_pos, order=order)
        self._sync_labels([self._label_text(s, i) for i in range(n)], pos)
        self._sync_leaders(leader_segments(lay.label_pos - np.float32([0, 0, g.LABEL_LIFT]), lay.label_pos, pos))

    @staticmethod
    def _label_text(s: ViewerState, i: int) -> str:
        text = f"[{i}]"
        if s.ranking_active or s.ranking or s.unrankable:
            if i in s.ranking:
                text += f" rank {s.ranking.index(i) + 1}"
            elif i in s.unrankable:
                text += " unrankable"
        else:
            ranks = s.reward_ranks
            if ranks is not None:
                text += f" #{ranks[i]}"
        if s.is_unsafe(i):
            text += " ✗ unsafe"
        if s.selected == i:
            text = "▶ " + text
        return text

    def _sync_labels(self, texts: list[str], positions: np.ndarray) -> None:
        labels = self._h.labels
        while len(labels) > len(texts):
            labels.pop().remove()
        for i, (text, pos) in enumerate(zip(texts, positions, strict=True)):
            if i < len(labels):
                labels[i].text = text
                labels[i].position = tuple(float(v) for v in pos)
            else:
                labels.append(
                    self._server.scene.add_label(
                        f"/candidates/label_{i}",
                        text,
                        position=tuple(float(v) for v in pos),
                        anchor="bottom-center",
                        font_screen_scale=0.85,
                    )  # fmt: skip
                )

    def _sync_leaders(self, segments: np.ndarray) -> None:
        """Thin grey lines from glyphs to labels that were moved off their glyph."""
        h = self._h
        if len(segments) == 0:
            if h.leaders is not None:
                h.leaders.remove()
                h.leaders = None
            return
        if h.leaders is None or len(h.leaders.points) != len(segments):
            if h.leaders is not None:
                h.leaders.remove()
            h.leaders = self._server.scene.add_line_segments(
                "/candidates/leaders", segments, LEADER_COLOR, thickness=1.5, thickness_units="screen"
            )
        else:
            h.leaders.points = segments

    def _render_picks(self, s: ViewerState) -> None:
        h = self._h
        k = len(s.picked) if s.picking is not None else 0
        if h.picks is not None and len(h.picks.batched_positions) != k:
            h.picks.remove()
            h.picks = None
        if k and h.picks is None:
            sv, sf = g.unit_sphere()
            h.picks = self._server.scene.add_batched_meshes_simple(
                "/picks/points", sv, sf, batched_wxyzs=np.tile([1.0, 0, 0, 0], (k, 1)),
                batched_positions=s.picked, batched_scales=np.full(k, g.GRASP_R), batched_colors=g.srgb_to_linear(g.PICK),
                cast_shadow=False, receive_shadow=False, lod="off",
            )  # fmt: skip
        elif k:
            h.picks.batched_positions = s.picked
        if k == 2:
            # A bridge over the object (up, across, down): a line at the points' own height
            # would be hidden inside the cloud it was picked on.
            a, b = s.picked
            up = np.array([0.0, 0.0, PICK_BRIDGE], np.float32)
            seg = np.stack([[a, a + up], [a + up, b + up], [b + up, b]]).astype(np.float32)
            if h.pick_line is None:
                h.pick_line = self._server.scene.add_line_segments(
                    "/picks/line", seg, g.PICK, thickness=4.0, thickness_units="screen"
                )
            else:
                h.pick_line.points = seg
        elif h.pick_line is not None:
            h.pick_line.remove()
            h.pick_line = None
        roles = s.kind.roles if s.kind is not None else ("first", "second")
        while len(h.pick_labels) > k:
            h.pick_labels.pop().remove()
        for i in range(k):
            pos = tuple(float(v) for v in s.picked[i] + np.array([0, 0, PICK_BRIDGE + 0.01]))
            if i < len(h.pick_labels):
                h.pick_labels[i].position = pos
            else:
                h.pick_labels.append(
                    self._server.scene.add_label(
                        f"/picks/label_{i}", roles[i], position=pos, anchor="bottom-center"
                    )
                )

    def _render_a0(self, s: ViewerState) -> None:
        """The annotated a0: a bridge (up, across, down) from its first to its second point, so it
        stands out above the candidates, and a label at its first point."""
        h = self._h
        if s.a0 is None:
            for name in ("a0_line", "a0_label"):
                handle = getattr(h, name)
                if handle is not None:
                    handle.remove()
                    setattr(h, name, None)
            return
        a, b = s.a0
        up = np.array([0.0, 0.0, PICK_BRIDGE], np.float32)
        seg = np.stack([[a, a + up], [a + up, b + up], [b + up, b]]).astype(np.float32)
        text = "a0 (better than all)" if s.a0_better else "a0"
        pos = tuple(float(v) for v in a + up + np.array([0, 0, 0.01], np.float32))
        if h.a0_line is None:
            h.a0_line = self._server.scene.add_line_segments(
                "/a0/line", seg, A0_COLOR, thickness=5.0, thickness_units="screen"
            )
            h.a0_label = self._server.scene.add_label("/a0/label", text, position=pos, anchor="bottom-center")
        else:
            h.a0_line.points = seg
            h.a0_label.text = text
            h.a0_label.position = pos

    def _render_plan(self, s: ViewerState) -> None:
        """The selected candidate's checked plan: where its tool goes (one polyline per moving arm)
        and the arms at the start pose (base to tool as a chain); re-drawn only when it changes."""
        h = self._h
        sketch = s.selected_plan
        if sketch is h.plan_of:
            return
        for name in ("plan_path", "plan_arms"):
            handle = getattr(h, name)
            if handle is not None:
                handle.remove()
                setattr(h, name, None)
        h.plan_of = sketch
        if sketch is None:
            return
        paths, path_cols, chains, chain_cols = [], [], [], []
        for k, arm in enumerate(sketch.arms):
            slot = ARM_SLOTS.index(arm) if arm in ARM_SLOTS else k
            col = np.array(PLAN_COLORS[slot % len(PLAN_COLORS)], np.uint8)
            seg = sketch.path_segments(k)
            paths.append(seg)
            path_cols.append(np.broadcast_to(col, (len(seg), 2, 3)))
            seg = sketch.link_segments(k)
            chains.append(seg)
            chain_cols.append(np.broadcast_to((col * ARM_DIM).astype(np.uint8), (len(seg), 2, 3)))
        scene = self._server.scene
        if sum(len(p) for p in paths):
            h.plan_path = scene.add_line_segments(
                "/plan/tool_path", np.concatenate(paths), np.ascontiguousarray(np.concatenate(path_cols)),
                thickness=3.0, thickness_units="screen",
            )  # fmt: skip
        if sum(len(c) for c in chains):
            h.plan_arms = scene.add_line_segments(
                "/plan/arms", np.concatenate(chains), np.ascontiguousarray(np.concatenate(chain_cols)),
                thickness=6.0, thickness_units="screen",
            )  # fmt: skip

    def _sync_scene_click(self, s: ViewerState) -> None:
        """Scene-level clicks are only listened to while picking, so ordinary clicks and
        camera drags stay untouched."""
        want = s.picking is not None
        if want and not self._scene_click_on:
            self._server.scene.on_click()(self._on_scene_click)
        elif not want and self._scene_click_on:
            self._server.scene.remove_click_callback(self._on_scene_click)
        self._scene_click_on = want

    def _set_md(self, key: str, handle: Any, text: str) -> None:
        if self._gui_text.get(key) != text:
            handle.content = text
            self._gui_text[key] = text

    def _render_panel(self, s: ViewerState) -> None:
        self._set_md("status", self._p.status, _status_md(s))
        self._set_md("message", self._p.message, f"> {s.message}" if s.message else "")
        self._set_md("legend", self._p.legend, _legend_md(s))
        self._set_md("selected", self._p.selected, _selected_md(s))
        self._set_md("safety", self._p.safety, _safety_md(s))
        show_rank = s.ranking_active or bool(s.ranking or s.unrankable) or s.mode == "ranking"
        self._p.ranking_folder.visible = show_rank and s.n > 0
        self._set_md("ranking", self._p.ranking, _ranking_md(s))
        self._p.undo.disabled = not (s.ranking or s.unrankable)
        self._p.rest.disabled = not s.ranking_active
        self._p.pick_folder.visible = s.picking is not None
        self._set_md("pick", self._p.pick, _pick_md(s))
        self._p.confirm.disabled = len(s.picked) != 2
        self._p.undo_pick.disabled = len(s.picked) == 0
        self._p.show_target.value = bool(s.show_target)
        self._p.colors.value = s.color_mode
        self._set_md("metrics", self._p.metrics, _metrics_md(s))
        hist = s.metrics_history
        if hist:
            x = np.arange(len(hist), dtype=np.float64)
            col = lambda k: np.array([m.get(k, np.nan) for m in hist], np.float64)  # noqa: E731
            thr = (
                s.task.success_threshold if s.task is not None and s.task.success_metric != "emd" else np.nan
            )
            data = (x, col("iou"), col("coverage"), np.full(len(hist), thr))
            if self._gui_text.get("plot") != repr([d.tolist() for d in data]):
                self._p.plot.data = data
                self._gui_text["plot"] = repr([d.tolist() for d in data])
        self._p.plot.visible = bool(hist)


# ----- panel text -------------------------------------------------------------------------
def _fmt_point(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:+.3f}" for v in p) + ")"


def _status_md(s: ViewerState) -> str:
    lines = []
    if s.task is not None:
        lines.append(f"**Task** {s.task.name}: {s.task.description}")
    limit = s.step_limit
    step = f"{s.step} / {limit}" if limit is not None else f"{s.step}"
    lines.append(f"**Step** {step} &nbsp; **Mode** {s.mode}")
    for k, v in s.notes:
        lines.append(f"**{k}** {v}")
    return "  \n".join(lines)


def _legend_md(s: ViewerState) -> str:
    if s.n == 0:
        return "No candidates."
    if s.rewards is None:
        base = "No rewards: all candidates blue."
    else:
        lo, hi = g.reward_range(s.rewards)
        base = f"Reward: low **{lo:.3g}** ◀ viridis ▶ high **{hi:.3g}**"
    glyph = "arrow start → end" if s.kind is not PrimitiveKind.FLING else "two grasp markers joined by a line"
    return (
        f"{base}  \nGrey = failed safety; magenta halo = selected; glyph: {glyph}.  \n"
        "Labels: [index] #reward rank (rank numbers as given while ranking); "
        "a grey line joins a label moved off a crowded glyph to it."
    )


def _selected_md(s: ViewerState) -> str:
    if s.selected is None:
        return "**Selected** none (click a candidate)"
    i = s.selected
    parts = [f"**Selected** [{i}] {s.kind.value if s.kind else ''}"]
    if s.rewards is not None:
        parts.append(f"reward {s.rewards[i]:.4g} (#{s.reward_ranks[i]})")
    if s.safety_ok is None or s.safety_ok[i] is None:
        parts.append("safety not checked")
    else:
        parts.append("safety ok" if s.safety_ok[i] else f"**unsafe**: {s.reason(i)}")
    roles = s.kind.roles if s.kind else ("a", "b")
    c = s.candidates[i]
    text = " · ".join(parts) + f"  \n{roles[0]} {_fmt_point(c[0])} → {roles[1]} {_fmt_point(c[1])}"
    plan = s.selected_plan
    if plan is not None:
        text += (f"  \n**Plan** {plan.duration:.1f} s by {'+'.join(plan.arms)} (tool path drawn, arms at the start): "
                 + " → ".join(plan.segments))
    return text


def _safety_md(s: ViewerState) -> str:
    if s.n == 0 or s.safety_ok is None:
        return "**Safety** not checked" if s.n else ""
    ok = sum(v is True for v in s.safety_ok)
    bad = [i for i in range(s.n) if s.is_unsafe(i)]
    unk = s.n - ok - len(bad)
    head = f"**Safety** {ok} passed · {len(bad)} failed" + (f" · {unk} not checked" if unk else "")
    return "\n".join([head, ""] + [f"- [{i}] {s.reason(i)}" for i in bad])


def _ranking_md(s: ViewerState) -> str:
    ranked = ", ".join(f"{k + 1}. [{i}]" for k, i in enumerate(s.ranking)) or "none yet"
    lines = [f"**Ranked (best first)** {ranked}"]
    if s.a0 is not None:
        lines.append("**a0** annotated" + (", judged better than every candidate" if s.a0_better else ""))
    elif s.mode == "ranking":
        lines.append("**a0** not annotated yet")
    if s.unrankable:
        lines.append("**Unrankable** " + ", ".join(f"[{i}]" for i in s.unrankable))
    left = [i for i in range(s.n) if i not in s.ranking and i not in s.unrankable]
    if s.ranking_active:
        lines.append(
            "Click candidates best first. " + ("Left: " + ", ".join(f"[{i}]" for i in left) if left else "")
        )
    elif s.ranking_done:
        lines.append("Ranking complete.")
    return "  \n".join(lines)


def _pick_md(s: ViewerState) -> str:
    if s.picking is None:
        return ""
    where = [f"the {s.role(k)} {SURFACE_WORDS[pick_surface(s.kind, k)]}" for k in (0, 1)]
    lines = [f"**Picking {s.picking}**: click {where[0]}, then {where[1]}."]
    for i, p in enumerate(s.picked):
        lines.append(f"{s.role(i)} {_fmt_point(p)}")
    return "  \n".join(lines)


def _metrics_md(s: ViewerState) -> str:
    hist = s.metrics_history
    if not hist:
        return "No metrics yet."
    last = hist[-1]
    prev = hist[-2] if len(hist) > 1 else None
    cells = []
    for k in METRIC_NAMES:
        if k not in last:
            continue
        v = last[k]
        unit = " m" if k == "emd" else ""
        d = f" ({v - prev[k]:+.3f})" if prev is not None and k in prev else ""
        cells.append(f"**{k}** {v:.3f}{unit}{d}")
    head = f"After {len(hist) - 1} step(s): " if len(hist) > 1 else "Initial: "
    succ = ""
    if s.task is not None and s.task.success_metric in last:
        thr = s.task.success_threshold
        v = last[s.task.success_metric]
        reached = v <= thr if s.task.success_metric == "emd" else v >= thr
        succ = f"  \nsuccess at {s.task.success_metric} ≥ {thr:g}: " + (
            "**reached**" if reached else "not yet"
        )
    return head + " · ".join(cells) + succ
