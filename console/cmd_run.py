"""``deformpam run``: the console's step loop on the cell (the simulated one by default)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from console.choices import SESSIONS_ENV, TASKS
from policy.method_specs import METHODS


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
    p.add_argument("--mode", required=True, choices=["guided", "ranking", "autonomous"])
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
    p.add_argument("--json", action="store_true", help="print the run as JSON (session id and every step)")
    p.set_defaults(func=run)


def method_from_args(args: argparse.Namespace, task: str):
    """The ``policy.methods.Method`` the checkpoint flags ask for (None without any checkpoint)."""
    ckpts = {"sl": args.policy, "dpo": args.dpo, "reward": args.reward, "sl+sl": args.sl_sl}
    ckpts = {k: v for k, v in ckpts.items() if v is not None}
    if not ckpts:
        if args.method is not None:
            raise ValueError(f"--method {args.method} needs checkpoints (--policy, and --dpo/--reward/--sl-sl as it requires)")
        return None
    from policy.methods import build_method, method_spec

    name = args.method or ("deformpam" if "dpo" in ckpts else "sl+explicit-ras" if "reward" in ckpts else
                           "sl+sl" if "sl" not in ckpts else "sl")
    need = method_spec(name).requires
    unused = sorted(set(ckpts) - set(need))
    if unused:
        raise ValueError(f"method {name!r} uses the checkpoints {list(need)}; also given: {unused} (drop them or pick "
                         "another --method)")
    method = build_method(name, ckpts)
    if method.proposer.task.name != task:
        raise ValueError(f"the checkpoint is for task {method.proposer.task.name!r}, not {task!r}")
    return method


def run(args: argparse.Namespace) -> int:
    from console.runtime.headless import run_headless
    from console.runtime.operators import stand_in
    from hardware.tasks import get_task
    from sessions import open_store

    if not args.headless:
        from console.tui.run import run_interactive

        return run_interactive(args)
    task = get_task(args.task)
    if args.trials < 1:
        raise ValueError(f"--trials must be >= 1, got {args.trials}")
    if args.states is not None and args.states < 1:
        raise ValueError(f"--states must be >= 1, got {args.states}")
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    method = method_from_args(args, task.name)
    if args.mode in ("ranking", "autonomous") and method is None:
        raise ValueError(f"--mode {args.mode} needs --policy CKPT (a policy that proposes candidates)")
    choose = stand_in(args.mode, k_aux=args.k_aux)
    console = Console(stderr=args.json)
    store = open_store(args.sessions)
    steps = task.max_steps if args.steps is None else args.steps
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[last]}"), TimeElapsedColumn(), console=console, transient=args.json) as prog:
        total = args.states if args.states is not None else args.trials * steps
        bar = prog.add_task(f"{task.name} {args.mode}", total=total, last="")

        def on_step(trial: int, out) -> None:
            m = out.metrics
            last = f"trial {trial} step {out.index}: {task.success_metric} {m.get(task.success_metric):.3f}" if m else ""
            prog.update(bar, advance=1, last=last)

        report = run_headless(task.name, args.mode, store, steps=steps, trials=args.trials, seed=args.seed,
                              method=method, n_candidates=args.candidates, choose=choose,
                              stop_on_success=not args.no_stop_on_success, on_step=on_step,
                              states=args.states)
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
