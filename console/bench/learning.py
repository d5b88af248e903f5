"""``deformpam bench ceiling`` and ``bench fit``: can the data teach the task, can the network learn it?

Two questions come before any end-to-end experiment. The ceiling asks whether a perfect
imitation of the stage-1 annotations would succeed (a0 alone against the mixture the SL
policy learns). The fit asks whether the network places its samples on the annotations of
the very states it was trained on, and what the sampler alone allows (the exact denoiser).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from console.choices import TASKS
from hardware.errors import UsageError

CEILING_DESCRIPTION = """\
The data ceiling of stage 1. From --seeds held-out initial states (counting up from --first-seed,
by default the pipeline's evaluation seeds), run the task at every step with
  a0        the expert's optimal action,
  mixture   a uniformly random member of {a0} ∪ auxiliary: what an SL policy that imitated its
            training data perfectly would do,
  auxiliary a random auxiliary action only (with --rules a0,mixture,auxiliary).
Trials stop at success, as evaluations do. 'final' is the task's success metric at the end (mean
and 95 % interval over seeds); the goal is mixture.final >= 0.9 x a0.final. The expert is the one
guided collection records: auxiliary actions vetted by one-step lookahead (--raw: the expert's own
ranked list, as before vetting)."""

FIT_DESCRIPTION = """\
Sample fidelity on the training states. Collects --states annotated states from the simulated cell
(fake camera, open3d segmentation, vetted expert), trains the chosen network preset on them for
--epochs (one optimiser step per epoch: every state in one batch), then draws --samples proposals per
state. within_2cm is the share of samples whose two points both lie within 2 cm of one annotated
action of that state; median_cm the median distance to the nearest one (the larger of the two point
distances); oracle_median_cm the same for the sampler driven by the exact denoiser of the
annotations (the precision the schedule allows a perfect network). With --eval-every the fidelity is
measured during training too and plotted next to the loss (OUT/fit.png). --head heatmap measures the
other stage-1 head (policy/heatmap.py) the same way; its oracle_median_cm is the error of the labels
with their first point moved to the nearest input cloud point (the only places a heatmap can choose)."""


def register(bsub: argparse._SubParsersAction, make) -> None:
    """Add the two benches to ``deformpam bench`` (``make`` is console.bench.command's sub-command builder)."""
    c = make(bsub, "ceiling", bench_ceiling, "how well a perfect imitation of the stage-1 annotations would do",
             CEILING_DESCRIPTION, raw=True)
    c.add_argument("--task", default="rope", choices=sorted(TASKS), help="task (default rope)")
    c.add_argument("--seeds", type=int, default=20, help="initial states (default 20)")
    c.add_argument("--first-seed", type=int, default=100000, help="first seed (default 100000, the evaluation seeds)")
    c.add_argument("--rules", default="a0,mixture", help="comma-separated rules among a0, mixture, auxiliary")
    c.add_argument("-k", type=int, default=9, help="auxiliary actions asked of the expert per state (default 9)")
    c.add_argument("--raw", action="store_true", help="the expert's raw ranked list instead of vetted alternatives")
    f = make(bsub, "fit", bench_fit_cmd, "sample fidelity of the network on its own training states",
             FIT_DESCRIPTION, raw=True)
    f.add_argument("--task", default="rope", choices=sorted(TASKS), help="task (default rope)")
    f.add_argument("--states", type=int, default=10, help="training states (default 10)")
    f.add_argument("--epochs", type=int, default=None, help="epochs = optimiser steps (default: the preset's fit budget)")
    f.add_argument("--model", default="small", choices=["default", "small", "tiny"], help="network preset (default small)")
    f.add_argument("--samples", type=int, default=32, help="proposals per state (default 32)")
    f.add_argument("--head", default="diffusion", choices=["diffusion", "heatmap"],
                   help="stage-1 head: diffusion (the paper's, default) or heatmap (per-point first point + "
                        "relative second point; 'train heatmap')")
    f.add_argument("--eval-every", type=int, default=0, help="also measure fidelity every N epochs (0 = only at the end)")
    f.add_argument("--threads", type=int, default=1, help="torch threads (default 1: robust on a shared machine)")
    f.add_argument("--seed", type=int, default=0, help="seed of the states, the training and the samples")
    f.add_argument("--out", type=Path, default=None, help="keep the checkpoint and fit.png here (default: a temporary folder)")


def bench_ceiling(args: argparse.Namespace) -> int:
    from console.experiments.report import mean_ci
    from hardware.sim.ceiling import RULES, run_rule
    from hardware.sim.registry import make_expert
    from hardware.tasks import get_task

    rules = tuple(r.strip() for r in args.rules.split(",") if r.strip())
    bad = [r for r in rules if r not in RULES]
    if bad or not rules:
        raise UsageError(f"--rules: unknown rule(s) {bad}; known: {', '.join(RULES)}")
    if args.seeds < 2:
        raise UsageError("--seeds must be at least 2 (an interval needs two trials)")
    task = get_task(args.task)
    expert = make_expert(task.name, vetted=not args.raw)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    console = Console(stderr=True)
    out: dict = {"task": task.name, "seeds": args.seeds, "first_seed": args.first_seed,
                 "metric": task.success_metric, "threshold": task.success_threshold,
                 "expert": "raw" if args.raw else "vetted"}
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, transient=args.json) as prog:
        for rule in rules:
            bar = prog.add_task(f"{task.name} {rule}", total=len(seeds))
            trials = []
            for s in seeds:
                trials.append(run_rule(task.name, s, rule, expert=expert, k=args.k))
                prog.advance(bar)
            finals = [t.final for t in trials]
            m, h = mean_ci(finals)
            out[rule] = {"final": m, "final_ci95": h, "success": sum(t.success for t in trials) / len(trials),
                         "steps": sum(t.steps for t in trials) / len(trials),
                         "labels_per_step": sum(t.labels for t in trials) / len(trials), "finals": finals}
    if "a0" in out and "mixture" in out and out["a0"]["final"]:
        out["mixture_over_a0"] = out["mixture"]["final"] / out["a0"]["final"]
    if args.json:
        print(json.dumps(out))
        return 0
    t = Table(title=f"data ceiling, {task.name}: {args.seeds} seeds from {args.first_seed} ({out['expert']} expert)")
    for c in ("rule", f"final {task.success_metric} (95 % CI)", "success", "steps", "labels/step"):
        t.add_column(c, justify="right")
    for rule in rules:
        r = out[rule]
        t.add_row(rule, f"{r['final']:.3f} ± {r['final_ci95']:.3f}", f"{r['success']:.0%}", f"{r['steps']:.1f}",
                  f"{r['labels_per_step']:.1f}")
    Console().print(t)
    if "mixture_over_a0" in out:
        Console().print(f"mixture / a0 = {out['mixture_over_a0']:.3f} (goal ≥ 0.9)")
    return 0


