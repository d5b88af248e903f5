"""``deformpam bench``: measured figures of this machine (recorded in docs/BENCHMARKS.md)."""

from __future__ import annotations

import argparse
import json
import platform
import statistics

from rich.console import Console
from rich.table import Table

from hardware.sim.rollout import time_primitives
from hardware.tasks import TASKS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="measure speed figures (see docs/BENCHMARKS.md)",
                       description="Benchmarks. Medians over repeated runs, measured side by side in one process.")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH")
    s = bsub.add_parser("sim", help="median seconds of physics per primitive, per task, at default sizes",
                        description="Times the physics of expert primitives from seeded states (default sizes).")
    s.add_argument("--steps", type=int, default=10, help="primitives timed per seed (default 10)")
    s.add_argument("--seeds", type=int, default=2, help="initial states per task (default 2)")
    s.add_argument("--task", action="append", choices=sorted(TASKS), help="only these tasks (repeatable)")
    s.add_argument("--json", action="store_true", help="print JSON only")
    s.set_defaults(func=bench_sim)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def bench_sim(args: argparse.Namespace) -> int:
    tasks = args.task or list(TASKS)
    result: dict[str, dict] = {}
    for name in tasks:
        times: list[float] = []
        for seed in range(args.seeds):
            times += time_primitives(name, n_steps=args.steps, seed=seed)
        result[name] = {"step_s": statistics.median(times), "max_s": max(times), "n": len(times)}
    if args.json:
        print(json.dumps(result))
        return 0
    t = Table(title=f"simulated primitive, median wall seconds ({platform.processor() or platform.machine()})")
    for c in ("task", "median s", "max s", "n"):
        t.add_column(c, justify="right")
    for name, r in result.items():
        t.add_row(name, f"{r['step_s']:.3f}", f"{r['max_s']:.3f}", str(r["n"]))
    Console().print(t)
    return 0
