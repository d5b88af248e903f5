"""``deformpam bench``: measured figures of this machine (recorded in docs/BENCHMARKS.md)."""

from __future__ import annotations

import argparse
import json
import platform
import statistics
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from hardware.sim.rollout import run_expert, time_primitives
from hardware.tasks import TASKS, get_task
from hardware.topdown import padded_metric, save_metric_bands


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
    e = bsub.add_parser("expert", help="the scripted experts' metric curves from many seeded initial states",
                        description="Runs each task's scripted expert from --seeds initial states for the task's "
                                    "max steps; writes OUT/expert_<task>.png (mean ± std per step) and "
                                    "OUT/expert.json, and prints the first and last step's levels.")
    e.add_argument("--seeds", type=int, default=20, help="initial states per task (default 20)")
    e.add_argument("--task", action="append", choices=sorted(TASKS), help="only these tasks (repeatable)")
    e.add_argument("--out", type=Path, default=Path("runs/bench"), help="output folder (default runs/bench)")
    e.add_argument("--json", action="store_true", help="print JSON only")
    e.set_defaults(func=bench_expert)
    pol = bsub.add_parser("policy", help="propose latency (one pass vs N passes) and training throughput",
                          description="Median latency of propose(cloud, N) on a 3000-point cloud in one pass "
                                      "and as N single-candidate passes, and training states/s with all "
                                      "auxiliary actions in one pass against a loop over them.")
    pol.add_argument("--checkpoint", type=Path, default=None, help="a policy checkpoint (default: untrained default model)")
    pol.add_argument("--task", default="tshirt", choices=sorted(TASKS), help="task of the untrained default model")
    pol.add_argument("--n", type=int, default=8, help="candidates per proposal (default 8)")
    pol.add_argument("--skip-train", action="store_true", help="only the propose figures")
    pol.add_argument("--json", action="store_true", help="print JSON only")
    pol.set_defaults(func=bench_policy)
    saf = bsub.add_parser("safety", help="safety check, planned check and segmentation latency",
                          description="Median ms to check one action whose straight move is safe (check_ms), "
                                      "one that needs OMPL planning (check_planned_ms), and to segment one "
                                      "FakeCamera frame (segment_ms).")
    saf.add_argument("--repeats", type=int, default=10, help="samples per figure (default 10)")
    saf.add_argument("--seed", type=int, default=0, help="seed of the sampled actions and frames")
    saf.add_argument("--json", action="store_true", help="print JSON only")
    saf.set_defaults(func=bench_safety)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def bench_safety(args: argparse.Namespace) -> int:
    from hardware.bench import bench_safety as run_bench

    _print_figures("safety benchmark (medians)", run_bench(repeats=args.repeats, seed=args.seed), args.json)
    return 0


def _print_figures(title: str, figures: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(figures))
        return
    t = Table(title=title)
    t.add_column("figure")
    t.add_column("value", justify="right")
    for k, v in figures.items():
        t.add_row(k, f"{v:.3f}" if isinstance(v, float) else str(v))
    Console().print(t)


def bench_policy(args: argparse.Namespace) -> int:
    from policy import DiffusionPolicy
    from policy.bench import bench_propose, bench_train

    policy = DiffusionPolicy.load(args.checkpoint) if args.checkpoint else None
    figures = bench_propose(policy, task=args.task, n=args.n)
    if not args.skip_train:
        figures |= bench_train()
    _print_figures("policy benchmark (medians, side by side)", figures, args.json)
    return 0


def _summary(trials: list[list[dict[str, float]]], step: int) -> dict[str, dict[str, float]]:
    out = {}
    for name in ("iou", "coverage", "emd"):
        col = padded_metric(trials, name)[:, step]
        out[name] = {"mean": float(col.mean()), "std": float(col.std()), "min": float(col.min()),
                     "max": float(col.max())}
    return out


def bench_expert(args: argparse.Namespace) -> int:
    tasks = args.task or list(TASKS)
    console = Console(stderr=args.json)
    result: dict[str, dict] = {}
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console, transient=args.json) as prog:
        for name in tasks:
            task = get_task(name)
            bar = prog.add_task(f"expert {name}", total=args.seeds)
            trials, successes = [], []
            for seed in range(args.seeds):
                ro = run_expert(name, seed, task.max_steps)
                trials.append(ro.metrics)
                successes.append(ro.success_step)
                prog.advance(bar)
            png = save_metric_bands(args.out / f"expert_{name}.png", {"expert": trials},
                                    title=f"{name}: scripted expert, {args.seeds} seeds")
            done = [s for s in successes if s is not None]
            result[name] = {"seeds": args.seeds, "steps": task.max_steps, "initial": _summary(trials, 0),
                            "final": _summary(trials, -1), "success_rate": len(done) / args.seeds,
                            "median_success_step": statistics.median(done) if done else None,
                            "curve_png": str(png),
                            "mean_curve": {k: padded_metric(trials, k).mean(axis=0).round(4).tolist()
                                           for k in ("iou", "coverage", "emd")}}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "expert.json").write_text(json.dumps(result, indent=2))
    if args.json:
        print(json.dumps(result))
        return 0
    t = Table(title=f"scripted expert, {args.seeds} seeds per task (mean ± std)")
    for c in ("task", "metric", "initial", "final", "success rate"):
        t.add_column(c, justify="right")
    for name, r in result.items():
        for m in ("iou", "coverage", "emd"):
            a, b = r["initial"][m], r["final"][m]
            t.add_row(name, m, f"{a['mean']:.3f} ± {a['std']:.3f}", f"{b['mean']:.3f} ± {b['std']:.3f}",
                      f"{r['success_rate']:.0%}" if m == "iou" else "")
    console.print(t)
    console.print(f"curves: {args.out}/expert_<task>.png   data: {args.out}/expert.json")
    return 0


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