#: One optimiser step per epoch in ``bench fit``; this many fit in about 10 minutes of one CPU thread.
FIT_EPOCHS = {"default": 800, "small": 1500, "tiny": 400}
#: The heatmap head's steps are cheaper (no noise draws): this many take about as long on the small preset.
FIT_EPOCHS_HEATMAP = {"default": 1000, "small": 1500, "tiny": 400}


def bench_fit_cmd(args: argparse.Namespace) -> int:
    from policy.bench_fit import bench_fit

    if args.states < 1:
        raise UsageError("--states must be at least 1")
    epochs = args.epochs or (FIT_EPOCHS_HEATMAP if args.head == "heatmap" else FIT_EPOCHS)[args.model]
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    result = bench_fit(args.task, args.states, epochs=epochs, model=args.model, out_dir=args.out, seed=args.seed,
                       n_samples=args.samples, eval_every=args.eval_every, progress=not args.json, head=args.head)
    if args.out is not None and result["curve"]:
        result["plot"] = str(plot_fit(result, args.out / "fit.png"))
    if args.json:
        print(json.dumps(result))
        return 0
    t = Table(title=f"sample fidelity on {result['states']} training states, {result['task']} "
                    f"({result['head']} head, {result['model']} network, {result['epochs']} epochs, "
                    f"{result['train_s']:.0f} s)")
    for c in ("figure", "value"):
        t.add_column(c, justify="right")
    for k in ("within_2cm", "median_cm", "oracle_median_cm", "oracle_within_2cm", "labels_per_state",
              "final_train_loss", "ddim_steps", "timestep_spacing", "temperature"):
        if k not in result:
            continue
        v = result[k]
        t.add_row(k, f"{v:.3f}" if isinstance(v, float) else str(v))
    Console().print(t)
    return 0


def plot_fit(result: dict, path: Path) -> Path:
    """Sample fidelity during training: share within 2 cm and median distance per evaluated epoch."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ep = [c["epoch"] for c in result["curve"]]
    ax.plot(ep, [c["within_2cm"] for c in result["curve"]], "o-", label="within 2 cm (share)")
    ax.set_ylim(0, 1)
    ax.set_xlabel("epoch (= optimiser step)")
    ax.set_ylabel("share of samples within 2 cm")
    ax2 = ax.twinx()
    ax2.plot(ep, [c["median_cm"] for c in result["curve"]], "s--", color="tab:red", label="median distance (cm)")
    ax2.set_ylabel("median distance to nearest label (cm)")
    ax.set_title(f"{result['task']}: fit on {result['states']} states ({result['model']} network)")
    ax.grid(True, alpha=0.3)
    fig.legend(loc="upper center", ncols=2, fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    return path
