"""Stage-1 study on the simulated cell: expert data of the paper's size → SL training → 20 trials.

    .venv/bin/python benchmarks/sl_rollouts.py --task rope [--states 200] [--trials 20] [--out runs/sl_study]

Everything goes through the product's own path: `run --mode guided --headless` collects into a
session store, `train sl` trains, `run --mode autonomous` with the SL policy alone (its first
candidate, no reward) evaluates from seeds never used in collection. Writes OUT/TASK/report.json
and OUT/TASK/sl_curves.png (mean ± std per step, expert for comparison).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from console.headless import run_headless
from hardware.sim.rollout import run_expert
from hardware.tasks import get_task
from hardware.topdown import save_metric_bands
from sessions import Selection, build_sl_dataset, open_store

PAPER_STATES = {"granular": 400, "rope": 200, "tshirt": 200}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", required=True, choices=sorted(PAPER_STATES))
    ap.add_argument("--states", type=int, default=None, help="stage-1 states (default: the paper's)")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--out", type=Path, default=Path("runs/sl_study"))
    args = ap.parse_args()
    from policy import DiffusionPolicy
    from policy.train_sl import TrainConfig, train

    task = get_task(args.task)
    out = args.out / task.name
    store = open_store(out / "sessions")
    n_states = args.states or PAPER_STATES[task.name]
    t0 = time.perf_counter()
    collect = run_headless(task.name, "guided", store, states=n_states, seed=0)
    t1 = time.perf_counter()
    data = build_sl_dataset(store, Selection(task=task.name, sessions=(collect.session,)))
    kw = {"epochs": args.epochs} if args.epochs else {}
    summary = train(data, task, out / "sl", TrainConfig(**kw))
    t2 = time.perf_counter()
    policy = DiffusionPolicy.load(out / "sl", task=task)
    seeds0 = 1000
    evals = run_headless(task.name, "autonomous", store, trials=args.trials, seed=seeds0, proposer=policy,
                         policy_ids={"sl": policy.model_id})
    t3 = time.perf_counter()
    sl_trials = [[dict(evals_trial_initial)] + [s.metrics.to_dict() for s in trial if s.metrics is not None]
                 for evals_trial_initial, trial in zip(
                     [t.initial_metrics.to_dict() for t in store.trials(evals.session)], evals.trials, strict=True)]
    expert_trials = [run_expert(task.name, seeds0 + i, task.max_steps).metrics for i in range(args.trials)]
    png = save_metric_bands(out / "sl_curves.png", {"SL": sl_trials, "expert": expert_trials},
                            title=f"{task.name}: SL policy alone ({n_states} expert states), {args.trials} trials")
    final = {k: [t[-1][k] for t in sl_trials] for k in ("iou", "coverage", "emd")}
    report = {
        "task": task.name, "states": n_states, "trials": args.trials, "outcomes": evals.outcomes,
        "collect_s": t1 - t0, "train_s": t2 - t1, "eval_s": t3 - t2, "train_summary": summary,
        "final_mean": {k: sum(v) / len(v) for k, v in final.items()},
        "final_expert_mean": {k: sum(t[-1][k] for t in expert_trials) / len(expert_trials)
                              for k in ("iou", "coverage", "emd")},
        "curves_png": str(png),
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, default=str))
    print(json.dumps({k: v for k, v in report.items() if k != "train_summary"}, indent=2, default=str))


if __name__ == "__main__":
    main()
