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

from console.bench import learning, selection
from console.choices import TASKS
from console.experiments import command as experiment
from console.runtime.threads import add_threads_option
from hardware.errors import UsageError


def _bench(bsub: argparse._SubParsersAction, name: str, func, help: str, description: str,
           raw: bool = False) -> argparse.ArgumentParser:
    """One ``bench`` sub-command: its help, the ``--json`` flag every bench has, and its handler."""
    kw = {"formatter_class": argparse.RawDescriptionHelpFormatter} if raw else {}
    p = bsub.add_parser(name, help=help, description=description, **kw)
    p.add_argument("--json", action="store_true", help="print JSON only")
    p.set_defaults(func=func)
    return p


def _tasks_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", action="append", choices=sorted(TASKS), help="only these tasks (repeatable)")


PERF_DESCRIPTION = """\
The performance summary: one run gathering the figures the other benches measure, each a median with
its unit, from the bench that owns it: sim step (hardware.sim.rollout), propose and score
(policy.bench_score), safety check and segmentation (hardware.bench), session record
(benchmarks/sessions_record.py), viewer update (benchmarks/viewer_update.py). Then the decision latency
of whole steps on the simulated cell, from capture to a checked plan (capture, segmentation, propose +
score with the deformpam method, safety check until a candidate passes), median over --steps steps.
Without --policy/--dpo the models are untrained (latency only; the output says so). With --method
heatmap or heatmap-pam (and --heatmap / --heatmap-dpo checkpoints) the cell's steps decide with the
heatmap head's method instead, and its propose + score is timed beside the diffusion figures: the
output's method_paper_ratio is the paper's settings against that method."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="measure speed figures (see docs/BENCHMARKS.md)",
                       description="Benchmarks. Medians over repeated runs, measured side by side in one process.")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH")
    s = _bench(bsub, "sim", bench_sim, "median seconds of physics per primitive, per task, at default sizes",
               "Times the physics of expert primitives from seeded states (default sizes).")
    s.add_argument("--steps", type=int, default=10, help="primitives timed per seed (default 10)")
    s.add_argument("--seeds", type=int, default=2, help="initial states per task (default 2)")
    _tasks_option(s)
    e = _bench(bsub, "expert", bench_expert, "the scripted experts' metric curves from many seeded initial states",
               "Runs each task's scripted expert from --seeds initial states for the task's max steps; writes "
               "OUT/expert_<task>.png (mean ± std per step) and OUT/expert.json, and prints the first and last "
               "step's levels.")
    e.add_argument("--seeds", type=int, default=20, help="initial states per task (default 20)")
    _tasks_option(e)
    e.add_argument("--out", type=Path, default=Path("runs/bench"), help="output folder (default runs/bench)")
    pol = _bench(bsub, "policy", bench_policy, "propose, score and decision latency, and training throughput",
                 "Median latency of propose(cloud, N) on a 3000-point cloud in one pass and as N single-candidate "
                 "passes; of scoring the N candidates with the implicit reward (M draws in one batched pass: "
                 "score_ms; one forward per candidate, draw and model: score_unbatched_ms); of the whole "
                 "decision, propose + score (decision_ms); the same with the paper code's settings (100 DDIM "
                 "steps, 100 draws); and training states/s with all auxiliary actions in one pass against a "
                 "loop over them.")
    pol.add_argument("--checkpoint", type=Path, default=None, help="an SL policy checkpoint (default: untrained model)")
    pol.add_argument("--dpo", type=Path, default=None, metavar="CKPT",
                     help="its DPO checkpoint for the scoring figures (default: a perturbed copy; latency only)")
    pol.add_argument("--task", default="tshirt", choices=sorted(TASKS), help="task of the untrained default model")
    pol.add_argument("--size", default="default", choices=["default", "tiny"],
                     help="untrained models' size: the task's real network, or a tiny smoke-test one")
    pol.add_argument("--n", type=int, default=8, help="candidates per proposal (default 8)")
    pol.add_argument("--repeats", type=int, default=15, help="timed repeats per figure (default 15)")
    pol.add_argument("--unbatched-repeats", type=int, default=3, help="repeats of the slow unbatched scoring (default 3)")
    pol.add_argument("--no-paper", action="store_true", help="skip the paper-settings figures")
    pol.add_argument("--skip-score", action="store_true", help="skip the scoring and decision figures")
    pol.add_argument("--skip-train", action="store_true", help="skip the training-throughput figures")
    add_threads_option(pol)
    saf = _bench(bsub, "safety", bench_safety, "safety check, planned check and segmentation latency",
                 "Median ms to check one action whose straight move is safe (check_ms), one that needs OMPL "
                 "planning (check_planned_ms), and to segment one FakeCamera frame (segment_ms).")
    saf.add_argument("--repeats", type=int, default=10, help="samples per figure (default 10)")
    saf.add_argument("--seed", type=int, default=0, help="seed of the sampled actions and frames")
    cli = _bench(bsub, "cli", bench_cli, "how fast 'deformpam --help' and every 'COMMAND --help' answer",
                 "Median wall seconds of --help for the top level and each command, each in a fresh interpreter "
                 "(interleaved; 'python -c pass' as the floor), with the load average before and after. "
                 "Target: <= 0.5 s on a quiet machine.")
    cli.add_argument("--repeats", type=int, default=20, help="runs of each command (default 20)")
    perf = _bench(bsub, "perf", bench_perf, "the performance summary: every bench's figure and the decision latency",
                  PERF_DESCRIPTION, raw=True)
    perf.add_argument("--task", default="rope", choices=sorted(TASKS), help="task of the cell, data and models (default rope)")
    perf.add_argument("--steps", type=int, default=20, help="decisions timed on the simulated cell (default 20)")
    perf.add_argument("--repeats", type=int, default=10, help="samples of each component figure (default 10)")
    perf.add_argument("--policy", type=Path, default=None, metavar="CKPT", help="SL checkpoint (default: untrained)")
    perf.add_argument("--dpo", type=Path, default=None, metavar="CKPT",
                      help="DPO checkpoint of that SL model (default: a perturbed copy of it; latency only)")
    perf.add_argument("--size", default="default", choices=["default", "tiny"],
                      help="untrained models' size: the task's real network (default) or a tiny smoke-test one")
    perf.add_argument("-n", "--candidates", type=int, default=8, help="candidates per decision (default 8)")
    add_threads_option(perf, "decide")
    perf.add_argument("--seed", type=int, default=0, help="seed of the cell, models and draws")
    perf.add_argument("--method", default="deformpam", choices=["deformpam", "heatmap", "heatmap-pam"],
                      help="the method whose decisions the cell's steps time (default deformpam, the paper's; "
                           "heatmap / heatmap-pam need --heatmap, heatmap-pam also --heatmap-dpo)")
    perf.add_argument("--heatmap", type=Path, default=None, metavar="CKPT",
                      help="heatmap head checkpoint (e.g. policy/checkpoints/tshirt/heatmap)")
    perf.add_argument("--heatmap-dpo", type=Path, default=None, metavar="CKPT",
                      help="the head's DPO finetune (e.g. policy/checkpoints/tshirt/heatmap-dpo)")
    perf.add_argument("--no-paper", action="store_true",
                      help="skip propose + score at the paper's settings (100 DDIM steps, 100 draws) and its ratio")
    busy = _bench(bsub, "busy", bench_busy_cmd, "decision latency with cores kept busy by another process",
                  "Whole decisions on the simulated cell (capture to checked plan) with the viewer serving a "
                  "connected client, under torch's own thread count and OpenMP wait policy and under the "
                  "product's (console.runtime.threads: one intra-op thread for the decision loop, the reward's two "
                  "models side by side, idle threads asleep), each quiet "
                  "and with --busy-cores spinning processes beside it. Each run is a fresh interpreter; the rounds "
                  "interleave the conditions. Read busy_over_quiet: about x2 is a fair share of 2 cores, far more "
                  "is a collapse.")
    busy.add_argument("--task", default="rope", choices=sorted(TASKS), help="task of the cell and models (default rope)")
    busy.add_argument("--policy", type=Path, default=None, metavar="CKPT", help="SL checkpoint (default: untrained)")
    busy.add_argument("--dpo", type=Path, default=None, metavar="CKPT", help="DPO checkpoint of that SL model")
    busy.add_argument("--steps", type=int, default=10, help="decisions timed per run (default 10)")
    busy.add_argument("--rounds", type=int, default=2, help="runs of each condition, interleaved (default 2)")
    busy.add_argument("--busy-cores", type=int, default=1, help="spinning processes in the busy runs (default 1)")
    busy.add_argument("--no-viewer", action="store_true", help="no viewer server and client beside the decisions")
    busy.add_argument("--size", default="default", choices=["default", "tiny"],
                      help="untrained models' size (default: the task's real network)")
    experiment.add_parser(bsub, "pipeline", experiment.HELP + " (the same as 'deformpam experiment')")
    learning.register(bsub, _bench)
    selection.register(bsub, _bench)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def bench_safety(args: argparse.Namespace) -> int:
    from hardware.bench import bench_safety as run_bench

    _print_figures("safety benchmark (medians)", run_bench(repeats=args.repeats, seed=args.seed), args.json)
    return 0


def bench_cli(args: argparse.Namespace) -> int:
    from console.bench.cli_help import bench_help

    result = bench_help(repeats=args.repeats)
    if args.json:
        print(json.dumps(result))
        return 0
    t = Table(title=f"--help wall time, {args.repeats} fresh interpreters each (load {result['load_before'][0]:.2f} "
                    f"before, {result['load_after'][0]:.2f} after; target <= {result['target_s']} s quiet)")
    for c in ("command", "median s", "p90 s", "max s"):
        t.add_column(c, justify="left" if c == "command" else "right")
    for label, f in result["commands"].items():
        t.add_row(label, f"{f['median_s']:.3f}", f"{f['p90_s']:.3f}", f"{f['max_s']:.3f}")
    Console().print(t)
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


#: Keys of ``bench_score`` that ``bench policy`` adds (its propose figures come from ``bench_propose``).
SCORE_KEYS = ("score_ms", "score_unbatched_ms", "score_speedup", "decision_ms", "decision_shared_encoder_ms", "draws",
              "paper_propose_ms", "paper_score_ms", "paper_decision_ms", "paper_ddim_steps", "paper_draws")


def bench_policy(args: argparse.Namespace) -> int:
    from policy import DiffusionPolicy
    from policy.bench import bench_propose, bench_train
    from policy.config import ModelConfig

    model = ModelConfig.tiny() if args.size == "tiny" else None
    policy = DiffusionPolicy.load(args.checkpoint) if args.checkpoint else None
    if args.dpo and policy is None:
        raise UsageError("--dpo needs --checkpoint: the SL model it was finetuned from")
    figures = bench_propose(policy, task=args.task, n=args.n, repeats=args.repeats, model=model)
    if not args.skip_score:
        from policy.bench_score import bench_score

        dpo = DiffusionPolicy.load(args.dpo, task=policy.task) if args.dpo else None
        sc = bench_score(policy, dpo, task=args.task, n=args.n, repeats=args.repeats,
                         unbatched_repeats=args.unbatched_repeats, paper=not args.no_paper, model=model)
        figures |= {k: sc[k] for k in SCORE_KEYS if k in sc}
        figures["score_models"] = ("checkpoints" if args.dpo else
                                   "untrained" if policy is None else "SL checkpoint + perturbed copy")
    if not args.skip_train:
        figures |= bench_train(model=model)
    _print_figures("policy benchmark (medians, side by side)", figures, args.json)
    return 0


def bench_busy_cmd(args: argparse.Namespace) -> int:
    from console.bench.busy import BusyConfig, bench_busy
    from console.bench.perf import PerfConfig

    cfg = BusyConfig(PerfConfig(task=args.task, steps=args.steps, policy=args.policy, dpo=args.dpo, size=args.size,
                                paper=False), busy=args.busy_cores, rounds=args.rounds, viewer=not args.no_viewer)
    console = Console(stderr=True)
    result = bench_busy(cfg, status=lambda msg: console.print(f"[dim]{msg}…[/]"))
    if args.json:
        print(json.dumps(result))
        return 0
    t = Table(title=f"decision latency, {args.busy_cores} busy core(s) against quiet (load {result['load_average']['start']}"
                    f" at the start; medians of {args.rounds} runs x {args.steps} steps)")
    for c in ("condition", "median ms", "threads", "OpenMP wait policy"):
        t.add_column(c, justify="left" if c in ("condition", "OpenMP wait policy") else "right")
    for key, c in result["conditions"].items():
        t.add_row(key, f"{c['decision_latency_ms']:.0f}", ",".join(map(str, c["threads"])), c["omp_wait_policy"])
    console = Console()
    console.print(t)
    for name, r in result["busy_over_quiet"].items():
        console.print(f"{name}: busy / quiet = x{r:.2f}")
    return 0


def bench_perf(args: argparse.Namespace) -> int:
    from console.bench.perf import PerfConfig, gather

    cfg = PerfConfig(task=args.task, steps=args.steps, repeats=args.repeats, n=args.candidates, size=args.size,
                     policy=args.policy, dpo=args.dpo, seed=args.seed, paper=not args.no_paper,
                     method=args.method, heatmap=args.heatmap, heatmap_dpo=args.heatmap_dpo)
    console = Console(stderr=True)
    if args.json:
        result = gather(cfg, status=lambda msg: console.print(f"[dim]measuring {msg}…[/]"))
        print(json.dumps(result))
        return 0
    with console.status("measuring…") as st:
        result = gather(cfg, status=lambda msg: st.update(f"measuring {msg}…"))
    t = Table(title=f"performance summary, {result['task']} ({result['machine']}, {result['cpus']} CPUs, "
                    f"{result['threads']} torch threads, load {result['load_average']['start']}–"
                    f"{result['load_average']['end']})",
              caption=f"models: {result['models']['note']}")
    for c in ("figure", "median", "unit", "n", "what"):
        t.add_column(c, justify="right" if c in ("median", "n") else "left")
    for name, f in result["figures"].items():
        t.add_row(name, f"{f['median']:.2f}", f["unit"], str(f["n"]), f["what"])
    for name, f in result["decision_phases"].items():
        t.add_row(f"  decision: {name}", f"{f['median']:.2f}", f["unit"], str(f["n"]), f["what"])
    for name in ("default_settings", "paper_settings", "method_settings"):
        if name in result:
            f = result[name]
            how = f"{f['ddim_steps']} DDIM steps, {f['draws']} draws" if "ddim_steps" in f else f["method"]
            t.add_row(name, f"{f['median']:.2f}", f["unit"], str(f["n"]), f"{f['what']} ({how})")
    Console().print(t)
    if "paper_settings_ratio" in result:
        Console().print(f"the paper's settings take {result['paper_settings_ratio']:.1f}x the defaults' propose + score")
    if "method_paper_ratio" in result:
        Console().print(f"the paper's settings take {result['method_paper_ratio']:.1f}x {result['method']}'s "
                        "propose + score")
    c = result["decision_counts"]
    Console().print(f"decisions: {c['steps']} timed, {c['plans']} with a checked plan, {c['no_plan']} without "
                    f"(no candidate passed), {c['resets']} cell resets; {result['wall_s']} s in all")
    for name, why in result["left_out"].items():
        Console().print(f"[yellow]left out[/] {name}: {why}")
    return 0


def _summary(trials: list[list[dict[str, float]]], step: int) -> dict[str, dict[str, float]]:
    from hardware.topdown import padded_metric

    out = {}
    for name in ("iou", "coverage", "emd"):
        col = padded_metric(trials, name)[:, step]
        out[name] = {"mean": float(col.mean()), "std": float(col.std()), "min": float(col.min()),
                     "max": float(col.max())}
    return out


def bench_expert(args: argparse.Namespace) -> int:
    from hardware.sim.rollout import run_expert
    from hardware.tasks import get_task
    from hardware.topdown import padded_metric, save_metric_bands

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
    from hardware.sim.rollout import time_primitives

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
