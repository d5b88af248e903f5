"""``deformpam run``: the console's step loop on the cell (the simulated one by default)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from console.choices import MODES, SESSIONS_ENV, TASKS
from console.runtime.threads import add_threads_option
from hardware.errors import UsageError
from policy.method_specs import METHODS

if TYPE_CHECKING:
    from console.runtime.config import RunConfig


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run", help="run the step loop: guided collection, preference ranking or autonomous RAS",
        description=(
            "Run the console's step loop on the simulated cell: capture, segment, propose, decide, "
            "check (PyBullet + OMPL), execute on the fake robot, record. Modes: guided (stage-1 "
            "collection: a0 + K auxiliary actions), ranking (stage-2: the policy proposes N, the "
            "operator ranks), autonomous (reward-guided action selection). With --headless the "
            "simulated cell's expert (guided) or lookahead oracle (ranking) stands in for the operator. "
            "Everything is recorded in the session store."),
    )
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--mode", required=True, choices=MODES)
    p.add_argument("--headless", action="store_true",
                   help="no TUI or browser: scripted operator decisions (the expert in guided mode, the lookahead oracle in ranking mode, RAS in autonomous mode)")
    p.add_argument("--steps", type=int, default=None, help="max steps per trial (default: the task's)")
    p.add_argument("--trials", type=int, default=1, help="trials to run (default 1)")
    p.add_argument("--states", type=int, default=None,
                   help="run trials (new seeds) until this many states are recorded; overrides --trials")
    p.add_argument("--seed", type=int, default=0, help="seed of the first trial's initial state (then +1 per trial)")
    p.add_argument("--policy", type=Path, default=None, metavar="CKPT",
                   help="SL policy checkpoint that proposes candidates (needed for ranking and autonomous)")
    p.add_argument("--dpo", type=Path, default=None, metavar="CKPT",
                   help="DPO checkpoint finetuned from --policy: its implicit reward orders the candidates")
    p.add_argument("--reward", type=Path, default=None, metavar="CKPT", help="explicit reward head (sl+explicit-ras)")
    p.add_argument("--sl-sl", type=Path, default=None, metavar="CKPT", help="SL+SL checkpoint (method sl+sl)")
    p.add_argument("--heatmap", type=Path, default=None, metavar="CKPT",
                   help="heatmap-head checkpoint ('deformpam train heatmap'; method heatmap, not the paper's)")
    p.add_argument("--heatmap-dpo", type=Path, default=None, metavar="CKPT",
                   help="DPO finetune of --heatmap ('deformpam train heatmap-dpo'): its implicit reward selects "
                        "(method heatmap-pam)")
    p.add_argument("--method", default=None, choices=sorted(METHODS),
                   help="which of the paper's methods proposes and selects (default: deformpam with --dpo, else sl)")
    p.add_argument("-n", "--candidates", type=int, default=8, help="candidates per step (default 8)")
    p.add_argument("--k-aux", type=int, default=9, help="auxiliary actions annotated per state in guided mode")
    p.add_argument("--sessions", type=Path, default=None, metavar="DIR",
                   help=f"sessions root (default: ${SESSIONS_ENV}, else ./data/sessions)")
    p.add_argument("--host", default="127.0.0.1",
                   help="viewer address (default 127.0.0.1; another address is warned about: viser has no authentication)")
    p.add_argument("--port", type=int, default=8080, help="viewer port (default 8080)")
    p.add_argument("--object", default=None, metavar="NAME",
                   help="the object whose target the console's capture key (t) records (default: the task's name)")
    p.add_argument("--no-stop-on-success", action="store_true", help="run every trial to its max steps")
    p.add_argument("--record-frames", action="store_true",
                   help="also store each step's RGB-D frame (about 1 MB a step): the LeRobot export then "
                        "writes the colour frames as video")
    add_threads_option(p, "decide")
    p.add_argument("--json", action="store_true", help="print the run as JSON (session id and every step)")
    p.set_defaults(func=run)


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """The ``RunConfig`` the flags describe (validated as it is made)."""
    from console.runtime.config import RunConfig

    return RunConfig(task=args.task, mode=args.mode, policy=args.policy, dpo=args.dpo, reward=args.reward,
                     sl_sl=args.sl_sl, heatmap=args.heatmap, heatmap_dpo=args.heatmap_dpo,
                     method=args.method, seed=args.seed,
                     n_candidates=args.candidates,
                     sessions=args.sessions, host=args.host, port=args.port, object_name=args.object,
                     record_frames=args.record_frames)


def run(args: argparse.Namespace) -> int:
    if not args.headless:
        from console.tui.run import require_terminal, run_interactive

        require_terminal()  # without a terminal, that is what is said first
        return run_interactive(config_from_args(args))
    from console.runtime.headless import run_headless
    from console.runtime.operators import stand_in
    from hardware.tasks import get_task
    from sessions import open_store

    task = get_task(args.task)
    if args.trials < 1:
        raise UsageError(f"--trials must be >= 1, got {args.trials}")
    if args.states is not None and args.states < 1:
        raise UsageError(f"--states must be >= 1, got {args.states}")
    if args.steps is not None and args.steps < 1:
        raise UsageError(f"--steps must be >= 1, got {args.steps}")
    config = config_from_args(args)
    method = config.build_method()
    choose = stand_in(config.mode, k_aux=args.k_aux)
    console = Console(stderr=args.json)
    store = open_store(config.sessions)
    steps = task.max_steps if args.steps is None else args.steps
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[last]}"), TimeElapsedColumn(), console=console, transient=args.json) as prog:
        total = args.states if args.states is not None else args.trials * steps
        bar = prog.add_task(f"{task.name} {args.mode}", total=total, last="")

        def on_step(trial: int, out) -> None:
            m = out.metrics
            last = f"trial {trial} step {out.index}: {task.success_metric} {m.get(task.success_metric):.3f}" if m else ""
            prog.update(bar, advance=1, last=last)

        report = run_headless(task.name, config.mode, store, steps=steps, trials=args.trials, seed=config.seed,
                              method=method, n_candidates=config.n_candidates, choose=choose,
                              stop_on_success=not args.no_stop_on_success, on_step=on_step,
                              states=args.states, record_frames=config.record_frames)
    if args.json:
        print(json.dumps(report.to_json()))
        return 0
    t = Table(title=f"session {report.session}: {task.name}, {args.mode}")
    for c in ("trial", "steps", "outcome", "IoU", "coverage", "EMD (cm)"):
        t.add_column(c, justify="right")
    for i, (steps_, outcome) in enumerate(zip(report.trials, report.outcomes, strict=True)):
        m = next((s.metrics for s in reversed(steps_) if s.metrics is not None), None)
        cols = (f"{m.iou:.3f}", f"{m.coverage:.3f}", f"{m.emd * 100:.2f}") if m else ("-", "-", "-")
        t.add_row(str(i), str(len(steps_)), outcome, *cols)
    console.print(t)
    console.print(f"recorded in {store.root} (deformpam sessions show {report.session})")
    return 0
