"""The operator's Textual console: candidates table, status bar, log pane, on ``CellLoop``.

Blocking work (capture, segmentation, inference, planning, execution) runs in thread workers;
their results come back to the UI with ``call_from_thread``. The emergency stop is a priority
binding, so it works while a step executes; the step is recorded as stopped and the app stays up.
An optional ``Viewer`` shares the selection with the table (its listeners run on viser's thread,
so they hand events over with ``call_from_thread`` too).
"""

from __future__ import annotations

import contextlib
import threading
from typing import Any

import numpy as np
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.widgets import DataTable, Footer, RichLog, Static

from console.loop import CellLoop, Choice, Observed, Proposal, StepOutcome, ranked_choice, ras_choice
from hardware.annotation import RankingAnnotation
from hardware.primitives import Action
from sessions import Decision, Stage1Annotation, TrialOutcome

MODES = ("guided", "ranking", "autonomous")


def _fmt_params(action: Action) -> str:
    p = np.asarray(action.points, dtype=float)
    return " → ".join("(" + ", ".join(f"{v:+.3f}" for v in row) + ")" for row in p)


class ConsoleApp(App):
    """One session at the cell, driven by a person (or by RAS in autonomous mode)."""

    TITLE = "deformpam console"
    CSS = """
    #status { height: 3; padding: 0 1; background: $panel; }
    #candidates { height: 1fr; }
    #log { height: 12; border-top: solid $accent; }
    """
    BINDINGS = [
        Binding("escape", "estop", "E-STOP", priority=True),
        Binding("ctrl+e", "estop", "E-STOP", show=False, priority=True),
        Binding("a", "approve", "approve"),
        Binding("s", "skip", "skip"),
        Binding("d", "done", "trial done"),
        Binding("o", "override", "override"),
        Binding("r", "rank", "rank"),
        Binding("u", "unrankable", "rest unrankable"),
        Binding("x,backspace", "undo_rank", "undo rank"),
        Binding("k", "toggle_aux", "auxiliary"),
        Binding("g", "autonomous", "go (RAS)"),
        Binding("n", "new_step", "new step"),
        Binding("q", "quit", "quit"),
    ]

    def __init__(self, loop: CellLoop, viewer: Any | None = None, mode: str = "guided",
                 timeout_s: float | None = None, auto_first_step: bool = True):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; known: {', '.join(MODES)}")
        self.loop = loop
        self.viewer = viewer
        self.mode = mode
        self.timeout_s = timeout_s
        self.auto_first_step = auto_first_step
        self.observed: Observed | None = None
        self.proposal: Proposal | None = None
        self.ranking: list[int] = []
        self.aux: list[int] = []  # guided mode: candidates marked as auxiliary good actions
        self.busy: str | None = None  # "observing" / "executing" while a worker runs
        self.auto_running = False
        self.last: StepOutcome | None = None
        self.messages: list[str] = []  # everything written to the log pane (tests read it)
        self._viewer_listeners: list = []

    # -- layout --------------------------------------------------------------------------------
    def compose(self) -> ComposeResult:
        yield Static("", id="status")
        yield DataTable(id="candidates", cursor_type="row", zebra_stripes=True)
        yield RichLog(id="log", wrap=True, markup=False)
        yield Footer()

    def on_mount(self) -> None:
        table = self.query_one("#candidates", DataTable)
        table.add_columns("#", "reward", "rank", "safety", "ranked", "parameters")
        if self.viewer is not None:
            self._viewer_listeners = [self.viewer.on_select(self._viewer_selected),
                                      self.viewer.on_pick(self._viewer_picked)]
        self.log_line(f"session {self.loop.session_id}: {self.loop.task.name}, mode {self.mode}")
        if self.mode == "autonomous":
            self.log_line("autonomous RAS: press g to confirm and start, escape to stop")
        self._update_status()
        if self.auto_first_step:
            self.action_new_step()

    def on_unmount(self) -> None:
        if self.viewer is not None:
            for cb in self._viewer_listeners:
                self.viewer.remove_listener(cb)

    # -- helpers -------------------------------------------------------------------------------
    def log_line(self, text: str) -> None:
        self.messages.append(text)
        with contextlib.suppress(Exception):  # not mounted (yet / any more)
            self.query_one("#log", RichLog).write(text)

    def refuse(self, text: str) -> None:
        self.log_line(f"refused: {text}")
        self.bell()

    @property
    def selected(self) -> int | None:
        if self.proposal is None or not self.proposal.candidates:
            return None
        row = self.query_one("#candidates", DataTable).cursor_row
        return row if 0 <= row < len(self.proposal.candidates) else None

    def select(self, index: int) -> None:
        """Move the table cursor to candidate ``index`` (the viewer follows)."""
        if self.proposal is None or not 0 <= index < len(self.proposal.candidates):
            self.refuse(f"no candidate {index}")
            return
        self.query_one("#candidates", DataTable).move_cursor(row=index)

    def _update_status(self) -> None:
        loop = self.loop
        parts = [f"task {loop.task.name}", f"trial {loop.trial if loop.trial is not None else '-'}",
                 f"step {loop.step_index}/{loop.task.max_steps}", f"mode {self.mode}"]
        if self.busy:
            parts.append(self.busy + "…")
        if self.mode == "ranking" and self.proposal is not None:
            parts.append("ranking " + (",".join(map(str, self.ranking)) or "-"))
        line2 = ""
        if self.last is not None and self.last.metrics is not None:
            m = self.last.metrics
            line2 = f"last: IoU {m.iou:.3f}  coverage {m.coverage:.3f}  EMD {m.emd * 100:.2f} cm"
        elif self.last is not None:
            line2 = f"last: {self.last.decision.kind.value}"
        self.query_one("#status", Static).update("  |  ".join(parts) + ("\n" + line2 if line2 else ""))

    def _require_ready(self, what: str) -> bool:
        if self.busy:
            self.refuse(f"{what}: busy ({self.busy})")
            return False
        if self.observed is None or self.proposal is None:
            self.refuse(f"{what}: no step observed yet (press n)")
            return False
        return True

    # -- observe + propose ---------------------------------------------------------------------
    def action_new_step(self) -> None:
        if self.busy:
            self.refuse(f"new step: busy ({self.busy})")
            return
        self.busy = "observing"
        self.observed = self.proposal = None
        self.ranking, self.aux = [], []
        self._update_status()
        self.run_worker(self._observe_work, thread=True, group="cell", exit_on_error=False)

    def _observe_work(self) -> None:
        try:
            observed = self.loop.observe()
            seed = int(self.loop.seed * 100003 + self.loop.step_index + 1000 * (self.loop.trial or 0))
            proposal = self.loop.propose(observed.cloud, seed=seed)
        except Exception as exc:
            self.call_from_thread(self._work_failed, "observe", exc)
            return
        self.call_from_thread(self._show_proposal, observed, proposal)

    def _work_failed(self, what: str, exc: Exception) -> None:
        self.busy = None
        self.auto_running = False
        self.log_line(f"{what} failed: {type(exc).__name__}: {exc}")
        self._update_status()

    def _show_proposal(self, observed: Observed, proposal: Proposal) -> None:
        self.busy = None
        self.observed, self.proposal, self.ranking, self.aux = observed, proposal, [], []
        self._fill_table()
        n = len(proposal.candidates)
        self.log_line(f"step {self.loop.step_index}: {observed.cloud.points.shape[0]} points, {n} candidates"
                      + ("" if n else " (none: override with o)"))
        if self.viewer is not None:
            self._push_viewer()
        self._update_status()
        if self.mode == "autonomous" and self.auto_running:
            self._auto_step()

    def _fill_table(self) -> None:
        table = self.query_one("#candidates", DataTable)
        table.clear()
        p = self.proposal
        if p is None:
            return
        rank = {i: r + 1 for r, i in enumerate(p.order)} if p.rewards is not None else {}
        for i, a in enumerate(p.candidates):
            try:
                self.loop.task.validate_action(a)
                safety = "-"
            except ValueError as exc:
                safety = f"invalid: {exc}"[:40]
            ranked = str(self.ranking.index(i) + 1) if i in self.ranking else ("aux" if i in self.aux else "")
            table.add_row(str(i), f"{p.rewards[i]:.3f}" if p.rewards is not None else "-",
                          str(rank.get(i, "-")), safety, ranked, _fmt_params(a), key=str(i))

    def _refresh_ranked_column(self) -> None:
        table = self.query_one("#candidates", DataTable)
        cur = table.cursor_row
        self._fill_table()
        if self.proposal is not None and self.proposal.candidates:
            table.move_cursor(row=min(max(cur, 0), len(self.proposal.candidates) - 1))
        if self.viewer is not None:
            try:
                self.viewer.set_state(ranking=tuple(self.ranking))
            except Exception as exc:  # the viewer refuses what it cannot show; the app keeps going
                self.log_line(f"viewer: {exc}")
        self._update_status()

    def _push_viewer(self) -> None:
        from console.viewer import ViewerState

        p, o = self.proposal, self.observed
        try:
            cands = (np.stack([a.points for a in p.candidates]).astype(np.float32) if p.candidates
                     else np.zeros((0, 2, 3), np.float32))
            self.viewer.update(ViewerState(
                cloud=o.cloud, task=self.loop.task, candidates=cands,
                rewards=np.asarray(p.rewards) if p.rewards is not None else None,
                selected=0 if p.candidates else None, step=self.loop.step_index, mode=self.mode,
                ranking_active=self.mode == "ranking"))
        except Exception as exc:
            self.log_line(f"viewer: {exc}")

    # -- viewer → app (viser's thread) ---------------------------------------------------------
    def _from_viewer(self, fn, *args: Any) -> None:
        if threading.get_ident() == getattr(self, "_thread_id", None):
            fn(*args)  # a viewer driven from the app's own thread (tests)
        else:
            self.call_from_thread(fn, *args)

    def _viewer_selected(self, index: int) -> None:
        self._from_viewer(self.select, index)

    def _viewer_picked(self, event: Any) -> None:
        if getattr(event, "purpose", None) == "override" and event.action is not None:
            self._from_viewer(self.override, event.action)

    def on_data_table_row_highlighted(self, event: DataTable.RowHighlighted) -> None:
        if self.viewer is not None and self.proposal is not None and 0 <= event.cursor_row < len(self.proposal.candidates):
            try:
                self.viewer.set_selected(event.cursor_row)
            except Exception as exc:
                self.log_line(f"viewer: {exc}")

    # -- decisions -----------------------------------------------------------------------------
    def action_approve(self) -> None:
        if not self._require_ready("approve"):
            return
        i = self.selected
        if i is None:
            self.refuse("approve: no candidate selected (override with o, or skip with s)")
            return
        action = self.proposal.candidates[i]
        self._decide(Choice(Decision.approved(i), action, stage1=self._stage1(action, exclude=i)))

    def action_skip(self) -> None:
        if self._require_ready("skip"):
            self._decide(Choice(Decision.skipped()))

    def action_done(self) -> None:
        if self._require_ready("done"):
            self._decide(Choice(Decision.done()))

    def action_override(self) -> None:
        if not self._require_ready("override"):
            return
        if self.viewer is None:
            self.refuse("override: no viewer attached to pick points in")
            return
        self.viewer.start_pick("override")
        self.log_line("override: pick two points on the cloud in the viewer, then confirm")

    def override(self, action: Action) -> None:
        """Execute the operator's own action instead of a candidate (refused when invalid)."""
        if not self._require_ready("override"):
            return
        try:
            self.loop.task.validate_action(action)
        except ValueError as exc:
            self.refuse(f"override: {exc}")
            return
        self._decide(Choice(Decision.overridden(action), action, stage1=self._stage1(action)))

    def _stage1(self, a0: Action, exclude: int | None = None) -> Stage1Annotation | None:
        """Guided mode's label of the state: the executed action as a0, the marked ones as auxiliary."""
        if self.mode != "guided":
            return None
        aux = tuple(self.proposal.candidates[j] for j in self.aux if j != exclude)
        return Stage1Annotation(a0, aux)

    def action_toggle_aux(self) -> None:
        if not self._require_ready("auxiliary"):
            return
        if self.mode != "guided":
            self.refuse("auxiliary: only in guided mode")
            return
        i = self.selected
        if i is None:
            self.refuse("auxiliary: no candidate selected")
            return
        if i in self.aux:
            self.aux.remove(i)
            self.log_line(f"candidate {i} no longer auxiliary")
        else:
            self.aux.append(i)
            self.log_line(f"candidate {i} marked auxiliary")
        self._refresh_ranked_column()

    def action_rank(self) -> None:
        if not self._require_ready("rank"):
            return
        if self.mode != "ranking":
            self.refuse("rank: only in ranking mode")
            return
        i = self.selected
        if i is None:
            self.refuse("rank: no candidate selected")
            return
        self.rank(i)

    def rank(self, index: int) -> None:
        """Append candidate ``index`` to the ranking (best first); a repeat is refused."""
        n = len(self.proposal.candidates) if self.proposal is not None else 0
        if not 0 <= index < n:
            self.refuse(f"rank: no candidate {index}")
            return
        if index in self.ranking:
            self.refuse(f"rank: candidate {index} is already ranked {self.ranking.index(index) + 1}")
            return
        self.ranking.append(index)
        self.log_line(f"ranked {index} as {len(self.ranking)}")
        self._refresh_ranked_column()

    def action_undo_rank(self) -> None:
        if not self.ranking:
            self.refuse("undo: nothing ranked")
            return
        i = self.ranking.pop()
        self.log_line(f"unranked {i}")
        self._refresh_ranked_column()

    def action_unrankable(self) -> None:
        if not self._require_ready("finish ranking"):
            return
        if self.mode != "ranking":
            self.refuse("rest unrankable: only in ranking mode")
            return
        n = len(self.proposal.candidates)
        rest = tuple(i for i in range(n) if i not in self.ranking)
        try:
            ann = RankingAnnotation(n, tuple(self.ranking), rest)
        except ValueError as exc:
            self.refuse(f"ranking: {exc}")
            return
        self.log_line(f"ranking {list(ann.ranking)}, unrankable {list(ann.unrankable)}")
        self._decide(ranked_choice(self.proposal.candidates, ann))

    def action_autonomous(self) -> None:
        if self.mode != "autonomous":
            self.refuse("go: only in autonomous mode")
            return
        if self.auto_running:
            self.auto_running = False
            self.log_line("autonomous RAS paused")
            return
        self.auto_running = True
        self.log_line("autonomous RAS started")
        if not self.busy and self.proposal is not None:
            self._auto_step()
        elif not self.busy:
            self.action_new_step()

    def _auto_step(self) -> None:
        try:
            choice = ras_choice(self.proposal)
        except ValueError as exc:
            self.auto_running = False
            self.refuse(str(exc))
            return
        self._decide(choice)

    # -- check + execute + record ----------------------------------------------------------------
    def _decide(self, choice: Choice) -> None:
        self.busy = "executing" if choice.action is not None else "recording"
        self._update_status()
        observed, proposal = self.observed, self.proposal
        self.run_worker(lambda: self._finish_work(observed, proposal, choice), thread=True, group="cell",
                        exit_on_error=False)

    def _finish_work(self, observed: Observed, proposal: Proposal, choice: Choice) -> None:
        try:
            out = self.loop.finish_step(observed, proposal, choice, timeout_s=self.timeout_s)
        except Exception as exc:
            self.call_from_thread(self._work_failed, "step", exc)
            return
        self.call_from_thread(self._after_step, out)

    def _after_step(self, out: StepOutcome) -> None:
        self.busy = None
        self.last = out
        self.observed = self.proposal = None
        kind = out.decision.kind.value
        refused = [v for v in out.verdicts if not v.ok]
        for v in refused:
            self.log_line(f"safety refused candidate {v.candidate}: {'; '.join(v.reasons)}")
        if out.execution is not None:
            ex = out.execution
            self.log_line(f"step {out.index}: {kind} {out.chosen if out.chosen is not None else ''} → "
                          f"{ex.status.value}{': ' + ex.message if ex.message else ''}")
        elif out.action is None and choice_needs_action(kind):
            self.log_line(f"step {out.index}: {kind}: nothing safe to execute")
        else:
            self.log_line(f"step {out.index}: {kind}")
        if out.metrics is not None:
            self.log_line(f"  IoU {out.metrics.iou:.3f}  coverage {out.metrics.coverage:.3f}  "
                          f"EMD {out.metrics.emd * 100:.2f} cm")
        ended = None
        if out.stopped:
            ended = TrialOutcome.STOPPED
            self.log_line("EMERGENCY STOP: the step is recorded as stopped; press n to observe again")
        elif kind == "done":
            ended = TrialOutcome.DONE
        elif self.loop.is_success(out.metrics):
            ended = TrialOutcome.SUCCESS
        elif self.loop.step_index >= self.loop.task.max_steps:
            ended = TrialOutcome.MAX_STEPS
        if out.execution is not None and not out.execution.ok and not out.stopped:
            self.auto_running = False
        if ended is not None:
            self.loop.end_trial(ended)
            self.log_line(f"trial {self.loop.trial} ended: {ended}")
            self.loop.trial = None
            self.auto_running = False
        self._fill_table()
        self._update_status()
        if not out.stopped:
            self.action_new_step()

    async def action_quit(self) -> None:
        if self.busy == "executing":
            self.refuse("quit: the robot is executing; stop it first (escape)")
            return
        self.exit()

    # -- emergency stop ----------------------------------------------------------------------------
    def action_estop(self) -> None:
        self.auto_running = False
        try:
            self.loop.robot.stop()
        except Exception as exc:
            self.log_line(f"EMERGENCY STOP failed: {exc}")
            return
        self.log_line("EMERGENCY STOP sent to the robot" + (" (it was idle)" if self.busy != "executing" else ""))


def choice_needs_action(kind: str) -> bool:
    return kind in ("approved", "selected", "overridden")
