"""The operator's Textual console: candidates table, metric plot, status bar, log pane, on ``CellLoop``.

Blocking work (capture, segmentation, inference, safety checks, planning, execution) runs in thread
workers; their results come back to the UI with ``call_from_thread``. Keys follow the state
(``console.tui.keys``): the footer shows what applies now, ``?`` lists every key. The emergency stop
(space or ctrl+e) is a priority binding, so it works on every screen and while a step executes; it goes
through ``CellLoop.emergency_stop`` (recorded) and blocks execution until the operator clears it (``e``).
``escape`` only cancels. Whatever moves the robot or writes over stored data asks once first, except
``a`` and resuming RAS (``g``), which are the confirmation themselves. An optional ``Viewer`` shares the selection, the ranking and the a0
annotation with the table (its listeners run on viser's thread, so they hand events over with
``call_from_thread`` too). See docs/decisions/0065-console-app-workers-and-shared-state.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from rich.text import Text
from textual.app import App, ComposeResult, ScreenStackError, UnknownModeError
from textual.containers import Horizontal
from textual.coordinate import Coordinate
from textual.widgets import DataTable, Footer, RichLog, Static

from console.judgement import Judgement, Refusal
from console.runtime.config import PROPOSING_MODES
from console.runtime.loop import CellLoop, Choice, Observed, Proposal, StepOutcome, ranked_choice, ras_choice
from console.tui.keys import FALLBACKS, GATED, KEYS, WIDGET_KEYS, availability
from console.tui.screens import ConfirmScreen, KeysScreen, ReviewScreen
from console.tui.widgets import GREY, StatusLine, _fmt_params, fmt_timings, metric_plot
from hardware.annotation import RankingAnnotation
from hardware.primitives import Action
from hardware.safety.types import Verdict
from sessions import (
    Decision,
    SafetyRecord,
    SessionMode,
    SessionStore,
    Stage1Annotation,
    TargetInfo,
    TrialOutcome,
)

if TYPE_CHECKING:
    from console.viewer import PlanSketch, PlanSketcher

MODES = (SessionMode.GUIDED, SessionMode.RANKING, SessionMode.AUTONOMOUS)  # the cycle of ``m``; "review" is a
#                                                                         screen, not a session mode
NEEDS_PROPOSER = PROPOSING_MODES
SORT_KEYS = ("index", "reward", "ranked", "safety")  # the cycle of ``c``
COLUMN_SORT = {"index": "index", "reward": "reward", "rank": "reward", "ranked": "ranked", "safety": "safety"}



def choice_needs_action(kind: str) -> bool:
    return kind in ("approved", "selected", "overridden")


@dataclass(frozen=True)
class ModeSwitch:
    """One mode change in the console: a new session, since a session records a single mode.

    from_session / to_session: session ids; ended_trial: the trial of the old session that the
    switch ended (as "done"), None when none was open; started_trial: the trial opened in the new one."""

    from_mode: str
    to_mode: str
    from_session: str
    to_session: str
    ended_trial: int | None
    started_trial: int | None


class ConsoleApp(App):
    """One session at the cell, driven by a person (or by RAS in autonomous mode).

    object_name: the object whose target ``t`` captures (default: the task's name).
    """

    TITLE = "deformpam console"
    CSS = """
    #status { height: auto; min-height: 4; }
    #main { height: 1fr; }
    #candidates { width: 1fr; }
    #plot { width: 30; padding: 0 1; border-left: solid $accent; }
    #log { height: 10; border-top: solid $accent; }
    """
    BINDINGS = [*KEYS, *FALLBACKS]  # console.tui.keys: when each applies, and why not

    def __init__(self, loop: CellLoop, viewer: Any | None = None, mode: SessionMode | str = SessionMode.GUIDED,
                 timeout_s: float | None = None, auto_first_step: bool = True, object_name: str | None = None):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; known: {', '.join(MODES)}")
        if not isinstance(loop.store, SessionStore):
            raise ValueError("the console needs the loop's whole session store (targets, mode switches, review), "
                             f"not only a trial recorder; got {type(loop.store).__name__}")
        self.loop = loop
        self.store: SessionStore = loop.store  # the loop's, beyond what the loop itself writes (TrialRecorder)
        self.viewer = viewer
        self.mode = SessionMode(mode)
        self.timeout_s = timeout_s
        self.auto_first_step = auto_first_step
        self.object_name = object_name or loop.task.name
        self.observed: Observed | None = None
        self.proposal: Proposal | None = None
        self._judgement = Judgement()  # the operator's judgement of this proposal's candidates (read: judgement)
        self.checked_all: tuple[SafetyRecord, ...] = ()  # h's checks at this state, stored with its step
        self.plans: dict[int, PlanSketch] = {}  # this proposal's ok verdicts' plans, drawn in the viewer
        self._sketcher: PlanSketcher | None = None  # built on the first plan to draw, then reused
        self._sketch_lock = threading.Lock()
        self.sort_key = "index"
        self.busy: str | None = None  # "observing" / "checking" / "executing" while a worker runs
        self.auto_running = False
        self.ras_started = False  # RAS was confirmed in this mode: g pauses and resumes it without asking
        self.timings: tuple[int, dict[str, float]] | None = None  # (step, phase → seconds) of the latest step
        self.last: StepOutcome | None = None
        self.target: TargetInfo | None = None  # the latest captured target of (task, object_name)
        self.switches: list[ModeSwitch] = []
        self.messages: list[str] = []  # everything written to the log pane (tests read it)
        self._viewer_listeners: list = []
        self._review: ReviewScreen | None = None
        self._init_key: tuple[str, int] | None = None
        self._init_metrics: Any = None
        self.reset_pending = False  # a trial ended: the next one starts after the cell's reset
        self.reset_seed: int | None = None  # the seed the next reset draws, when not the next one (re-record)
        self.ended: tuple[int, str] | None = None  # the last ended trial and its outcome (the status line's)

    # -- layout --------------------------------------------------------------------------------
    def compose(self) -> ComposeResult:
        yield StatusLine("", id="status")
        with Horizontal(id="main"):
            yield DataTable(id="candidates", cursor_type="row", zebra_stripes=True)
            yield Static("", id="plot")
        yield RichLog(id="log", wrap=True, markup=False)
        yield Footer(compact=True, show_command_palette=False)  # fits 120 columns in the busiest state

    def on_mount(self) -> None:
        # Kept as references: App.query_one looks in the active screen, which may be a modal.
        self.table = self.query_one("#candidates", DataTable)
        self.status_bar = self.query_one("#status", StatusLine)
        self.plot = self.query_one("#plot", Static)
        self.log_pane = self.query_one("#log", RichLog)
        for label, key in (("#", "index"), ("reward", "reward"), ("rank", "rank"), ("safety", "safety"),
                           ("ranked", "ranked"), ("parameters", "parameters")):
            self.table.add_column(label, key=key)
        self.table.focus()
        if self.viewer is not None:
            self._viewer_listeners = [self.viewer.on_select(self._viewer_selected),
                                      self.viewer.on_pick(self._viewer_picked),
                                      self.viewer.on_ranking(self._viewer_ranked),
                                      self.viewer.on_frame(self._viewer_frame)]
        with contextlib.suppress(ValueError):
            self.target = self.store.latest_target(self.loop.task, self.object_name, load=False)
        self.log_line(f"session {self.loop.session_id}: {self.loop.task.name}, mode {self.mode}")
        if self.viewer is not None:  # the URL stays on screen (status bar, title): the port may have moved
            self.sub_title = f"viewer {self.viewer.url}"
            note = self.viewer.port_note
            self.log_line(f"viewer: {self.viewer.url}" + (f" (NOTE {note})" if note else ""))
        if self.mode == SessionMode.AUTONOMOUS:
            self.log_line("autonomous RAS: press g to start it (asks first); space stops the robot")
        self._update_status()
        self._update_plot()
        if self.auto_first_step:
            self._begin_step()

    def on_unmount(self) -> None:
        if self.viewer is not None:
            for cb in self._viewer_listeners:
                self.viewer.remove_listener(cb)
        with self._sketch_lock:
            if self._sketcher is not None:
                self._sketcher.close()
                self._sketcher = None

    # -- the judgement of this proposal (console.judgement: the rules; here: apply and show) -----------
    @property
    def judgement(self) -> Judgement:
        """The operator's judgement of the current proposal's candidates (cleared with each proposal)."""
        return self._judgement

    @property
    def ranking(self) -> tuple[int, ...]:
        """Ranking mode: the candidates ranked so far, best first."""
        return self._judgement.ranking

    @property
    def aux(self) -> tuple[int, ...]:
        """Guided mode: the candidates marked as auxiliary good actions."""
        return self._judgement.aux

    @property
    def a0(self) -> Action | None:
        """Ranking mode: the operator's optimal action."""
        return self._judgement.a0

    @property
    def a0_better(self) -> bool:
        """Ranking mode: a0 judged better than every candidate."""
        return self._judgement.a0_better

    @property
    def safety(self) -> Mapping[int, SafetyRecord]:
        """This proposal's latest safety check of each candidate checked, by candidate."""
        return self._judgement.checks

    def _apply(self, label: str, transition: Callable[[Judgement], Judgement],
               said: Callable[[Judgement], str] | None = None) -> Judgement | None:
        """Apply ``transition`` to the judgement and show it (table, status, viewer); a refusal is logged
        as ``label: reason`` and changes nothing. Returns the new judgement, or None when refused."""
        try:
            new = transition(self._judgement)
        except Refusal as r:
            self.refuse(f"{label}: {r.reason}")
            return None
        self._judgement = new
        if said is not None:
            self.log_line(said(new))
        self._refresh()
        return new

    # -- helpers -------------------------------------------------------------------------------
    def log_line(self, text: str) -> None:
        self.messages.append(text)
        with contextlib.suppress(Exception):  # not mounted (yet / any more)
            self.log_pane.write(text)

    def refuse(self, text: str) -> None:
        self.log_line(f"refused: {text}")
        self.bell()

    # -- keys that follow the state (console.tui.keys) ---------------------------------------------
    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        """Textual asks before it runs or shows a binding: True shown, None greyed, False hidden."""
        if action in GATED:
            return availability(self, action).state
        return True

    def _may(self, action: str) -> bool:
        """Whether ``action`` applies now; refused with the reason when it does not."""
        a = availability(self, action)
        if not a.state:
            self.refuse(a.why)
        return bool(a.state)

    async def action_explain(self, action: str) -> None:
        """A key whose action does not apply now says why (or runs, if the state changed since)."""
        if availability(self, action).state:
            await self.run_action(action)
        elif action == "cancel":
            self.log_line("escape cancels; nothing to cancel now (the emergency stop is space or ctrl+e)")
        else:
            self._may(action)

    def key_rows(self) -> list[tuple[str, str, str]]:
        """Every key: (keys, what it does, whether it applies now and why not), for the key list."""
        rows = []
        for b in KEYS:
            keys = " / ".join(k.replace("question_mark", "?") for k in b.key.split(","))
            if b.action not in GATED:
                now = "yes, on every screen" if b.action == "estop" else "yes"
            else:
                a = availability(self, b.action)
                now = "yes" if a.state else ("greyed: " if a.state is None else "not now: ") + a.why
            rows.append((keys, f"{b.description}: {b.tooltip}", now))
        return rows + [(k, does, "yes") for k, does in WIDGET_KEYS]

    def action_keys(self) -> None:
        self.push_screen(KeysScreen(self.key_rows()))

    def _ask(self, question: str, on_yes, title: str, yes: str = "yes") -> None:
        """Show what an action will do and run ``on_yes`` only on ``y`` (escape or n: nothing happens)."""
        if isinstance(self.screen, ConfirmScreen):
            self.refuse(f"{title.lower()}: answer the open question first")
            return

        def answered(ok: bool | None) -> None:
            if ok:
                on_yes()
            else:
                self.log_line(f"{title.lower()}: cancelled, nothing done")
            self._update_status()

        self.push_screen(ConfirmScreen(question, title=title, yes=yes), answered)

    def action_cancel(self) -> None:
        """escape: cancel picking points in the viewer. It never stops the robot (space does)."""
        if not self._may("cancel"):
            return
        try:
            self.viewer.cancel_pick()
        except Exception as exc:
            self.log_line(f"viewer: {exc}")
        self.log_line("picking cancelled")
        self._update_status()

    @property
    def selected(self) -> int | None:
        """The candidate under the table cursor (rows may be sorted: this is the candidate index)."""
        if self.proposal is None or not self.proposal.candidates or not self.table.row_count:
            return None
        key = self.table.coordinate_to_cell_key(Coordinate(self.table.cursor_row, 0)).row_key.value
        return int(key) if key is not None else None

    def select(self, index: int) -> None:
        """Move the table cursor to candidate ``index`` (the viewer follows)."""
        if self.proposal is None or not 0 <= index < len(self.proposal.candidates):
            self.refuse(f"no candidate {index}")
            return
        self.table.move_cursor(row=self.table.get_row_index(str(index)))

    def _safety_of(self, i: int) -> tuple[bool | None, str]:
        """(False, why) when candidate ``i`` is off the table or failed a check; (True, "") when it
        passed one; (None, "") when unchecked."""
        try:
            self.loop.task.validate_action(self.proposal.candidates[i])
        except ValueError as exc:
            return False, f"invalid: {exc}"
        rec = self._judgement.check_of(i)
        if rec is None:
            return None, ""
        return rec.ok, "" if rec.ok else "; ".join(rec.reasons) or "failed the safety check"

    def _metric_series(self) -> list[Any]:
        """The trial's metrics: the initial state's (when recorded), then after each executed step."""
        if self.loop.trial is not None and self._init_key != (self.loop.session_id, self.loop.trial):
            self._init_key = (self.loop.session_id, self.loop.trial)
            trials = self.store.trials(self.loop.session_id)
            self._init_metrics = next((t.initial_metrics for t in trials if t.index == self.loop.trial), None)
        out = [self._init_metrics] if self._init_metrics is not None else []
        return out + [h.metrics for h in self.loop.history if h.metrics is not None]

    def _last_metrics(self) -> Any:
        series = self._metric_series()
        return series[-1] if series else None

    def status_line(self) -> str:
        """The persistent status line: mode, trial and step, E-STOP, what runs; viewer and phase timings."""
        loop = self.loop
        mode = f"mode {self.mode}"
        if self.mode == SessionMode.AUTONOMOUS:
            mode += (", RAS running" if self.auto_running else ", RAS paused (g)" if self.ras_started
                     else ", RAS not started (g)")
        trial = (loop.trial if loop.trial is not None
                 else "- (next after the reset: n)" if self.reset_pending and not self.busy else "-")
        estop = ("E-STOP clear" if loop.halted is None
                 else f"E-STOP ENGAGED: {loop.halted} (e clears it)")
        parts = [mode, f"trial {trial}  step {loop.step_index}/{loop.task.max_steps}", self.phase(), estop]
        if self.busy:
            parts.append(self.busy + "…")
        viewer = "viewer none"
        if self.viewer is not None:
            note = self.viewer.port_note
            viewer = f"viewer {self.viewer.url}" + (f" ({note.split(':')[0]})" if note else "")
        notes = dict(self._timing_notes())
        timings = notes.get("Timings", "timings: none yet")
        if self.proposal is not None and "Last step" in notes:  # the last decision's own phases too
            timings += f"  |  last step {notes['Last step']}"
        return "  |  ".join(parts) + "\n" + viewer + "  |  " + timings

    def phase(self) -> str:
        """Where the trial's lifecycle stands: reset (the cell's or the operator's), stepping, or ended."""
        loop = self.loop
        if loop.trial is not None:
            return "phase stepping"
        if self.busy == "resetting" or (self.busy and self.reset_pending):
            return "phase reset (the cell re-draws its initial state)"
        ended = f" (trial {self.ended[0]}: {self.ended[1]})" if self.ended else ""
        if not self.reset_pending:  # the first trial opens on the cell as it is
            return "phase stepping (trial opening)" if self.busy else "phase reset (n observes the cell as it is)"
        if loop.reset_cell is None:
            again = " to trial " + str(self.ended[0]) + "'s initial state" if self.reset_seed is not None and self.ended else ""
            return f"phase reset{ended}: reset the object{again}, then press n"
        return f"phase ended{ended}: n resets the cell and starts the next trial"

    def _status_details(self) -> str:
        """The main screen's lines under the status line: metrics, then task, session, sort, target, ranking."""
        loop = self.loop
        line2 = "metrics: none yet"
        m = self._last_metrics()
        if m is not None:
            thr, metric = loop.task.success_threshold, loop.task.success_metric
            line2 = (f"metrics: IoU {m.iou:.3f}  coverage {m.coverage:.3f}  EMD {m.emd * 100:.2f} cm  "
                     f"(success: {metric} {'≤' if metric == 'emd' else '≥'} {thr:g}"
                     f"{', reached' if loop.is_success(m) else ''})")
        elif self.last is not None:
            line2 = f"last: {self.last.decision.kind.value}"
        line3 = f"task {loop.task.name}  |  session {loop.session_id}  |  sort {self.sort_key}  |  target " + (
            f"{self.target.object} #{self.target.id} ({self.target.n_points} points)" if self.target else "none captured")
        if self.mode == SessionMode.RANKING and self.proposal is not None:
            line3 += ("  |  ranking " + (",".join(map(str, self.ranking)) or "-") + "  a0 "
                      + ("set" if self.a0 is not None else "-") + (" (better than all)" if self.a0_better else ""))
        return line2 + "\n" + line3

    def _update_status(self) -> None:
        """Every status line (the main screen's and any screen's on top) and the footer's keys."""
        line = self.status_line()
        engaged = self.loop.halted is not None
        for screen in self.screen_stack:
            for widget in screen.query(StatusLine):
                widget.update(line + ("\n" + self._status_details() if widget is self.status_bar else ""))
                widget.set_class(engaged, "estop")
        self._refresh_keys()

    def _refresh_keys(self) -> None:
        """Re-check which footer keys apply; a no-op once the app is closing (no screen left)."""
        with contextlib.suppress(ScreenStackError, UnknownModeError):
            self.refresh_bindings()

    def _update_plot(self) -> None:
        task = self.loop.task
        metric = task.success_metric
        values = [m.get(metric) for m in self._metric_series()]
        head = f"{metric} over trial {self.loop.trial if self.loop.trial is not None else '-'}"
        if not values:
            self.plot.update(head + "\n(no metrics yet)")
            return
        if metric == "emd":
            lo, hi = 0.0, max(max(values), task.success_threshold) * 1.1 or 1.0
        else:
            lo, hi = 0.0, max(1.0, max(values))
        rows = metric_plot(values[-24:], lo, hi, height=4, threshold=task.success_threshold)
        lines = [head, f"{hi:5.2f}┤" + rows[0], *("     │" + r for r in rows[1:-1]), f"{lo:5.2f}┤" + rows[-1]]
        delta = f" ({values[-1] - values[-2]:+.3f})" if len(values) > 1 else ""
        lines.append(f"latest {values[-1]:.3f}{delta}; ◀ = {task.success_threshold:g}")
        self.plot.update("\n".join(lines))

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
        if self._may("new_step"):
            self._begin_step()

    def action_next_trial(self) -> None:
        if self._may("next_trial"):
            self._begin_step()

    def _begin_step(self) -> None:
        """Observe + propose in a worker (after an ended trial: the cell's reset first)."""
        if self.busy:
            self.refuse(f"new step: busy ({self.busy})")
            return
        self.busy = "resetting" if self.loop.trial is None and self.reset_pending else "observing"
        self.observed = self.proposal = None
        self._reset_judgement()
        self._update_status()
        self.run_worker(self._observe_work, thread=True, group="cell", exit_on_error=False)

    def _open_trial(self) -> None:
        """Open the trial that the next step belongs to (a worker's job). After an ended trial the cell
        is reset first, so a new trial never starts on the last one's object; the very first trial
        starts on the cell as it is."""
        loop = self.loop
        if not self.reset_pending:
            loop.start_trial(seed=loop.seed if loop.trial_seed is None else loop.trial_seed,
                             initial_metrics=self._last_metrics())
            return
        seed = loop.next_trial_seed() if self.reset_seed is None else self.reset_seed
        loop.reset_trial(seed)
        self.reset_pending, self.reset_seed = False, None
        how = "the simulated cell re-drew its initial state" if loop.reset_cell is not None else "reset by the operator"
        self.call_from_thread(self.log_line, f"trial {loop.trial} (seed {seed}): {how}")

    def _reset_judgement(self) -> None:
        """Nothing judged of the current proposal (a new step, proposal, mode, or an ended trial)."""
        n = len(self.proposal.candidates) if self.proposal is not None else 0
        self._judgement = Judgement.cleared(n, ranking=self.mode == SessionMode.RANKING)
        self.checked_all = ()
        self.plans = {}

    def _observe_work(self) -> None:
        try:
            if self.loop.trial is None:  # every observation belongs to an open trial: its step counts
                self._open_trial()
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
        self.observed, self.proposal = observed, proposal
        self._reset_judgement()
        self.timings = (self.loop.step_index, dict(observed.timings) | dict(proposal.timings))
        self._fill_table()
        n = len(proposal.candidates)
        self.log_line(f"step {self.loop.step_index}: {observed.cloud.points.shape[0]} points, {n} candidates"
                      + ("" if n else " (none: override with o)"))
        self._push_viewer()
        self._update_status()
        self._update_plot()
        if self.mode == SessionMode.AUTONOMOUS and self.auto_running:
            self._auto_step()

    # -- the candidates table ----------------------------------------------------------------------
    def _row_order(self) -> list[int]:
        p = self.proposal
        n = len(p.candidates)
        idx = list(range(n))
        if self.sort_key == "reward" and p.rewards is not None:
            return sorted(idx, key=lambda i: (-p.rewards[i], i))
        if self.sort_key == "ranked":
            j = self._judgement
            return sorted(idx, key=lambda i: (j.rank_of(i) or n + (1 if j.is_aux(i) else 2), i))
        if self.sort_key == "safety":
            return sorted(idx, key=lambda i: ({True: 0, None: 1, False: 2}[self._safety_of(i)[0]], i))
        return idx

    def _fill_table(self, keep: int | None = None) -> None:
        """Rebuild the rows in the current sort order; the cursor stays on candidate ``keep``."""
        table = self.table
        table.clear()
        p = self.proposal
        if p is None:
            return
        rank = {i: r + 1 for r, i in enumerate(p.order)} if p.rewards is not None else {}
        for i in self._row_order():
            ok, why = self._safety_of(i)
            safety = "-" if ok is None else "ok" if ok else ("✗ " + why)[:60]
            r = self._judgement.rank_of(i)
            ranked = str(r) if r is not None else ("aux" if self._judgement.is_aux(i) else "")
            cells = [str(i), f"{p.rewards[i]:.3f}" if p.rewards is not None else "-", str(rank.get(i, "-")),
                     safety, ranked, _fmt_params(p.candidates[i])]
            style = GREY if ok is False else ""
            table.add_row(*(Text(c, style=style) for c in cells), key=str(i))
        if keep is not None and 0 <= keep < len(p.candidates):
            table.move_cursor(row=table.get_row_index(str(keep)))

    def _refresh(self) -> None:
        """Show changed judgements (ranking, a0, safety, sort) without moving the selection."""
        self._fill_table(keep=self.selected)
        self._sync_viewer()
        self._update_status()

    def action_cycle_sort(self) -> None:
        self.sort_by(SORT_KEYS[(SORT_KEYS.index(self.sort_key) + 1) % len(SORT_KEYS)])

    def sort_by(self, key: str) -> None:
        """Order the rows by ``key`` (index, reward high first, ranked, safety failed last)."""
        if key not in SORT_KEYS:
            self.refuse(f"sort: unknown key {key!r}; known: {', '.join(SORT_KEYS)}")
            return
        self.sort_key = key
        if key == "reward" and self.proposal is not None and self.proposal.rewards is None:
            self.log_line("sort by reward: no rewards at this step (no scorer); rows stay in index order")
        self._refresh()

    def on_data_table_header_selected(self, event: DataTable.HeaderSelected) -> None:
        if event.data_table is not self.table:
            return
        key = COLUMN_SORT.get(str(event.column_key.value))
        if key is not None:
            self.sort_by(key)

    # -- the viewer ------------------------------------------------------------------------------
    def _viewer_fields(self) -> dict[str, Any]:
        """The part of the viewer's state the app owns (display choices stay the operator's)."""
        p, n, j = self.proposal, len(self.proposal.candidates), self._judgement
        checks = [self._safety_of(i) for i in range(n)]
        known = any(ok is not None for ok, _ in checks)
        return dict(
            rewards=np.asarray(p.rewards) if p.rewards is not None else None,
            safety_ok=tuple(ok for ok, _ in checks) if known else None,
            safety_reasons=tuple(why for _, why in checks) if known else None,
            ranking_active=j.open, ranking=j.ranking, unrankable=j.unrankable,
            a0=None if j.a0 is None else j.a0.points, a0_better=j.a0_better,
            plans=tuple(self.plans.get(i) for i in range(n)) if self.plans else None,
            step=self.loop.step_index, mode=self.mode, metrics_history=tuple(self._metric_series()),
            notes=(("Session", self.loop.session_id),
                   ("Trial", str(self.loop.trial) if self.loop.trial is not None else "-"),
                   *self._timing_notes()),
        )

    def _timing_notes(self) -> tuple[tuple[str, str], ...]:
        """The latest step's phase timings for the viewer's panel, as the status line shows them
        (issue 16: a slow phase on a real cell is seen at once, in the browser too)."""
        if self.timings is None:
            return ()
        rows = [("Timings", f"step {self.timings[0]}: {fmt_timings(self.timings[1]) or 'no phases timed'}")]
        if self.last is not None:
            after = {k: v for k, v in self.last.timings.items() if k in ("check", "execute")}
            if after:
                rows.append(("Last step", f"{self.last.index}: {fmt_timings(after)}"))
        return tuple(rows)

    def _push_viewer(self) -> None:
        """A new step: the whole scene (cloud, candidates) plus the app's fields."""
        if self.viewer is None or self.proposal is None:
            return
        p, o = self.proposal, self.observed
        try:
            cands = (np.stack([a.points for a in p.candidates]).astype(np.float32) if p.candidates
                     else np.zeros((0, 2, 3), np.float32))
            self.viewer.update(self.viewer.state.replace(
                cloud=o.cloud, after=None, task=self.loop.task, target=None, primitive=None, candidates=cands, ranks=None,
                selected=self.selected, picking=None, picked=np.zeros((0, 3), np.float32), message="",
                **self._viewer_fields()))
        except Exception as exc:
            self.log_line(f"viewer: {exc}")

    def _sketch(self, verdict: Verdict, who: str) -> PlanSketch | None:
        """The viewer's drawing of an ok verdict's plan (a worker's job: the first one builds the
        sketcher's own PyBullet world, never the checker's); None without a viewer or when it fails,
        which is logged and never stops the step."""
        if self.viewer is None or not verdict.ok or verdict.plan is None:
            return None
        try:
            with self._sketch_lock:
                if self._sketcher is None:
                    from console.viewer import PlanSketcher

                    self._sketcher = PlanSketcher(getattr(self.loop.checker, "cell", None))
                return self._sketcher.sketch(verdict)
        except Exception as exc:
            self._from_viewer(self.log_line, f"viewer: the plan of {who} is not drawn: {type(exc).__name__}: {exc}")
            return None

    def _sync_viewer(self) -> None:
        if self.viewer is None or self.proposal is None:
            return
        try:
            self.viewer.set_state(**self._viewer_fields())
        except Exception as exc:  # the viewer refuses what it cannot show; the app keeps going
            self.log_line(f"viewer: {exc}")

    # -- viewer → app (viser's thread) ---------------------------------------------------------
    def _from_viewer(self, fn, *args: Any) -> None:
        if threading.get_ident() == getattr(self, "_thread_id", None):
            fn(*args)  # a viewer driven from the app's own thread (tests)
        else:
            self.call_from_thread(fn, *args)

    def _viewer_selected(self, index: int) -> None:
        self._from_viewer(self._select_from_viewer, index)

    def _select_from_viewer(self, index: int) -> None:
        if self._review is not None:
            self._review.select_candidate(index)
        else:
            self.select(index)

    def _viewer_frame(self, event: Any) -> None:
        self._from_viewer(self._frame_from_viewer, event.frame)

    def _frame_from_viewer(self, frame: int) -> None:
        """The review timeline's Step slider moved: the review's steps table follows it."""
        if self._review is not None:
            self._review.follow_frame(frame)

    def _viewer_picked(self, event: Any) -> None:
        self._from_viewer(self._update_status)  # picking ended: escape has nothing to cancel
        if event.action is None:
            return
        if event.purpose == "override":
            self._from_viewer(self.override, event.action)
        elif event.purpose == "a0":
            self._from_viewer(self.annotate_a0, event.action)

    def _viewer_ranked(self, event: Any) -> None:
        self._from_viewer(self._ranking_from_viewer, tuple(event.ranking), tuple(event.unrankable))

    def _ranking_from_viewer(self, ranking: tuple[int, ...], unrankable: tuple[int, ...]) -> None:
        """Clicks in the viewer rank as the keys do; its 'Rest unrankable' finishes like ``u``."""
        if self.mode != SessionMode.RANKING or self.proposal is None or self.busy or self._review is not None:
            return
        if len(self.screen_stack) > 1:  # a question is open: the viewer shows the app's ranking again
            self._sync_viewer()
            return
        if self._apply("viewer ranking", lambda j: j.with_ranking(ranking),
                       lambda j: f"viewer ranking {list(j.ranking)}") is None:
            self._sync_viewer()  # the viewer shows the app's ranking again
        elif unrankable:
            self.action_unrankable()

    def on_data_table_row_highlighted(self, event: DataTable.RowHighlighted) -> None:
        if event.data_table is self.table:
            self._refresh_keys()  # approve / rank depend on the selected candidate
        if event.data_table is not self.table or self.viewer is None or self.proposal is None:
            return
        if self._review is not None or event.row_key.value is None:
            return
        i = int(event.row_key.value)
        if 0 <= i < len(self.proposal.candidates) and self.viewer.state.n == len(self.proposal.candidates):
            try:
                self.viewer.set_selected(i)
            except Exception as exc:
                self.log_line(f"viewer: {exc}")

    # -- decisions -----------------------------------------------------------------------------
    def action_approve(self) -> None:
        """Execute the selected candidate: the key is the confirmation (no question)."""
        if not self._may("approve"):
            return
        i = self.selected
        action = self.proposal.candidates[i]
        self._decide(Choice(Decision.approved(i), action, stage1=self._stage1(action, exclude=i)))

    def action_skip(self) -> None:
        if self._may("skip"):
            self._decide(Choice(Decision.skipped()))

    def action_done(self) -> None:
        if self._may("done"):
            self._decide(Choice(Decision.done()))

    def action_override(self) -> None:
        """Pick two points in the viewer; its Confirm, which shows them, is the question before they run."""
        if not self._may("override"):
            return
        try:
            self.viewer.start_pick("override")
        except ValueError as exc:
            self.refuse(f"override: {exc}")
            return
        self.log_line(f"override: {self._pick_hint()} in the viewer, then confirm")

    def _pick_hint(self) -> str:
        """Which surface each point goes on: grasps on the object, places and sweep ends on the table."""
        from console.viewer._state import SURFACE_WORDS, pick_surface

        kind = self.loop.task.primitive
        return "click the " + ", then the ".join(f"{kind.roles[k]} {SURFACE_WORDS[pick_surface(kind, k)]}"
                                                 for k in (0, 1))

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
        if self.mode != SessionMode.GUIDED:
            return None
        aux = tuple(self.proposal.candidates[j] for j in self.aux if j != exclude)
        return Stage1Annotation(a0, aux)

    def action_toggle_aux(self) -> None:
        if not self._may("toggle_aux"):
            return
        i = self.selected
        self._apply("auxiliary", lambda j: j.toggle_aux(i),
                    lambda j: f"candidate {i} marked auxiliary" if j.is_aux(i) else f"candidate {i} no longer auxiliary")

    def action_rank(self) -> None:
        if self._may("rank"):
            self.rank(self.selected)

    def rank(self, index: int) -> None:
        """Append candidate ``index`` to the ranking (best first); a repeat is refused."""
        if not self._require_ready("rank"):
            return
        if self.mode != SessionMode.RANKING:
            self.refuse("rank: only in ranking mode")
            return
        self._apply("rank", lambda j: j.rank(index), lambda j: f"ranked {index} as {j.rank_of(index)}")

    def action_undo_rank(self) -> None:
        if not self._may("undo_rank"):
            return
        last = self.ranking[-1:]  # the app never keeps an unrankable set: undo takes back the last rank
        self._apply("undo", lambda j: j.undo_rank(), lambda j: f"unranked {last[0]}")

    def action_annotate_a0(self) -> None:
        """Ranking mode: pick a0's two points in the viewer (like an override)."""
        if not self._may("annotate_a0"):
            return
        try:
            self.viewer.start_pick("a0")
        except ValueError as exc:
            self.refuse(f"a0: {exc}")
            return
        self.log_line(f"a0: {self._pick_hint()} in the viewer, then confirm")

    def annotate_a0(self, action: Action) -> None:
        """Set the optimal action a0 of this state (ranking mode); an invalid one is refused."""
        if not self._require_ready("a0"):
            return
        if self.mode != SessionMode.RANKING:
            self.refuse("a0: annotated in ranking mode (in guided mode the executed action is a0)")
            return
        try:
            self.loop.task.validate_action(action)
        except ValueError as exc:
            self.refuse(f"a0: {exc}")
            return
        self._apply("a0", lambda j: j.set_a0(action),
                    lambda j: f"a0 annotated: {_fmt_params(action)}"
                    + ("; press b if it beats every candidate" if not j.a0_better else ""))

    def action_toggle_a0_better(self) -> None:
        if not self._may("toggle_a0_better"):
            return
        self._apply("a0 better", lambda j: j.toggle_a0_better(),
                    lambda j: "a0 judged better than every candidate" if j.a0_better else "a0 no longer judged better")

    def action_unrankable(self) -> None:
        """Finish the ranking: say what will be recorded and what will run, then ask once."""
        if not self._may("unrankable"):
            return
        done = self._judgement.finished()  # the rest set aside; the judgement itself stays open until yes
        try:
            ann = RankingAnnotation(done.n, done.ranking, done.unrankable, a0=done.a0, a0_better=done.a0_better)
        except ValueError as exc:
            self.refuse(f"ranking: {exc}")
            self._sync_viewer()
            return
        choice = ranked_choice(self.proposal.candidates, ann)
        proposal = self.proposal

        def record() -> None:
            if self.proposal is not proposal or not self._may("unrankable"):
                self.log_line("rest unrankable: the step changed while asking; nothing done")
                return
            self.log_line(f"ranking {list(ann.ranking)}, unrankable {list(ann.unrankable)}, a0 "
                          + ("annotated" if ann.a0 is not None else "none") + (" (better)" if ann.a0_better else ""))
            self._decide(choice)

        self._ask(self._ranking_question(ann, choice), record, title="Finish the ranking",
                  yes="record and execute" if choice.action is not None else "record")
        self._sync_viewer()  # the viewer's "Rest unrankable" ended its ranking: it stays open until yes

    def _ranking_question(self, ann: RankingAnnotation, choice: Choice) -> str:
        ranked = ", ".join(map(str, ann.ranking)) or "none"
        lines = [f"Record the ranking (best first): {ranked}; unrankable: {', '.join(map(str, ann.unrankable)) or 'none'}; "
                 f"a0: {'annotated' if ann.a0 is not None else 'none'}{' (better than every candidate)' if ann.a0_better else ''}."]
        if choice.action is None:
            lines.append("Nothing runs: nothing is ranked and no a0 was annotated, so the step is recorded as skipped.")
        elif choice.decision.candidate is None:
            why = "judged better than every candidate" if ann.a0_better else "nothing is ranked"
            lines.append(f"Then the robot executes a0 ({why}): {_fmt_params(choice.action)}.")
        else:
            fb = choice.fallbacks
            then = "" if not fb else (f"; if the safety check refuses it, candidate {fb[0]}." if len(fb) == 1 else
                                      f"; if the safety check refuses it, candidates {', '.join(map(str, fb))} in that order.")
            lines.append(f"Then the robot executes candidate {choice.decision.candidate}: {_fmt_params(choice.action)}"
                         + (then or "."))
        return "\n".join(lines)

    def action_check_all(self) -> None:
        """Run the full safety check on every candidate (a worker) and grey out the failures."""
        if not self._may("check_all"):
            return
        self.busy = "checking"
        self._update_status()
        proposal = self.proposal
        self.run_worker(lambda: self._check_work(proposal), thread=True, group="cell", exit_on_error=False)

    def _check_work(self, proposal: Proposal) -> None:
        records, plans = [], {}
        try:
            for i, action in enumerate(proposal.candidates):
                try:
                    verdict = self.loop.check(action)
                except ValueError as exc:  # off the table / wrong primitive
                    records.append(SafetyRecord(ok=False, reasons=(str(exc),), candidate=i, source="check_all"))
                    continue
                records.append(SafetyRecord.from_verdict(verdict, candidate=i, source="check_all"))
                if (sketch := self._sketch(verdict, f"candidate {i}")) is not None:
                    plans[i] = sketch
        except Exception as exc:
            self.call_from_thread(self._work_failed, "check", exc)
            return
        self.call_from_thread(self._show_checks, proposal, records, plans)

    def _show_checks(self, proposal: Proposal, records: list[SafetyRecord],
                     plans: dict[int, PlanSketch] | None = None) -> None:
        self.busy = None
        if proposal is not self.proposal:
            return
        for rec in records:
            self.plans.pop(rec.candidate, None)  # the latest check's plan, or none when it failed
        self.plans.update(plans or {})
        self.checked_all = tuple(records)  # the latest check of every candidate is what the step keeps
        bad = [r for r in records if not r.ok]
        self.log_line(f"safety check: {len(records) - len(bad)} passed, {len(bad)} failed")
        for r in bad:
            self.log_line(f"  candidate {r.candidate}: {'; '.join(r.reasons)}")

        def checked(j: Judgement) -> Judgement:
            for rec in records:
                j = j.with_check(rec.candidate, rec)
            return j

        self._apply("check", checked)

    def action_ras_start(self) -> None:
        """g in autonomous mode, the first time: what RAS will do, asked once."""
        if not self._may("ras_start"):
            return
        self._ask(self._ras_question(), lambda: self._may("ras_start") and self._start_ras(),
                  title="Start autonomous RAS", yes="start RAS")

    def action_ras_pause(self) -> None:
        if self._may("ras_pause"):
            self.auto_running = False
            self.log_line("autonomous RAS paused (after the current step)")
            self._update_status()

    def action_ras_resume(self) -> None:
        """g after RAS was started: the key is the confirmation."""
        if self._may("ras_resume"):
            self._start_ras()

    def _ras_question(self) -> str:
        how = self.loop.method.name if self.loop.method is not None else "the policy's candidates and their rewards"
        return (f"The robot executes the best-rewarded safe candidate ({how}), step after step, until success, "
                f"the step limit ({self.loop.task.max_steps} steps a trial) or a stop, and pauses when the trial "
                "ends (g resumes it on the next one). g pauses RAS; space stops the robot.")

    def _start_ras(self) -> None:
        if self.loop.halted is not None:
            self.refuse("RAS: the E-STOP is engaged; clear it first (e)")
            return
        self.auto_running = True
        self.ras_started = True
        self.log_line("autonomous RAS started")
        self._update_status()
        if not self.busy and self.proposal is not None:
            self._auto_step()
        elif not self.busy:
            self._begin_step()

    def _auto_step(self) -> None:
        try:
            choice = ras_choice(self.proposal)
        except ValueError as exc:
            self.auto_running = False
            self.refuse(str(exc))
            return
        self._decide(choice)

    # -- modes ------------------------------------------------------------------------------------
    def action_cycle_mode(self) -> None:
        if not self._may("cycle_mode"):
            return
        self.request_mode(MODES[(MODES.index(self.mode) + 1) % len(MODES)])

    def request_mode(self, mode: SessionMode | str) -> None:
        """Switch to ``mode`` (autonomous asks first); refused while busy or without a proposer."""
        if mode not in MODES:
            self.refuse(f"mode: unknown mode {mode!r}; known: {', '.join(MODES)}")
            return
        if mode == self.mode:
            self.refuse(f"mode: already in {mode} mode")
            return
        if self.busy:
            self.refuse(f"mode: busy ({self.busy}); switch between steps")
            return
        if self.auto_running:
            self.refuse("mode: autonomous RAS is running; pause it first (g)")
            return
        if mode in NEEDS_PROPOSER and not self.loop.proposes:
            self.refuse(f"mode: {mode} mode needs a policy that proposes candidates (start with --policy CKPT)")
            return
        if mode == SessionMode.AUTONOMOUS:
            if self.loop.halted is not None:
                self.refuse("mode: the E-STOP is engaged; clear it first (e) before autonomous RAS")
                return

            def enter() -> None:
                if self.change_mode(SessionMode.AUTONOMOUS) is not None:
                    self._start_ras()

            self._ask("A new session in autonomous mode starts, and RAS with it. " + self._ras_question(),
                      enter, title="Enter autonomous RAS", yes="enter and start RAS")
            return
        self.change_mode(mode)

    def change_mode(self, mode: SessionMode | str) -> ModeSwitch | None:
        """Record a mode switch: end the open trial ("done"), start a session in ``mode`` that
        continues from the same state, and log the switch in both sessions."""
        if self.busy:
            self.refuse(f"mode: busy ({self.busy}); switch between steps")
            return None
        loop, store = self.loop, self.store
        old_mode, old_id = self.mode, loop.session_id
        old = store.get_session(old_id)
        last = self._last_metrics()
        ended = loop.trial
        try:
            new = store.create_session(loop.task, mode, old.operator, cell_hash=old.cell_hash, policy=old.policy,
                                       notes=f"switched from {old_id} ({old_mode}) in the console")
        except ValueError as exc:
            self.refuse(f"mode: {exc}")
            return None
        if ended is not None:
            loop.end_trial(TrialOutcome.DONE)
            loop.trial = None
        store.log_event(old_id, "mode_switched", {"to_mode": mode, "to_session": new.id}, trial=ended)
        store.log_event(new.id, "mode_switched", {"from_mode": old_mode, "from_session": old_id})
        loop.session_id = new.id
        started = loop.start_trial(seed=loop.trial_seed, initial_metrics=last) if ended is not None else None
        switch = ModeSwitch(old_mode, mode, old_id, new.id, ended, started)
        self.switches.append(switch)
        self.mode = SessionMode(mode)
        self.ras_started = False  # a new autonomous session asks again
        self._reset_judgement()
        self.log_line(f"mode {old_mode} → {mode}: new session {new.id}"
                      + (f" (trial {ended} of {old_id} ended as done)" if ended is not None else ""))
        if self.proposal is not None:
            self._fill_table(keep=self.selected)
            self._push_viewer()
        self._update_status()
        self._update_plot()
        return switch

    # -- target capture + review ---------------------------------------------------------------------
    def action_capture_target(self) -> None:
        """Capture the current segmented cloud as this object's target: what it replaces, asked once."""
        if not self._may("capture_target"):
            return
        observed, step, old = self.observed, self.loop.step_index, self.target
        what = f"{self.loop.task.name}/{self.object_name}"
        question = (f"Capture the current segmented cloud ({len(observed.cloud)} points, step {step}) as the "
                    f"target of {what}?\n")
        if old is not None:
            when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(old.created))
            question += (f"It replaces target #{old.id} ({old.n_points} points, captured {when}) as the latest: "
                         "the old capture stays in the store, but ")
        else:
            question += "There is no target yet: "
        question += ("a real cell's metrics and success check score against the latest capture from the next "
                     "step (the simulated cell keeps its own target).")
        self._ask(question, lambda: self._capture(observed, step), title="Capture the target", yes="capture")

    def _capture(self, observed: Observed, step: int) -> None:
        try:
            info = self.store.save_target(
                self.loop.task, self.object_name, observed.cloud, session_id=self.loop.session_id,
                note=f"captured in the console, session {self.loop.session_id} step {step}")
        except ValueError as exc:
            self.refuse(f"target: {exc}")
            return
        self.target = info
        self.log_line(f"target #{info.id} captured for {info.task}/{info.object}: {info.n_points} points "
                      "(a real cell's metrics use the latest capture; the simulated cell keeps its own)")
        self._update_status()

    def _live_cloud(self, session_id: str, trial: int) -> Any:
        """The cell's current cloud when (session_id, trial) is the open trial and it was observed (the
        review's final frame of that trial), else None."""
        if (session_id, trial) == (self.loop.session_id, self.loop.trial) and self.observed is not None:
            return self.observed.cloud
        return None

    def action_review(self) -> None:
        if not self._may("review"):
            return
        self._review = ReviewScreen(self.store, self.viewer, status_line=self.status_line,
                                    refresh_status=self._update_status, log=self.log_line,
                                    live_cloud=self._live_cloud)

        def closed(_: None) -> None:
            self._review = None
            if self.viewer is not None:  # leave the viewer's review: its timeline, the after-view
                try:
                    self.viewer.set_timeline([])
                    self.viewer.set_state(after=None, mode=self.mode)
                except Exception as exc:
                    self.log_line(f"viewer: {exc}")
            self._push_viewer()

        self.push_screen(self._review, closed)

    # -- check + execute + record ----------------------------------------------------------------
    def _decide(self, choice: Choice) -> None:
        if choice.action is not None and self.loop.halted is not None:  # every path that moves comes here
            self.auto_running = False
            self.refuse(f"{choice.decision.kind.value}: the E-STOP is engaged; clear it first (e)")
            self._update_status()
            return
        choice = dataclasses.replace(choice, checks=self.checked_all)  # h's verdicts are kept with the step
        self.busy = "executing" if choice.action is not None else "recording"
        self._update_status()
        observed, proposal = self.observed, self.proposal
        self.run_worker(lambda: self._finish_work(observed, proposal, choice), thread=True, group="cell",
                        exit_on_error=False)

    def _finish_work(self, observed: Observed, proposal: Proposal, choice: Choice) -> None:
        try:
            if self.loop.trial is None:  # not expected (the observation opened it); never record outside one
                self._open_trial()
            out = self.loop.finish_step(observed, proposal, choice, timeout_s=self.timeout_s,
                                        on_safe=lambda i, v: self._safe_to_run(proposal, i, v))
        except Exception as exc:
            self.call_from_thread(self._work_failed, "step", exc)
            return
        ended = self._step_ends_trial(out)
        if ended is not None:  # here, in the worker: the trial's final observation may need a capture
            try:
                self.loop.end_trial(ended)
            except Exception as exc:
                self.call_from_thread(self.log_line, f"trial {self.loop.trial} could not be ended as {ended}: "
                                                     f"{type(exc).__name__}: {exc}; it stays open")
                ended = None
        self.call_from_thread(self._after_step, observed, proposal, out, ended)

    def _step_ends_trial(self, out: StepOutcome) -> TrialOutcome | None:
        """How a recorded step ends its trial: an emergency stop, the operator's done, success, the step limit."""
        if out.stopped:
            return TrialOutcome.STOPPED
        if out.decision.kind.value == "done":
            return TrialOutcome.DONE
        if self.loop.is_success(out.metrics):
            return TrialOutcome.SUCCESS
        if self.loop.step_index >= self.loop.task.max_steps:
            return TrialOutcome.MAX_STEPS
        return None

    def _safe_to_run(self, proposal: Proposal, index: int | None, verdict: Verdict) -> None:
        """The worker's check passed: sketch the plan about to run (a candidate's; an override or a0 is
        no candidate) and draw it while the robot executes."""
        if index is None or (sketch := self._sketch(verdict, f"candidate {index}")) is None:
            return
        self._from_viewer(self._show_plan, proposal, index, sketch)

    def _show_plan(self, proposal: Proposal, index: int, sketch: PlanSketch) -> None:
        """Keep the running candidate's plan and select it, so the viewer draws what the robot does."""
        if proposal is not self.proposal:
            return
        self.plans[index] = sketch
        self._sync_viewer()
        if self.selected != index:
            self.select(index)

    def _after_step(self, observed: Observed, proposal: Proposal, out: StepOutcome,
                    ended: TrialOutcome | None = None) -> None:
        """The recorded step on screen; ``ended``: the outcome the worker ended its trial with."""
        self.busy = None
        self.last = out
        self.timings = (out.index, dict(out.timings))
        self.observed = self.proposal = None
        kind = out.decision.kind.value
        for v in out.verdicts:
            if not v.ok:
                who = "override" if v.candidate is None else f"candidate {v.candidate}"
                self.log_line(f"safety refused {who}: {'; '.join(v.reasons)}")
        nothing_safe = out.action is None and choice_needs_action(kind)
        if out.execution is not None:
            ex = out.execution
            self.log_line(f"step {out.index}: {kind} {out.chosen if out.chosen is not None else ''} → "
                          f"{ex.status.value}{': ' + ex.message if ex.message else ''}")
        elif nothing_safe:
            self.log_line(f"step {out.index}: {kind}: nothing safe to execute")
        else:
            self.log_line(f"step {out.index}: {kind}")
        if out.metrics is not None:
            self.log_line(f"  IoU {out.metrics.iou:.3f}  coverage {out.metrics.coverage:.3f}  "
                          f"EMD {out.metrics.emd * 100:.2f} cm")
        if out.stopped:
            self.log_line("EMERGENCY STOP: the step is recorded as stopped and the trial ended; clear the "
                          "E-STOP (e) before anything executes again, n starts the next trial")
        if (out.execution is not None and not out.execution.ok and not out.stopped) or nothing_safe:
            self.auto_running = False
        if ended is not None:
            self.log_line(f"trial {self.loop.trial} ended: {ended}")
            self.ended = (self.loop.trial, str(ended))
            self.loop.trial = None
            self.reset_pending = True
            self.auto_running = False
        self._update_plot()
        if nothing_safe and ended is None:
            # Nothing moved: the same state and candidates stay, the refused ones greyed out.
            self.observed, self.proposal = observed, proposal
            checked = {v.candidate: v for v in (*self.checked_all, *out.verdicts) if v.candidate is not None}
            plans = {i: p for i, p in self.plans.items() if i in checked and checked[i].ok}
            self._reset_judgement()
            for i, rec in checked.items():  # every failure known at this state stays grey (all recorded already)
                self._judgement = self._judgement.with_check(i, rec)
            self.plans = plans  # and every plan that passed stays drawn
            self.log_line("the state is unchanged: choose another candidate, override (o), or observe again (n)")
            self._fill_table(keep=out.decision.candidate)  # stay on the refused one: its reason shows
            self._push_viewer()
            self._update_status()
            return
        self._fill_table()
        self._update_status()
        if ended is not None and self.loop.reset_cell is None and not out.stopped:
            self.log_line("reset the object on the table, then press n to start the next trial")
        elif not out.stopped:
            self._begin_step()  # after an ended trial: the cell's reset, then the next trial's step 0

    # -- re-record / discard the open trial (never deleted: ended with an outcome that says so) ------------
    def action_rerecord_trial(self) -> None:
        """End the open trial as ``rerecorded`` (asked once) and record it again from its seed's initial state."""
        self._abandon_trial(TrialOutcome.RERECORDED)

    def action_discard_trial(self) -> None:
        """End the open trial as ``discarded`` (asked once); the next trial starts after the reset."""
        self._abandon_trial(TrialOutcome.DISCARDED)

    def _abandon_trial(self, outcome: TrialOutcome) -> None:
        again = outcome is TrialOutcome.RERECORDED
        action = "rerecord_trial" if again else "discard_trial"
        if not self._may(action):
            return
        loop = self.loop
        trial, seed, n = loop.trial, loop.trial_seed, loop.step_index
        if again:
            then = (f"The simulated cell then re-draws the initial state of seed {seed} and a new trial records it again."
                    if loop.reset_cell is not None else
                    "Then put the object back as it was at the start of this trial and press n to record it again.")
        else:
            then = ("The simulated cell then re-draws the next seed's initial state for the next trial."
                    if loop.reset_cell is not None else "Then reset the object and press n for the next trial.")
        question = (f"Trial {trial} (seed {seed}, {n} recorded step{'s' if n != 1 else ''}) ends as '{outcome}'. Its "
                    "steps stay in the store, marked, and training data leaves them out.\n" + then)

        def end() -> None:
            if not self._may(action) or loop.trial != trial:  # the state changed while asking
                self.refuse(f"{action.replace('_', ' ')}: trial {trial} is no longer the open one")
                return
            loop.end_trial(outcome)
            loop.trial, self.reset_pending, self.ended = None, True, (trial, str(outcome))
            self.reset_seed = seed if again else None
            self.observed = self.proposal = None
            self._reset_judgement()
            self.log_line(f"trial {trial} ended: {outcome} (kept in the store, left out of training data)")
            self._fill_table()
            self._update_plot()
            self._update_status()
            if loop.reset_cell is None:
                what = f"back to trial {trial}'s initial state" if again else "on the table"
                self.log_line(f"reset the object {what}, then press n to start the next trial")
            else:
                self._begin_step()  # the cell's reset (the same seed when re-recording), then step 0

        title = "Re-record the trial" if again else "Discard the trial"
        self._ask(question, end, title=title, yes="re-record" if again else "discard")

    async def action_quit(self) -> None:
        if self._may("quit"):
            self.exit()

    # -- emergency stop ----------------------------------------------------------------------------
    def action_estop(self) -> None:
        """Stop the robot now, through the loop's emergency stop (``Robot.stop``, then an
        ``emergency_stop`` event); execution stays blocked until the operator clears it (``e``)."""
        self.auto_running = False
        executing = self.busy == "executing"
        try:
            payload = self.loop.emergency_stop("operator pressed E-STOP" + (" during execution" if executing else ""))
        except Exception as exc:  # the robot was told first; only the record failed
            self.log_line(f"EMERGENCY STOP sent, but not recorded: {type(exc).__name__}: {exc}")
        else:
            if "stop_error" in payload:
                self.log_line(f"EMERGENCY STOP failed at the robot: {payload['stop_error']}")
        self.log_line("EMERGENCY STOP sent to the robot" + ("" if executing else " (it was idle)")
                      + "; execution is blocked until you clear it (e)")
        self._update_status()

    def action_clear_estop(self) -> None:
        """Release the emergency stop, asked once; recorded as ``emergency_stop_cleared``."""
        if not self._may("clear_estop"):
            return
        reason = self.loop.halted

        def clear() -> None:
            if not self._may("clear_estop"):
                return
            self.loop.clear_emergency_stop()
            self.log_line("E-STOP cleared: execution is allowed again")
            self._update_status()

        self._ask(f"The emergency stop is engaged: {reason}.\nClearing it allows execution again. Nothing moves "
                  "until you approve a step, confirm a ranking or an override, or start / resume RAS.",
                  clear, title="Clear the E-STOP", yes="clear it")
