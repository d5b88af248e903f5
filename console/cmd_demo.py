"""``deformpam demo``: what ``make demo`` runs.

Until the console's viewer and TUI land, the demo runs each task's scripted expert
in the simulated cell and writes its pictures (see docs/ARCHITECTURE.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from hardware.sim.rollout import run_expert
from hardware.tasks import TASKS
from hardware.topdown import save_metric_curves


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the simulated cell with the scripted expert on every task",
                       description="Runs each task's scripted expert on the simulated cell and writes top-down "
                                   "pictures per step and a metric-curve plot per task.")
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default runs/demo)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial states (default 0)")
    p.add_argument("--task", action="append", choices=sorted(TASKS), help="only these tasks (repeatable)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    console = Console()
    tasks = [TASKS[n] for n in (args.task or TASKS)]
    summary = Table(title="demo: scripted expert on the simulated cell")
    for c in ("task", "steps", "IoU", "coverage", "EMD (cm)", "success"):
        summary.add_column(c)
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console) as prog:
        for task in tasks:
            bar = prog.add_task(task.name, total=task.max_steps)
            out = args.out / task.name
            ro = run_expert(task.name, args.seed, task.max_steps, out, stop_on_success=True,
                            on_step=lambda i, m, bar=bar: prog.update(bar, completed=i))
            prog.update(bar, completed=task.max_steps)
            save_metric_curves(out / "curves.png", {f"seed {args.seed}": ro.metrics}, title=f"{task.name}: expert")
            a, b = ro.metrics[0], ro.metrics[-1]
            summary.add_row(task.name, str(len(ro.metrics) - 1), f"{a['iou']:.2f} → {b['iou']:.2f}",
                            f"{a['coverage']:.2f} → {b['coverage']:.2f}",
                            f"{a['emd'] * 100:.1f} → {b['emd'] * 100:.1f}",
                            "yes" if ro.success_step is not None else "no")
    console.print(summary)
    console.print(f"Pictures: {args.out}/<task>/step_NNN.png (state over target) and curves.png per task.")
    return 0
