"""``deformpam demo``: what ``make demo`` runs: the console on the fake robot with the shipped checkpoints.

In a terminal it opens the Textual console and the 3-D viewer (URL printed) on the simulated cell, with
the shipped SL policy proposing and the shipped DPO model's implicit reward ranking (the ``deformpam``
method): the operator approves, ranks, overrides or lets RAS run (``g``). Without a terminal (CI, a pipe)
or with ``--headless`` it runs the same loop autonomously and prints each step's decision, writing a
top-down picture per step. Either way everything is recorded in the demo's session store.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console
from rich.table import Table

from console.choices import MODES, TASKS
from console.runtime.threads import add_threads_option
from hardware.errors import UsageError

if TYPE_CHECKING:
    import numpy as np

DEFAULT_TASK = "tshirt"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="the console on the simulated cell with the shipped SL + DPO checkpoints",
        description=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default=DEFAULT_TASK, choices=sorted(TASKS),
                   help=f"task (default {DEFAULT_TASK}; needs a shipped checkpoint)")
    p.add_argument("--mode", default="autonomous", choices=MODES,
                   help="console mode to start in (default autonomous: RAS proposes, you approve or press g)")
    p.add_argument("--headless", action="store_true", help="no TUI or browser: RAS decides every step")
    p.add_argument("--trials", type=int, default=1, help="headless trials (default 1)")
    p.add_argument("--steps", type=int, default=None,
                   help="headless: at most this many steps per trial (default: the task's limit)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first initial state (default 0)")
    p.add_argument("-n", "--candidates", type=int, default=8, help="candidates per step (default 8)")
    p.add_argument("--method", default="deformpam", choices=["deformpam", "heatmap", "heatmap-pam"],
                   help="deformpam (the paper's: SL diffusion proposes, DPO's implicit reward picks; default), "
                        "heatmap-pam or heatmap (the heatmap head, where shipped: docs/decisions/0090)")
    p.add_argument("--host", default="127.0.0.1", help="viewer address (default 127.0.0.1; viser has no auth)")
    p.add_argument("--port", type=int, default=8080, help="viewer port (default 8080)")
    add_threads_option(p, "decide")
    p.add_argument("--out", type=Path, default=Path("runs/demo"),
                   help="folder for the demo's sessions and pictures (default runs/demo)")
    p.set_defaults(func=run)


def demo_method(task: str, n_candidates: int = 8, method: str = "deformpam"):
    """``method`` (by default the paper's ``deformpam``) on the shipped checkpoints of ``task``."""
    from policy.methods import build_method
    from policy.shipped import shipped_checkpoints

    return build_method(method, shipped_checkpoints(task, method))


def run(args: argparse.Namespace) -> int:
    from hardware.tasks import get_task
    from sessions import open_store

    task = get_task(args.task)
    method = demo_method(task.name, method=args.method)
    store = open_store(args.out / "sessions")
    try:
        headless = args.headless or not (sys.stdin.isatty() and sys.stdout.isatty())
        from policy.shipped import shipped_checkpoints

        checkpoints = {role: f"{method.identities.get(role, '?')} ({path})"
                       for role, path in shipped_checkpoints(task.name, method.name).items()}
        for line in preamble(task, checkpoints, initial_metrics(task.name, args.seed), args.seed,
                             headless=headless, out=args.out, store_root=store.root):
            print(line)
        if headless:
            return _headless(args, task, method, store)
        from console.runtime.config import RunConfig
        from console.tui.run import run_console

        ckpts = shipped_checkpoints(task.name, method.name)
        config = RunConfig(task=task.name, mode=args.mode, policy=ckpts.get("sl"), dpo=ckpts.get("dpo"),
                           heatmap=ckpts.get("heatmap"), heatmap_dpo=ckpts.get("heatmap-dpo"), method=method.name,
                           seed=args.seed, n_candidates=args.candidates, sessions=store.root, host=args.host,
                           port=args.port)
        return run_console(config, store, method=method)
    finally:
        store.close()


def initial_metrics(task: str, seed: int):
    """The metrics of the first trial's initial state (the simulated cell drawn from ``seed``)."""
    from hardware.sim.registry import make_cell

    return make_cell(task, seed).metrics()


APP_KEYS = ("a approve the selected candidate", "r rank it (ranking mode)", "g start / pause RAS",
            "space E-STOP (e clears it)", "w re-record / j discard the trial", "? every key", "q quit")


def preamble(task, checkpoints: dict[str, str], metrics, seed: int, *, headless: bool, out: Path,
             store_root: Path) -> list[str]:
    """What the demo says before it starts: the task, where its first state starts, the checkpoints, and
    what the operator can do next, so a first run explains itself before the app takes the screen."""
    op = "≤" if task.success_metric == "emd" else "≥"
    lines = [
        f"demo: task {task.name}: {task.description} ({task.primitive.value}, at most {task.max_steps} steps; "
        f"success: {task.success_metric} {op} {task.success_threshold:g})",
        f"demo: trial 0 starts from seed {seed}: IoU {metrics.iou:.3f}  coverage {metrics.coverage:.3f}  "
        f"EMD {metrics.emd * 100:.2f} cm",
        "demo: checkpoints: " + ", ".join(f"{role} {ident}" for role, ident in checkpoints.items()),
    ]
    if headless:
        lines += [f"demo: next: RAS decides every step; pictures go to {out / task.name}/trial*_step_NNN.png, "
                  f"the session to {store_root}",
                  f"demo: review it with: deformpam sessions --sessions {store_root} list, then "
                  f"deformpam sessions --sessions {store_root} show SESSION (or v in the app)"]
    else:
        lines += ["demo: next, in the app: " + "; ".join(APP_KEYS),
                  "demo: the viewer's URL is in the app's status line"]
    return lines


def _headless(args: argparse.Namespace, task, method, store) -> int:
    import numpy as np

    from console.runtime.headless import run_headless
    from hardware.topdown import save_topdown
    from sessions import SessionMode

    console = Console()
    if args.trials < 1:
        raise UsageError(f"--trials must be >= 1, got {args.trials}")
    if args.steps is not None and args.steps < 1:
        raise UsageError(f"--steps must be >= 1, got {args.steps}")
    console.print(f"[bold]demo[/]: {task.name} on the simulated cell, method [bold]{method.name}[/] "
                  f"({', '.join(f'{r} {i}' for r, i in method.identities.items())}), N = {args.candidates} "
                  f"({method.proposal_note(args.candidates)}); "
                  "no terminal or --headless, so RAS decides every step")
    pics = args.out / task.name
    rows: list[tuple] = []

    def on_step(trial: int, out) -> None:
        m = out.metrics
        best = None if out.rewards is None else int(np.argmax(out.rewards))
        reward = "-" if out.rewards is None or out.chosen is None else f"{out.rewards[out.chosen]:+.3f}"
        refused = sum(1 for v in out.verdicts if not v.ok)
        verdict = "no safe candidate" if out.chosen is None else ("safe" + (f" (after {refused} refused)"
                                                                             if refused else ""))
        score = f"{m.get(task.success_metric):.3f}" if m is not None else "-"
        rows.append((str(trial), str(out.index), "-" if out.chosen is None else str(out.chosen),
                     "-" if best is None else str(best), reward, verdict, score))
        console.print(f"trial {trial} step {out.index}: candidate {rows[-1][2]} (reward {reward}), {verdict}, "
                      f"{task.success_metric} {score}")

    report = run_headless(task.name, SessionMode.AUTONOMOUS, store, trials=args.trials, seed=args.seed, method=method,
                          n_candidates=args.candidates, on_step=on_step, steps=args.steps)
    for pic in step_pictures(store, report.session, task, method.name, pics):
        save_topdown(pic.path, pic.points, task, title=pic.title, metrics=pic.metrics, action=pic.action,
                     candidates=list(pic.candidates))
    table = Table(title=f"demo session {report.session}: {task.name}, {method.name}")
    for c in ("trial", "step", "chosen", "top-ranked", "reward", "safety", task.success_metric):
        table.add_column(c, justify="right")
    for r in rows:
        table.add_row(*r)
    console.print(table)
    console.print(f"outcomes: {', '.join(report.outcomes)}. Pictures: {pics}/trial*_step_NNN.png (candidates "
                  f"blue, executed red). Recorded in {store.root} (deformpam sessions --sessions {store.root} show "
                  f"{report.session}).")
    return 0


@dataclass(frozen=True)
class StepPicture:
    """What one demo picture shows: the state a step decided on, with that step's candidates and action.

    points: the recorded observation (N, 3), world frame. metrics: of the same state (the trial's
    initial metrics at step 0, else the last metrics measured before the step), so the title never
    describes another state than the picture; after: the metrics once the step's action ran."""

    path: Path
    trial: int
    step: int
    points: np.ndarray
    metrics: Any
    after: Any
    action: Any
    candidates: tuple
    title: str


def step_pictures(store, session: str, task, method: str, folder: Path) -> list[StepPicture]:
    """One ``StepPicture`` per recorded step of ``session``, read back from the store."""
    pictures = []
    for trial in store.trials(session):
        before = trial.initial_metrics
        for st in store.steps(session, trial=trial.index, load_observation=True):
            r = st.record
            action = r.decision.action if r.decision.candidate is None else r.candidates[r.decision.candidate]
            action = action if r.execution is not None else None  # only what ran is drawn red
            title = f"{task.name} trial {trial.index} step {r.index}: {method}"
            if r.metrics_after is not None:
                title += f" ({task.success_metric} {r.metrics_after.get(task.success_metric):.3f} after it)"
            pictures.append(StepPicture(folder / f"trial{trial.index}_step_{r.index:03d}.png", trial.index, r.index,
                                        r.observation.cloud.points, before, r.metrics_after, action, r.candidates,
                                        title))
            if r.metrics_after is not None:
                before = r.metrics_after
    return pictures
