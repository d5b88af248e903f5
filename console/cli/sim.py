"""``deformpam sim``: run a policy in the simulated cell and write what it did."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from console.choices import TASKS
from hardware.errors import UsageError

if TYPE_CHECKING:  # the simulator and metrics (torch, POT) load when a trial runs, not for --help
    from hardware.sim.rollout import Rollout


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim",
        help="run a policy in the simulated cell, writing top-down PNGs and metrics.json",
        description=(
            "Run one trial in the simulated cell. Each step's state is drawn top-down over the "
            "task's target (DIR/step_NNN.png) and the metrics after every step are written to "
            "DIR/metrics.json (step 0 is the initial state)."
        ),
    )
    p.add_argument("--task", required=True, choices=sorted(TASKS), help="which task's object and target")
    p.add_argument("--seed", type=int, default=0, help="seed of the random initial state (default 0)")
    p.add_argument("--steps", type=int, default=None, help="primitives to run (default: the task's max steps)")
    p.add_argument("--policy", default="expert", choices=["expert"],
                   help="who chooses the actions: the scripted expert (trained policies come with 'deformpam run')")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/sim/TASK-seedS)")
    p.add_argument("--stop-on-success", action="store_true", help="end the trial once the success threshold is met")
    p.add_argument("--json", action="store_true", help="print metrics.json to stdout instead of a table")
    p.set_defaults(func=run)


def metrics_table(ro: Rollout, title: str) -> Table:
    t = Table(title=title)
    for col in ("step", "IoU", "coverage", "EMD (cm)", "sim (s)"):
        t.add_column(col, justify="right")
    for i, m in enumerate(ro.metrics):
        sim_s = f"{ro.sim_seconds[i - 1]:.2f}" if i > 0 else "-"
        t.add_row(str(i), f"{m['iou']:.3f}", f"{m['coverage']:.3f}", f"{m['emd'] * 100:.2f}", sim_s)
    return t


def run(args: argparse.Namespace) -> int:
    from hardware.sim.rollout import run_expert
    from hardware.tasks import get_task

    task = get_task(args.task)
    steps = task.max_steps if args.steps is None else args.steps
    if steps < 0:
        raise UsageError(f"--steps must be >= 0, got {steps}")
    out = args.out or Path("runs/sim") / f"{task.name}-seed{args.seed}"
    console = Console(stderr=args.json)
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("IoU {task.fields[iou]:.3f}"), TimeElapsedColumn(), console=console,
                  transient=True) as prog:
        bar = prog.add_task(f"{task.name} seed {args.seed}", total=steps, iou=0.0)
        ro = run_expert(task.name, args.seed, steps, out, stop_on_success=args.stop_on_success,
                        on_step=lambda i, m: prog.update(bar, completed=i, iou=m["iou"]))
    if args.json:
        print(json.dumps(ro.to_json()))
        return 0
    console.print(metrics_table(ro, f"{task.name}, seed {args.seed}, policy {args.policy}"))
    if ro.success_step is not None:
        console.print(f"success ({task.success_metric} >= {task.success_threshold}) at step {ro.success_step}")
    console.print(f"pictures: {out}/step_*.png   metrics: {out}/metrics.json")
    return 0
