"""The console's modal screens: a confirmation, the list of every key and the read-only review.

All are modal so the app's decision keys cannot act behind them; ``escape`` cancels or closes each,
and the emergency stop is a priority binding of the app that works on them too."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from rich.table import Table
from rich.text import Text
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import VerticalScroll
from textual.coordinate import Coordinate
from textual.screen import ModalScreen
from textual.widgets import DataTable, Footer, Static

from console.tui.widgets import GREY, StatusLine, _fmt_params
from sessions import SessionInfo, StepKey, StoredStep, StoreReader

if TYPE_CHECKING:
    from console.viewer import ViewerState
    from hardware.cloud import PointCloud
    from hardware.tasks import TaskSpec


class ConfirmScreen(ModalScreen[bool]):
    """One question before an action that moves the robot or writes over stored data: what will happen,
    then ``y`` does it and ``n`` or ``escape`` cancels (dismissed with False, so nothing happens)."""

    DEFAULT_CSS = """
    ConfirmScreen { align: center middle; }
    #question { width: 76; height: auto; border: thick $warning; padding: 1 2; background: $surface; }
    """
    BINDINGS = [Binding("y", "answer(True)", "yes"), Binding("n", "answer(False)", "no"),
                Binding("escape", "answer(False)", "cancel")]

    def __init__(self, question: str, title: str = "", yes: str = "yes"):
        super().__init__()
        self.question, self.title_text, self.yes = question, title, yes

    def compose(self) -> ComposeResult:
        body = Text()
        if self.title_text:
            body.append(self.title_text + "\n\n", style="bold")
        body.append(self.question + "\n\n")
        for key, what in (("y", f" {self.yes}    "), ("n", " / "), ("escape", " cancel    "), ("space", " E-STOP")):
            body.append(key, style="bold")
            body.append(what)
        yield Static(body, id="question")

    def action_answer(self, yes: bool) -> None:
        self.dismiss(yes)


class KeysScreen(ModalScreen[None]):
    """Every key of the console, what it does, and whether it applies now (why not, when it does not)."""

    DEFAULT_CSS = """
    KeysScreen { align: center middle; }
    #keys { width: 110; height: 90%; border: thick $accent; padding: 0 1; background: $surface; }
    """
    BINDINGS = [Binding("escape,question_mark,f1", "close", "close")]

    def __init__(self, rows: Sequence[tuple[str, str, str]]):
        super().__init__()
        self.rows = tuple(rows)

    def compose(self) -> ComposeResult:
        table = Table(title="keys (escape or ? closes)", expand=True, show_lines=False)
        table.add_column("key", no_wrap=True, style="bold")
        table.add_column("does", ratio=3)
        table.add_column("now", ratio=2)
        for key, does, now in self.rows:
            table.add_row(key, does, Text(now, style="" if now.startswith("yes") else GREY))
        with VerticalScroll(id="keys"):
            yield Static(table)

    def action_close(self) -> None:
        self.dismiss(None)


class ReviewScreen(ModalScreen[None]):
    """Read-only browser of past sessions: sessions → steps → candidates, shown in the viewer too.

    Modal so the app's decision keys (approve, rank ...) cannot act while reviewing; the
    emergency stop is a priority binding and still works. It is given what it uses, never the app:
    store (read API only), viewer (None: no viewer), status_line (the status line's text now),
    refresh_status (re-draws every status line, this screen's included), log (a line for the log pane),
    live_cloud(session_id, trial) (the cell's current cloud when that trial is the open one, else None)."""

    DEFAULT_CSS = """
    ReviewScreen { background: $background; }
    #review-head { height: 1; padding: 0 1; background: $panel; }
    #review-sessions { height: 8; }
    #review-steps { height: 1fr; }
    #review-cands { height: 1fr; }
    #review-detail { height: 6; padding: 0 1; border-top: solid $accent; }
    """
    BINDINGS = [Binding("space", "app.estop", "E-STOP"),  # the app's priority binding acts; this one shows it
                Binding("v,q,escape", "close", "back to the cell")]

    def __init__(self, store: StoreReader, viewer: Any | None = None, *, status_line: Callable[[], str],
                 refresh_status: Callable[[], None], log: Callable[[str], None],
                 live_cloud: Callable[[str, int], PointCloud | None]):
        super().__init__()
        self.store = store
        self.viewer = viewer
        self._status_line = status_line
        self._refresh_status = refresh_status
        self._log = log
        self._live_cloud = live_cloud
        self.session_id: str | None = None
        self.stored: dict[str, StoredStep] = {}
        self.shown: StoredStep | None = None
        self.timeline: tuple[StepKey, ...] = ()  # the steps of the trial on the viewer's timeline, in order
        self._following: list[str] = []  # steps-table rows the cursor was moved to because the slider moved
        self._detail = ""  # the shown step's detail text

    def compose(self) -> ComposeResult:
        yield StatusLine(self._status_line(), id="review-status")
        yield Static("review (read-only): tab moves between tables · v, q or escape: back to the cell",
                     id="review-head")
        yield DataTable(id="review-sessions", cursor_type="row", zebra_stripes=True)
        yield DataTable(id="review-steps", cursor_type="row", zebra_stripes=True)
        yield DataTable(id="review-cands", cursor_type="row", zebra_stripes=True)
        yield Static("", id="review-detail")
        yield Footer()

    def on_mount(self) -> None:
        self._refresh_status()  # the status line's colour (E-STOP) from the first frame
        self.query_one("#review-sessions", DataTable).add_columns("session", "task", "mode", "operator", "created")
        self.query_one("#review-steps", DataTable).add_columns(
            "trial", "step", "decision", "chosen", "cands", "execution", "iou", "coverage", "emd", "labels")
        self.query_one("#review-cands", DataTable).add_columns("#", "reward", "ranked", "safety", "parameters")
        table = self.query_one("#review-sessions", DataTable)
        for info in reversed(self.store.list_sessions()):  # newest first
            created = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info.created))
            table.add_row(info.id, info.task, info.mode.value, info.operator, created, key=info.id)
        table.focus()
        if table.row_count:
            self.show_session(str(table.coordinate_to_cell_key(Coordinate(0, 0)).row_key.value))

    def action_close(self) -> None:
        self.dismiss(None)

    def on_data_table_row_highlighted(self, event: DataTable.RowHighlighted) -> None:
        event.stop()  # the app's own table handler must not see the review's tables
        key = event.row_key.value
        if key is None:
            return
        which = event.data_table.id
        if which == "review-sessions":
            self.show_session(key)
        elif which == "review-steps":
            self.show_step(key)
        elif which == "review-cands" and self.viewer is not None:
            with contextlib.suppress(Exception):
                self.viewer.set_selected(int(key))

    @property
    def selected_candidate(self) -> int | None:
        table = self.query_one("#review-cands", DataTable)
        if not table.row_count:
            return None
        return int(table.coordinate_to_cell_key(Coordinate(table.cursor_row, 0)).row_key.value)

    def select_candidate(self, index: int) -> None:
        """A viewer click selects the candidate in the review's table."""
        table = self.query_one("#review-cands", DataTable)
        with contextlib.suppress(Exception):
            table.move_cursor(row=table.get_row_index(str(index)))

    def follow_frame(self, frame: int) -> None:
        """The viewer's Step slider moved to timeline position ``frame``: select that step in the steps
        table (the final state: the trial's last step). The viewer already shows the frame, so the
        highlight this causes does not show the step's frame again (which would undo the final state, or
        jump back when the slider moved on before the table caught up)."""
        if not self.timeline or frame < 0:
            return
        key = self.timeline[min(frame, len(self.timeline) - 1)]
        row = f"{key.trial}:{key.index}"
        table = self.query_one("#review-steps", DataTable)
        try:
            index = table.get_row_index(row)
        except Exception:  # the steps table shows another session now
            return
        if table.cursor_row != index:
            self._following.append(row)
            table.move_cursor(row=index)
        else:
            self._note_frame()

    def _note_frame(self) -> None:
        """The step's detail, plus a line when the viewer shows the final state after it."""
        text = self._detail
        with contextlib.suppress(Exception):
            if self.viewer is not None and self.timeline and self.viewer.frame == len(self.timeline):
                text += "\nviewer: the final state, after this step"
        self.query_one("#review-detail", Static).update(text)

    def show_session(self, session_id: str) -> None:
        if session_id == self.session_id:
            return
        self.session_id = session_id
        self._following.clear()  # highlights still on their way belong to the old table
        table = self.query_one("#review-steps", DataTable)
        table.clear()
        problems: list = []
        self.stored = {}
        for st in self.store.steps(session_id, problems=problems):
            r = st.record
            key = f"{st.key.trial}:{st.key.index}"
            self.stored[key] = st
            m = r.metrics_after
            labels = ",".join(x for x, on in (("stage1", r.stage1 is not None), ("ranking", r.ranking is not None)) if on)
            table.add_row(
                str(st.key.trial), str(st.key.index), r.decision.kind.value,
                "-" if r.decision.candidate is None else str(r.decision.candidate), str(len(r.candidates)),
                "-" if r.execution is None else ("ok" if r.execution.ok else "failed"),
                *(("-",) * 3 if m is None else (f"{m.iou:.3f}", f"{m.coverage:.3f}", f"{m.emd * 100:.2f} cm")),
                labels or "-", key=key,
            )  # fmt: skip
        self.query_one("#review-cands", DataTable).clear()
        self.shown = None
        head = f"session {session_id}: {len(self.stored)} steps"
        if problems:
            head += f" ({len(problems)} unreadable)"
        self.query_one("#review-detail", Static).update(head)
        if self.stored:
            self.show_step(next(iter(self.stored)))

    def show_step(self, key: str) -> None:
        st = self.stored.get(key)
        if st is None or st is self.shown:
            return
        self.shown = st
        r = st.record
        safety = {v.candidate: v for v in r.safety if v.candidate is not None}
        ann = r.ranking
        table = self.query_one("#review-cands", DataTable)
        table.clear()
        for i, a in enumerate(r.candidates):
            v = safety.get(i)
            ranked = "-"
            if ann is not None:
                ranked = (str(ann.ranking.index(i) + 1) if i in ann.ranking
                          else "unrankable" if i in ann.unrankable else "-")
            cells = [str(i), "-" if r.rewards is None else f"{r.rewards[i]:.3f}", ranked,
                     "-" if v is None else ("ok" if v.ok else "✗ " + "; ".join(v.reasons))[:60], _fmt_params(a)]
            style = GREY if v is not None and not v.ok else ""
            table.add_row(*(Text(c, style=style) for c in cells), key=str(i))
        lines = [f"trial {st.key.trial} step {st.key.index}: {r.decision.kind.value}"
                 + (f" candidate {r.decision.candidate}" if r.decision.candidate is not None else "")]
        if r.execution is not None:
            lines.append("execution " + ("ok" if r.execution.ok else "failed: " + "; ".join(r.execution.reasons)))
        for v in r.safety:
            if not v.ok:
                who = "override" if v.candidate is None else f"candidate {v.candidate}"
                when = " (check all)" if v.source == "check_all" else ""
                lines.append(f"safety refused {who}{when}: {'; '.join(v.reasons)}")
        if ann is not None:
            lines.append(f"ranking {list(ann.ranking)} unrankable {list(ann.unrankable)}"
                         f" a0 {'annotated' if ann.a0 is not None else 'none'}"
                         + (" (better than all)" if ann.a0_better else ""))
        self._detail = "\n".join(lines)
        self.query_one("#review-detail", Static).update(self._detail)
        self._show_in_viewer(st)

    def _show_in_viewer(self, st: StoredStep) -> None:
        """Show the step on the viewer's timeline of its trial, built once per trial from the store."""
        viewer = self.viewer
        if viewer is None:
            return
        row = f"{st.key.trial}:{st.key.index}"
        if row in self._following:  # the slider put the cursor here: the viewer shows that frame already
            self._following.remove(row)
            self._note_frame()
            return
        try:
            if st.key not in self.timeline:
                trial = sorted((s for s in self.stored.values()
                                if (s.key.session_id, s.key.trial) == (st.key.session_id, st.key.trial)),
                               key=lambda s: s.key.index)
                viewer.set_timeline(self.trial_frames(trial))
                self.timeline = tuple(s.key for s in trial)
            viewer.show_frame(self.timeline.index(st.key))
        except Exception as exc:  # the viewer refuses what it cannot show; the review keeps going
            self._log(f"viewer: {exc}")

    def trial_frames(self, trial: Sequence[StoredStep]) -> list[ViewerState]:
        """A recorded trial's states for the viewer's timeline: before each step (its cloud, candidates,
        checks, ranking and what ran), then the final state. Each step's blob holds the cloud before it; the
        final cloud is the trial's recorded final observation (schema 3: taken when the trial ended after a
        step that ran the robot), the console's current observation while the trial is the open one, or the
        last step's cloud when that step moved nothing (done, skip, nothing safe). Otherwise (a trial ended
        before final observations were recorded, or whose final capture failed) the final frame has no cloud."""
        if not trial:
            return []
        from hardware.tasks import get_task

        info = self.store.get_session(trial[0].key.session_id)
        try:
            task = get_task(info.task)
        except (KeyError, ValueError):
            task = None
        opened = next((t for t in self.store.trials(info.id) if t.index == trial[0].key.trial), None)
        history = [opened.initial_metrics] if opened is not None and opened.initial_metrics is not None else []
        frames = []
        for st in trial:
            frames.append(self._frame(st, info, task, tuple(history)))
            if st.record.metrics_after is not None:
                history.append(st.record.metrics_after)
        last = trial[-1]
        final, said = self._final_cloud(opened, last, frames[-1].cloud)
        live = self._live_cloud(info.id, last.key.trial)
        if live is not None and (opened is None or opened.is_open):
            final, said = live, "final state (the cell now: the trial is open)"
        frames.append(frames[-1].replace(
            cloud=final, candidates=np.zeros((0, 2, 3), np.float32), rewards=None,
            safety_ok=None, safety_reasons=None, selected=None, ranking=(), unrankable=(), a0=None, a0_better=False,
            step=last.key.index + 1, metrics_history=tuple(history),
            message=said,
        ))  # fmt: skip
        return frames

    def _final_cloud(self, opened: Any, last: StoredStep, before_last: PointCloud | None
                     ) -> tuple[PointCloud | None, str]:
        """The trial's final cloud from the store, and what the final frame says about it."""
        if opened is not None and opened.final is not None:
            try:
                return self.store.load_final(opened).cloud, "final state (recorded when the trial ended)"
            except ValueError as exc:  # a missing or damaged blob: said, the review goes on
                return None, f"final state: {exc}"
        if last.record.execution is None:
            return before_last, "final state (the last step moved nothing)"
        return None, "final state: no final cloud was recorded for this trial"

    def _frame(self, st: StoredStep, info: SessionInfo, task: TaskSpec | None, history: tuple) -> ViewerState:
        """The state before one recorded step, with the operator's display choices kept."""
        viewer = self.viewer
        r = st.record
        try:
            cloud = self.store.load_observation(st).cloud
        except ValueError as exc:  # a missing or damaged blob: show the candidates without the cloud
            cloud = None
            self.query_one("#review-detail", Static).update(f"{st.key}: {exc}")
        safety = {v.candidate: v for v in r.safety if v.candidate is not None}
        n = len(r.candidates)
        ann = r.ranking
        a0 = ann.a0 if ann is not None and ann.a0 is not None else (r.stage1.a0 if r.stage1 is not None else None)
        return viewer.state.replace(
            cloud=cloud, after=None, task=task, primitive=info.primitive,
            candidates=(np.stack([a.points for a in r.candidates]) if n else np.zeros((0, 2, 3), np.float32)),
            rewards=None if r.rewards is None else np.asarray(r.rewards), ranks=None,
            safety_ok=tuple(safety[i].ok if i in safety else None for i in range(n)) if safety else None,
            safety_reasons=tuple("; ".join(safety[i].reasons) if i in safety else "" for i in range(n)) if safety else None,
            plans=None,  # the store keeps verdicts, not plans
            selected=r.decision.candidate if r.decision.candidate is not None and r.decision.candidate < n else None,
            ranking_active=False, ranking=ann.ranking if ann is not None else (),
            unrankable=ann.unrankable if ann is not None else (), picking=None,
            picked=np.zeros((0, 3), np.float32), a0=None if a0 is None else a0.points,
            a0_better=bool(ann is not None and ann.a0_better and a0 is not None), step=st.key.index,
            mode="review", metrics_history=history, notes=(("Session", info.id), ("Trial", str(st.key.trial))),
            message=f"review: {r.decision.kind.value}",
        )  # fmt: skip
