"""The console's keys and when each applies: one table for the footer, the key list and the refusals.

Textual asks ``App.check_action`` before it runs or shows a binding; the app answers from
``availability`` here, so the footer shows only what applies now (True), greys what applies in this
mode but not to this candidate (None) and hides the rest (False). Every gated key has a second,
hidden binding (``explain``) that Textual falls through to when the first is not allowed: the press
then says why instead of doing nothing. Where a key depends on what the operator has judged (ranked, a0)
the rule reads the app's ``console.judgement.Judgement`` and, for a candidate, the refusal of the
transition itself, so the footer and the action refuse alike. See
docs/decisions/0071-keys-that-follow-the-state.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from textual.binding import Binding

from console.judgement import Judgement, Refusal
from sessions import SessionMode


class ConsoleApp(Protocol):
    """What the key rules read of the app (``console.tui.app.ConsoleApp``): named here as a protocol,
    so keys.py does not import the app that imports it (import-linter keeps console acyclic)."""

    auto_running: bool
    busy: str | None
    mode: SessionMode
    loop: Any
    viewer: Any
    proposal: Any
    observed: Any
    ras_started: bool
    reset_pending: bool

    @property
    def selected(self) -> int | None: ...

    @property
    def judgement(self) -> Judgement: ...

    def _safety_of(self, i: int) -> tuple[bool | None, str]: ...

ESTOP_KEYS = "space,ctrl+e"  # space: the biggest key, hit blind; ctrl+e also works inside text fields
MOVES = ("approve", "override", "unrankable", "ras_start", "ras_resume")  # blocked while the E-STOP is engaged


@dataclass(frozen=True)
class Availability:
    """Whether an action applies now: True (shown), None (shown greyed), False (hidden); ``why`` says why not."""

    state: bool | None
    why: str = ""


YES = Availability(True)


def _key(keys: str, action: str, description: str, help_text: str, show: bool = True,
         priority: bool = False) -> Binding:
    return Binding(keys, action, description, show=show, priority=priority, tooltip=help_text)


# The order is the footer's. ``tooltip`` is the longer text of the key list (``?``).
KEYS: tuple[Binding, ...] = (
    _key(ESTOP_KEYS, "estop", "E-STOP", "emergency stop: stops the robot now, on every screen, and blocks "
         "execution until it is cleared (e); recorded as an emergency_stop event", priority=True),
    _key("e", "clear_estop", "clear E-STOP", "release the emergency stop (asks first); recorded"),
    _key("a", "approve", "approve", "execute the selected candidate (the key is the confirmation)"),
    _key("r", "rank", "rank", "ranking mode: rank the selected candidate next (best first)"),
    _key("x,backspace", "undo_rank", "undo", "ranking mode: undo the last rank"),
    _key("z", "annotate_a0", "a0", "ranking mode: pick the optimal action a0's two points in the viewer"),
    _key("b", "toggle_a0_better", "a0 better", "ranking mode: toggle \"a0 beats every candidate\""),
    _key("u", "unrankable", "finish", "ranking mode: set the rest aside as unrankable, record the "
         "ranking and execute the best-ranked candidate (or a0); asks first"),
    _key("k", "toggle_aux", "auxiliary", "guided mode: mark the selected candidate as an auxiliary good action"),
    _key("g", "ras_start", "start RAS", "autonomous mode: start RAS (asks first)"),
    _key("g", "ras_pause", "pause RAS", "autonomous mode: pause RAS after the current step"),
    _key("g", "ras_resume", "resume RAS", "autonomous mode: resume RAS (it was started already)"),
    _key("s", "skip", "skip", "record the step as skipped (nothing moves)"),
    _key("d", "done", "done", "end the trial as done; the next one starts after the reset"),
    _key("o", "override", "override", "pick two points in the viewer and execute them (the viewer's "
         "Confirm is the confirmation)"),
    _key("h", "check_all", "check", "safety-check every candidate now; failures are greyed with the reason"),
    _key("escape", "cancel", "cancel", "cancel what is in progress (picking points in the viewer); "
         "escape never stops the robot"),
    _key("n", "next_trial", "next trial", "start the next trial after the reset (a real cell: once the "
         "object is reset on the table)"),
    _key("n", "new_step", "observe", "capture, segment and propose again at this state"),
    _key("w", "rerecord_trial", "re-record", "end the open trial as re-recorded (kept, marked, left out of "
         "training data) and record it again from the same initial state (asks first)", show=False),
    _key("delete,j", "discard_trial", "discard", "end the open trial as discarded (kept, marked, left out of "
         "training data); the next trial starts after the reset (asks first)", show=False),
    _key("m", "cycle_mode", "mode", "switch mode guided → ranking → autonomous (a new session; "
         "autonomous asks first)"),
    _key("t", "capture_target", "target", "capture the segmented cloud as the object's target (asks first)",
         show=False),
    _key("c", "cycle_sort", "sort", "sort the table: index → reward → ranked → safety (or click a header)",
         show=False),
    _key("v", "review", "review", "review past sessions and their candidates (read-only)", show=False),
    _key("question_mark,f1", "keys", "keys", "every key, and why it does not apply now"),
    _key("q", "quit", "quit", "quit the console (not while the robot executes)"),
)
GATED = frozenset(b.action for b in KEYS) - {"estop", "keys"}


def _fallbacks() -> tuple[Binding, ...]:
    """One hidden binding a key, after the gated ones: Textual tries a key's bindings in order, so when
    none is allowed the press explains why (the first gated action's reason) instead of doing nothing."""
    out: dict[str, Binding] = {}
    for b in KEYS:
        if b.action in GATED and b.key not in out:
            out[b.key] = Binding(b.key, f"explain('{b.action}')", show=False)
    return tuple(out.values())


FALLBACKS = _fallbacks()
# Keys handled by widgets, listed in the key list only.
WIDGET_KEYS: tuple[tuple[str, str], ...] = (
    ("up / down", "move the selection in the candidates table (the viewer follows)"),
    ("click a header", "sort the table by that column"),
    ("ctrl+p", "Textual's command palette (escape closes it)"),
)


def availability(app: ConsoleApp, action: str) -> Availability:
    """When ``action`` applies in ``app``'s state, and why not otherwise (the refusal's text)."""
    rule = _RULES.get(action)
    return YES if rule is None else rule(app)


def _no(why: str) -> Availability:
    return Availability(False, why)


def _judged(label: str, probe: Callable[[], object]) -> Availability:
    """Whether the judgement takes ``probe`` (a transition, tried and thrown away): its refusal, labelled,
    greyed when it is about one candidate (another may do), hidden when the state refuses it."""
    try:
        probe()
    except Refusal as r:
        return Availability(None if r.candidate is not None else False, f"{label}: {r.reason}")
    return YES


def _busy(app: ConsoleApp, label: str) -> Availability | None:
    if app.busy:
        return _no(f"{label}: busy ({app.busy})")
    return None


def _ready(app: ConsoleApp, label: str, moves: bool = False) -> Availability | None:
    """None when a step is observed and nothing runs (and, for moves, the E-STOP is clear)."""
    if (b := _busy(app, label)) is not None:
        return b
    if app.observed is None or app.proposal is None:
        return _no(f"{label}: no step observed yet (press n)")
    if moves and app.loop.halted is not None:
        return _no(f"{label}: the E-STOP is engaged; clear it first (e)")
    return None


def _picking(app: ConsoleApp) -> bool:
    viewer = app.viewer
    return viewer is not None and getattr(viewer.state, "picking", None) is not None


def _estop_clear(app: ConsoleApp) -> Availability:
    if app.loop.halted is None:
        return _no("clear E-STOP: no emergency stop is engaged")
    if app.busy:
        return Availability(None, f"clear E-STOP: wait until the step is recorded ({app.busy})")
    return YES


def _approve(app: ConsoleApp) -> Availability:
    if (r := _ready(app, "approve", moves=True)) is not None:
        return r
    if app.mode == SessionMode.AUTONOMOUS and app.auto_running:
        return _no("approve: autonomous RAS is running")
    i = app.selected
    if i is None:
        return _no("approve: no candidate selected (override with o, or skip with s)")
    ok, why = app._safety_of(i)
    if ok is False:
        return Availability(None, f"approve: candidate {i} failed the safety check ({why}); choose another or override")
    return YES


def _ranking_mode(app: ConsoleApp, label: str, moves: bool = False) -> Availability | None:
    if (r := _ready(app, label, moves)) is not None:
        return r
    if app.mode != SessionMode.RANKING:
        return _no(f"{label}: only in ranking mode")
    return None


def _rank(app: ConsoleApp) -> Availability:
    if (r := _ranking_mode(app, "rank")) is not None:
        return r
    i, j = app.selected, app.judgement
    if i is None:
        return _no("rank: no candidate selected")
    if j.ranking_done:
        return _no("rank: every candidate is ranked; u finishes")
    return _judged("rank", lambda: j.rank(i))


def _undo_rank(app: ConsoleApp) -> Availability:
    if (r := _busy(app, "undo")) is not None:
        return r
    return YES if app.judgement.can_undo else _no("undo: nothing ranked")


def _a0(app: ConsoleApp) -> Availability:
    if (r := _ready(app, "a0")) is not None:
        return r
    if app.mode != SessionMode.RANKING:
        return _no("a0: annotated in ranking mode (in guided mode the executed action is a0)")
    if app.viewer is None:
        return _no("a0: no viewer attached to pick points in")
    if _picking(app):
        return _no("a0: already picking points in the viewer (escape cancels)")
    return YES


def _a0_better(app: ConsoleApp) -> Availability:
    if (r := _ranking_mode(app, "a0 better")) is not None:
        return r
    return YES if app.judgement.a0 is not None else _no("a0 better: annotate a0 first (z)")


def _unrankable(app: ConsoleApp) -> Availability:
    return _ranking_mode(app, "rest unrankable", moves=True) or YES


def _aux(app: ConsoleApp) -> Availability:
    if (r := _ready(app, "auxiliary")) is not None:
        return r
    if app.mode != SessionMode.GUIDED:
        return _no("auxiliary: only in guided mode")
    return YES if app.selected is not None else _no("auxiliary: no candidate selected")


def _ras(app: ConsoleApp, want: str) -> Availability:
    label = {"start": "start RAS", "pause": "pause RAS", "resume": "resume RAS"}[want]
    if app.mode != SessionMode.AUTONOMOUS:
        return _no("go: only in autonomous mode")
    if app.auto_running:
        return YES if want == "pause" else _no(f"{label}: RAS is running (g pauses)")
    if want == "pause":
        return _no("pause RAS: RAS is not running")
    if app.loop.halted is not None:
        return _no(f"{label}: the E-STOP is engaged; clear it first (e)")
    if want == "start" and app.ras_started:
        return _no("start RAS: RAS was started already (g resumes)")
    if want == "resume" and not app.ras_started:
        return _no("resume RAS: RAS was not started yet (g starts it)")
    return YES


def _skip_or_done(label: str):
    def rule(app: ConsoleApp) -> Availability:
        if app.auto_running:
            return _no(f"{label}: autonomous RAS is running (g pauses)")
        return _ready(app, label) or YES

    return rule


def _override(app: ConsoleApp) -> Availability:
    if (r := _ready(app, "override", moves=True)) is not None:
        return r
    if app.auto_running:
        return _no("override: autonomous RAS is running (g pauses)")
    if app.viewer is None:
        return _no("override: no viewer attached to pick points in")
    if _picking(app):
        return _no("override: already picking points in the viewer (escape cancels)")
    return YES


def _check_all(app: ConsoleApp) -> Availability:
    if (r := _ready(app, "check")) is not None:
        return r
    return YES if app.proposal.candidates else _no("check: no candidates to check")


def _cancel(app: ConsoleApp) -> Availability:
    return YES if _picking(app) else _no("escape: nothing to cancel")


def _step(want_next_trial: bool):
    def rule(app: ConsoleApp) -> Availability:
        if (b := _busy(app, "new step")) is not None:
            return b
        if app.auto_running:
            return _no("new step: autonomous RAS is running (g pauses)")
        if app.reset_pending != want_next_trial:
            return _no("next trial: the trial is still open (n observes again)" if want_next_trial
                       else "new step: the trial ended (n starts the next one)")
        return YES

    return rule


def _between_steps(label: str):
    def rule(app: ConsoleApp) -> Availability:
        if (b := _busy(app, label)) is not None:
            return b
        if app.auto_running:
            return _no(f"{label}: autonomous RAS is running; pause it first (g)")
        return YES

    return rule


def _abandon(label: str):
    """Re-record / discard: the open trial, between steps (a step in flight is recorded first)."""
    def rule(app: ConsoleApp) -> Availability:
        if (b := _busy(app, label)) is not None:
            return b
        if app.auto_running:
            return _no(f"{label}: autonomous RAS is running; pause it first (g)")
        if app.loop.trial is None:
            return _no(f"{label}: no trial is open (the last one ended; n starts the next)")
        return YES

    return rule


def _mode(app: ConsoleApp) -> Availability:
    if app.busy:
        return _no(f"mode: busy ({app.busy}); switch between steps")
    if app.auto_running:
        return _no("mode: autonomous RAS is running; pause it first (g)")
    return YES


def _target(app: ConsoleApp) -> Availability:
    if (b := _busy(app, "target")) is not None:
        return b
    return YES if app.observed is not None else _no("target: no segmented cloud yet (press n)")


def _sort(app: ConsoleApp) -> Availability:
    return YES if app.proposal is not None else _no("sort: no candidates to sort")


def _quit(app: ConsoleApp) -> Availability:
    if app.busy == "executing":
        return Availability(None, "quit: the robot is executing; stop it first (space)")
    return YES


_RULES = {
    "clear_estop": _estop_clear, "approve": _approve, "rank": _rank, "undo_rank": _undo_rank,
    "annotate_a0": _a0, "toggle_a0_better": _a0_better, "unrankable": _unrankable, "toggle_aux": _aux,
    "ras_start": lambda app: _ras(app, "start"), "ras_pause": lambda app: _ras(app, "pause"),
    "ras_resume": lambda app: _ras(app, "resume"), "skip": _skip_or_done("skip"), "done": _skip_or_done("done"),
    "override": _override, "check_all": _check_all, "cancel": _cancel, "next_trial": _step(True),
    "new_step": _step(False), "rerecord_trial": _abandon("re-record"), "discard_trial": _abandon("discard"),
    "cycle_mode": _mode, "capture_target": _target,
    "cycle_sort": _sort, "review": _between_steps("review"), "quit": _quit,
}
