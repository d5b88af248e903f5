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
from pathlib import Path

from rich.console import Console
from rich.table import Table

from console.choices import TASKS

DEFAULT_TASK = "tshirt"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="the console on the simulated cell with the shipped SL + DPO checkpoints",
        description=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default=DEFAULT_TASK, choices=sorted(TASKS),
                   help=f"task (default {DEFAULT_TASK}; needs a shipped checkpoint)")
    p.add_argument("--mode", default="autonomous", choices=["guided", "ranking", "autonomous"],
                   help="console mode to start in (default autonomous: RAS proposes, you approve or press g)")
    p.add_argument("--headless", action="store_true", help="no TUI or browser: RAS decides every step")
    p.add_argument("--trials", type=int, default=1, help="headless trials (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first initial state (default 0)")
    p.add_argument("-n", "--candidates", type=int, default=8, help="candidates per step (default 8)")
    p.add_argument("--host", default="127.0.0.1", help="viewer address (default 127.0.0.1; viser has no auth)")
    p.add_argument("--port", type=int, default=8080, help="viewer port (default 8080)")
    p.add_argument("--out", type=Path, default=Path("runs/demo"),
                   help="folder for the demo's sessions and pictures (default runs/demo)")
    p.set_defaults(func=run)


def demo_method(task: str, n_candidates: int = 8):
    """The ``deformpam`` method on the shipped checkpoints of ``task``."""
    from policy.methods import build_method
    from policy.shipped import shipped_checkpoints

    return build_method("deformpam", shipped_checkpoints(task))


def run(args: argparse.Namespace) -> int:
    from hardware.tasks import get_task
    from sessions import open_store

    task = get_task(args.task)
    method = demo_method(task.name)
    store = open_store(args.out / "sessions")
    try:
        if args.headless or not (sys.stdin.isatty() and sys.stdout.isatty()):
            return _headless(args, task, method, store)
        from console.app_run import run_console

        return run_console(task, args.mode, store, method=method, seed=args.seed, n_candidates=args.candidates,
                           host=args.host, port=args.port)
    finally:
        store.close()


def _headless(args: argparse.Namespace, task, method, store) -> int:
    import numpy as np

    from console.headless import run_headless
    from hardware.topdown import save_topdown

    console = Console()
    if args.trials < 1:
        raise ValueError(f"--trials must be >= 1, got {args.trials}")
    console.print(f"[bold]demo[/]: {task.name} on the simulated cell, method [bold]{method.name}[/] "
                  f"(SL {method.identities['sl']}, DPO {method.identities['dpo']}), N = {args.candidates}; "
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

    report = run_headless(task.name, "autonomous", store, trials=args.trials, seed=args.seed, method=method,
                          n_candidates=args.candidates, on_step=on_step)
    for t, trial in enumerate(report.trials):
        steps = list(store.steps(report.session, trial=t, load_observation=True))
        for st, out in zip(steps, trial, strict=True):
            cloud = st.record.observation.cloud.points
            save_topdown(pics / f"trial{t}_step_{out.index:03d}.png", cloud, task,
                         title=f"{task.name} trial {t} step {out.index}: {method.name}", metrics=out.metrics,
                         action=out.action, candidates=list(st.record.candidates))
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
