"""``deformpam experiment``: the paper's experiment end to end on the simulated cell.

``deformpam bench pipeline`` is the same command under its first name: both parsers come from
``add_parser``, so they take the same options and run the same ``run``."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from console.choices import EXTRA_PIPELINE_METHODS, PIPELINE_METHODS, TASKS
from console.runtime.threads import add_threads_option

if TYPE_CHECKING:  # the pipeline (numpy, the store; the step loop in its stages) loads when it runs
    from console.experiments.pipeline import PipelineConfig

DESCRIPTION = """\
The paper's experiment on the simulated cell, recorded as sessions in OUT/sessions:
  1. stage 1: the scripted expert collects the paper's states (pile 400, rope 200, T-shirt 200;
     K = 9 auxiliary actions) and the SL policy is trained on them;
  2. stage 2: the SL policy proposes N = 8 candidates per state on-policy, the lookahead oracle
     annotates a0 and ranks them (pile 200, rope 100, T-shirt 146 states); DPO finetuning, the
     explicit reward head and SL+SL are trained on that;
  3. evaluation: 20 trials per method (sl, sl+sl, dpo+implicit-ras, sl+explicit-ras, deformpam,
     random) from seeds never used in training; for the T-shirt also final coverage against
     N in {1, 2, 4, 8, 16} for RAS and random choice.
Writes OUT/report.md (table, the paper's claims checked, figures), OUT/report.json and PNGs.
On a CPU the network is the 'small' preset and the trainers' CPU schedules (times measured per stage
are in docs/BENCHMARKS.md; --scale 0.5 about halves them); on a GPU the paper-sized network and schedules. A rerun with the same settings
continues after the last finished stage. --quick is a structural smoke run (a few minutes)."""


HELP = "the paper's experiment end to end: SL -> preferences -> DPO -> evaluation"


def register(sub: argparse._SubParsersAction) -> None:
    """``deformpam experiment``."""
    add_parser(sub, "experiment", HELP)


def add_parser(sub: argparse._SubParsersAction, name: str, help: str = HELP) -> argparse.ArgumentParser:
    """The experiment's parser under ``name``: ``experiment`` at the top level, ``pipeline`` under ``bench``."""
    p = sub.add_parser(name, help=help, description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--scale", type=float, default=1.0, help="multiply the paper's dataset sizes (default 1)")
    p.add_argument("--quick", action="store_true", help="tiny sizes and model: checks the whole path in minutes")
    p.add_argument("--stage1-states", type=int, default=None, metavar="N",
                   help="stage-1 expert states (default: the paper's, times --scale)")
    p.add_argument("--stage2-states", type=int, default=None, metavar="N",
                   help="stage-2 ranked states (default: the paper's, times --scale): e.g. to test whether "
                        "the implicit reward is limited by its ranked data")
    p.add_argument("--trials", type=int, default=None, help="evaluation trials per method (default 20)")
    p.add_argument("--sweep-trials", type=int, default=None, help="trials per N of the N sweep (default 10)")
    p.add_argument("--no-sweep", action="store_true", help="skip the final-coverage-against-N sweep")
    p.add_argument("--methods", default=",".join(PIPELINE_METHODS),
                   help="comma-separated methods to evaluate (default: the paper's; also "
                        f"{', '.join(EXTRA_PIPELINE_METHODS)}: the heatmap head and its DPO stage 2, policy/heatmap*.py)")
    p.add_argument("--model", choices=["small", "default", "tiny"], default=None,
                   help="network preset (default: small on CPU, the paper-sized default on CUDA)")
    p.add_argument("--sl-epochs", type=int, default=None, help="SL epochs (default: the trainer's for the device)")
    p.add_argument("--dpo-epochs", type=int, default=None, help="DPO epochs (default: the trainer's for the device)")
    p.add_argument("--reward-epochs", type=int, default=None, help="reward-head epochs (default 40)")
    p.add_argument("--low-noise-weight", type=float, default=None, metavar="W",
                   help="SL x0-MSE weighted by clamp(SNR, 1, W): more weight at low noise (default 1, plain)")
    p.add_argument("--stage1-execute", choices=["a0", "mixture"], default=None,
                   help="what the stage-1 expert executes: a0 (default, the paper's protocol) or a random one of "
                        "its vetted labels (the same labels recorded; more kinds of state visited)")
    p.add_argument("--sl-sl-from-scratch", action="store_true",
                   help="train SL+SL from fresh weights for the full SL epochs (the paper's protocol; the default "
                        "on CUDA) instead of a third of the epochs from the SL weights (the CPU default)")
    p.add_argument("--stage1-workers", type=int, default=None, metavar="W",
                   help="processes for the stage-1 expert's lookaheads (default 2 on two or more cores, 1 with "
                        "--quick); the labels are the same, only faster")
    p.add_argument("--seed", type=int, default=0, help="seed of collection, training and stage-2 trials")
    add_threads_option(p)
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, ...")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/pipeline/TASK[-quick])")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: write the report of the stages finished so far (e.g. while a run goes on)")
    p.add_argument("--json", action="store_true", help="print {task, methods, report} as JSON")
    p.set_defaults(func=run)
    return p


def config_from_args(args: argparse.Namespace) -> PipelineConfig:
    from console.experiments.pipeline import PipelineConfig

    over = {k: v for k, v in (("trials", args.trials), ("sweep_trials", args.sweep_trials), ("model", args.model),
                              ("sl_epochs", args.sl_epochs), ("dpo_epochs", args.dpo_epochs),
                              ("reward_epochs", args.reward_epochs),
                              ("low_noise_weight", args.low_noise_weight),
                              ("stage1_execute", args.stage1_execute), ("stage1_workers", args.stage1_workers),
                              ("stage1_states", args.stage1_states), ("stage2_states", args.stage2_states))
            if v is not None}
    over["methods"] = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    if args.no_sweep:
        over["sweep_ns"] = ()
    if args.sl_sl_from_scratch:
        over["sl_sl_warm_start"] = False
    return PipelineConfig.for_task(args.task, scale=args.scale, quick=args.quick, device=args.device,
                                   seed=args.seed, **over)


def run(args: argparse.Namespace) -> int:
    from console.experiments.pipeline import Pipeline
    from console.experiments.report import write_report

    cfg = config_from_args(args)
    out = args.out or Path("runs") / "pipeline" / (cfg.task + ("-quick" if args.quick else ""))
    console = Console(stderr=True)
    t0 = time.perf_counter()
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, transient=True) as prog:
        bars: dict[str, int] = {}

        def progress(label: str, done: int, total: int) -> None:
            if label not in bars:
                bars[label] = prog.add_task(label, total=total)
            prog.update(bars[label], completed=min(done, total), total=total)

        pipe = Pipeline(cfg, out, progress=progress, log=lambda s: console.print(f"[dim]{s}[/]"),
                        finished_only=args.report_only)
        try:
            result = pipe.run()
        finally:
            pipe.close()
    data = write_report(result, command=cfg.command(out))
    console.print(f"{cfg.task}: {len(result.methods)} methods evaluated in {(time.perf_counter() - t0) / 60:.1f} min; "
                  f"report {data['report']}")
    if args.json:
        print(json.dumps({k: data[k] for k in ("task", "methods", "report")} | {"claims": data["claims"]},
                         default=str))
    else:
        for cl in data["claims"]:
            verdict = {True: "[green]agrees[/]", False: "[red]disagrees[/]", None: "no claim",
                       "partly": "[yellow]partly agrees[/]"}[cl["agrees"]]
            console.print(f"({cl['claim']}) {cl['text']}: {verdict}. {cl['measured']}")
    return 0
