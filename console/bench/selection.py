"""``deformpam bench selection``: how well a scorer picks among the SL policy's candidates on unseen states.

The evaluation's success depends on two things: whether the N candidates contain a good action, and
whether the scorer finds it. This bench separates them. On states from the SL policy's own trajectories
(it executes its first candidate, as the ``sl`` method does), from seeds never used in training, the
simulated cell's one-step lookahead gives every candidate its true gain in the task's success metric.
Each scorer is judged by the gain of the candidate it ranks first, next to the first candidate (what SL
executes), the average candidate (a random pick) and the best one (an oracle selector), and by the rank
correlation of its rewards with the true gains.
"""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from console.choices import TASKS
from hardware.errors import UsageError

if TYPE_CHECKING:  # numpy is imported where it is used: `deformpam --help` loads this module
    import numpy as np

DESCRIPTION = """\
Selection quality on unseen states. From --seeds initial states (counting up from --first-seed, by
default 200000: seeds that neither training nor the pipeline's evaluation uses) the SL policy (--sl) runs --steps steps, executing its first
candidate each time (--follow expert: the expert's a0 instead, so the states are those stage 1 trains on); at every state it proposes -n candidates and the simulated cell's one-step
lookahead measures each candidate's gain in the task's success metric. Every scorer ranks the same
candidates: the implicit reward of each --dpo model against the SL model (M = --draws; repeat --draws
to compare several M on the same states), with --paper-draws also with 100 draws, and each --reward
explicit reward head by its own score. Reported per scorer, mean and 95 % interval over states:
  pick_gain   gain of the candidate the scorer ranks first,
  spearman    rank correlation of its rewards with the true gains,
  top1        share of states where it picks the best candidate,
  recovered   (pick_gain - mean) / (best - mean): the share of an oracle selector's advantage it gets.
Baselines: first (what SL executes), mean (a random pick), best (an oracle selector), and the expert's
a0 on the same states. States of one trial are correlated, so the intervals are optimistic.
With --trials K, also K whole trials (from --first-seed, the task's step limit) in which the
oracle executes the best of the SL candidates by lookahead: the selection ceiling, i.e. what a perfect
reward would make of these proposals (final success metric and success rate)."""

BASELINES = ("first", "mean", "best", "a0")
Scorer = Callable[["np.ndarray", object, int], "np.ndarray"]  # (cloud points, candidates, seed) -> rewards


@dataclass
class SelectionState:
    """One state: the true one-step gains of its candidates and each scorer's rewards for them."""

    seed: int
    step: int
    gains: np.ndarray  # (n,), NaN where the task refused a candidate
    a0_gain: float
    rewards: dict[str, np.ndarray] = field(default_factory=dict)


#: Whose actions move the cell from one scored state to the next: the SL policy's first candidate (its
#: own trajectory, what the ``sl`` method visits) or the expert's a0 (the states stage 1 trains on).
FOLLOW = ("sl", "expert")


def collect_states(task_name: str, sl, scorers: dict[str, Scorer], seeds: Sequence[int], steps: int, n: int,
                   progress: Callable[[], None] | None = None, follow: str = "sl") -> list[SelectionState]:
    """From each seed for ``steps`` steps, score the SL policy's candidates at every state; between states
    the cell executes ``follow``'s action (``FOLLOW``). Comparing the two says whether the proposals are
    worse on the policy's own states than on the expert's (a distribution shift) or on both."""
    import numpy as np

    from hardware.cell import load_cell
    from hardware.errors import SegmentationError
    from hardware.segmentation import Open3DSegmenter
    from hardware.sim.camera import FakeCamera
    from hardware.sim.registry import make_cell, make_expert
    from hardware.sim.vetted import lookahead_gain
    from hardware.tasks import get_task

    if follow not in FOLLOW:
        raise ValueError(f"follow must be one of {FOLLOW}, got {follow!r}")
    task = get_task(task_name)
    expert = make_expert(task.name)
    segmenter = Open3DSegmenter(task, load_cell())
    out: list[SelectionState] = []
    for s in seeds:
        cell = make_cell(task.name, s)
        camera = FakeCamera(cell, seed=s)
        camera.connect()
        rng = np.random.default_rng([s, 23])
        try:
            for k in range(steps):
                if cell.is_success():
                    break
                try:
                    cloud = segmenter.segment(camera.capture()).cloud.points
                except SegmentationError:
                    break
                seed = int(rng.integers(2**31))
                cands = sl.propose(cloud, n=n, seed=seed)
                actions = cands.actions()
                gains = np.full(len(actions), np.nan)
                for i, a in enumerate(actions):
                    with contextlib.suppress(ValueError):  # the task refuses it (e.g. a degenerate fling): NaN
                        gains[i] = lookahead_gain(cell, a)
                a0 = expert.annotate(cell, k=0, rng=rng).a0
                state = SelectionState(s, k, gains, lookahead_gain(cell, a0))
                for name, score in scorers.items():
                    state.rewards[name] = np.asarray(score(cloud, cands, seed), dtype=np.float64)
                out.append(state)
                if progress:
                    progress()
                cell.step(a0 if follow == "expert" else actions[0], with_emd=False)
        finally:
            camera.disconnect()
    return out


def summarise(states: list[SelectionState]) -> dict:
    """Per scorer and baseline: pick gain, Spearman, top-1 and recovered share, mean ± 95 % interval."""
    import numpy as np

    # deferred: the report loads matplotlib and torch
    from console.experiments.report import _spearman, mean_ci

    if not states:
        raise UsageError("no state could be scored (every trial failed to segment at its first step)")
    names = list(states[0].rewards)
    clash = sorted(set(names) & set(BASELINES))
    if clash:
        raise UsageError(f"scorer name(s) {clash} are baseline names; choose others")
    rows: dict[str, dict[str, list[float]]] = {k: {"pick_gain": []} for k in BASELINES}
    for name in names:
        rows[name] = {"pick_gain": [], "spearman": [], "top1": [], "recovered": []}
    for st in states:
        ok = np.isfinite(st.gains)
        if not ok.any():
            continue
        g = st.gains[ok]
        best, mean = float(g.max()), float(g.mean())
        rows["first"]["pick_gain"].append(float(st.gains[0]) if ok[0] else float("nan"))
        rows["mean"]["pick_gain"].append(mean)
        rows["best"]["pick_gain"].append(best)
        rows["a0"]["pick_gain"].append(st.a0_gain)
        for name in names:
            r = st.rewards[name][ok]
            pick = float(g[int(np.argmax(r))])
            rows[name]["pick_gain"].append(pick)
            rows[name]["spearman"].append(_spearman(list(r), list(g)))
            rows[name]["top1"].append(float(pick >= best))
            if best - mean > 1e-9:
                rows[name]["recovered"].append((pick - mean) / (best - mean))
    out: dict = {}
    for name, figs in rows.items():
        out[name] = {}
        for k, v in figs.items():
            m, h = mean_ci(v)
            out[name][k] = {"mean": m, "ci95": h, "n": len([x for x in v if np.isfinite(x)])}
    return out


def oracle_selector(setup, observed, proposal, rng):
    """A stand-in operator that executes the candidate with the best one-step lookahead gain (the others
    as fallbacks in gain order): reward-guided selection with a perfect reward."""
    import numpy as np

    from console.runtime.loop import Choice
    from hardware.sim.vetted import lookahead_gain
    from sessions import Decision

    gains = np.full(len(proposal.candidates), -np.inf)
    for i, a in enumerate(proposal.candidates):
        with contextlib.suppress(ValueError):
            gains[i] = lookahead_gain(setup.sim, a)
    order = [int(i) for i in np.argsort(-gains, kind="stable")]
    return Choice(Decision.approved(order[0]), proposal.candidates[order[0]], fallbacks=tuple(order[1:]))


def selection_ceiling(task_name: str, sl_dir: Path, trials: int, n: int, first_seed: int,
                      on_step: Callable | None = None, steps: int | None = None) -> dict:
    """``trials`` evaluation trials of the SL proposals under ``oracle_selector``, recorded in a throw-away
    store: final success metric (mean, 95 % interval, per trial) and success rate. ``steps``: a shorter
    step limit than the task's (None)."""
    import tempfile

    from console.experiments.report import mean_ci
    from console.runtime.headless import run_headless
    from hardware.tasks import get_task
    from policy.methods import build_method
    from sessions import open_store

    task = get_task(task_name)
    method = build_method("sl", {"sl": Path(sl_dir)}, device="cpu")
    with tempfile.TemporaryDirectory(prefix="deformpam-ceiling-") as tmp:
        store = open_store(Path(tmp) / "sessions", create=True)
        try:
            rep = run_headless(task.name, "autonomous", store, trials=trials, steps=steps, seed=first_seed, method=method,
                               n_candidates=n, choose=oracle_selector, on_step=on_step)
            initial = [t.initial_metrics for t in store.trials(rep.session)]
        finally:
            store.close()
    finals = []
    for first, trial in zip(initial, rep.trials, strict=True):
        done = [s.metrics for s in trial if s.metrics is not None]
        m = done[-1] if done else first
        finals.append(float(getattr(m, task.success_metric)) if m is not None else float("nan"))
    mean, half = mean_ci(finals)
    return {"trials": trials, "final": mean, "final_ci95": half, "finals": finals,
            "success": sum(o == "success" for o in rep.outcomes) / max(1, len(rep.outcomes)),
            "outcomes": rep.outcomes}


def register(bsub: argparse._SubParsersAction, make) -> None:
    p = make(bsub, "selection", bench_selection_cmd, "how well scorers pick among SL candidates on unseen states",
             DESCRIPTION, raw=True)
    p.add_argument("--task", default="rope", choices=sorted(TASKS), help="task (default rope)")
    p.add_argument("--sl", type=Path, required=True, metavar="CKPT", help="the SL checkpoint that proposes")
    p.add_argument("--dpo", type=Path, action="append", default=[], metavar="CKPT",
                   help="a DPO checkpoint of that SL model, scored by its implicit reward (repeatable)")
    p.add_argument("--reward", type=Path, action="append", default=[], metavar="CKPT",
                   help="an explicit reward head of that SL model (`deformpam train reward`), scored as the "
                        "sl+explicit-ras baseline does (repeatable)")
    p.add_argument("--seeds", type=int, default=10, help="initial states (default 10)")
    p.add_argument("--first-seed", type=int, default=200000,
                   help="first seed (default 200000: neither training nor the pipeline's evaluation seeds 100000+ "
                        "use them, so choosing a model by this bench does not peek at its evaluation)")
    p.add_argument("--steps", type=int, default=4, help="states per trial along the trajectory (default 4)")
    p.add_argument("--follow", choices=FOLLOW, default="sl",
                   help="whose action moves the cell between scored states: the SL policy's first candidate "
                        "(default: its own trajectory) or the expert's a0 (the states stage 1 trains on)")
    p.add_argument("-n", "--candidates", type=int, default=8, help="candidates per state (default 8)")
    p.add_argument("--draws", type=int, action="append", default=None,
                   help="implicit-reward draws M (default: the product's; repeatable: one scorer per M)")
    p.add_argument("--paper-draws", action="store_true", help="also score each DPO model with the paper's 100 draws")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1: robust on a shared machine)")
    p.add_argument("--trials", type=int, default=0,
                   help="also run this many whole trials with the oracle selector: the selection ceiling (default 0)")
    p.add_argument("--out", type=Path, default=None, help="also write the per-state data as JSON here")


def bench_selection_cmd(args: argparse.Namespace) -> int:
    import numpy as np

    from policy.bench_score import PAPER_DRAWS
    from policy.checkpoint import load_policy
    from policy.explicit import ExplicitScorer
    from policy.rewards import DEFAULT_DRAWS, ImplicitScorer

    if args.seeds < 2:
        raise UsageError("--seeds must be at least 2 (an interval needs two states)")
    if args.steps < 1 or args.candidates < 2:
        raise UsageError("--steps must be at least 1 and --candidates at least 2")
    sl = load_policy(args.sl, device="cpu")
    scorers: dict[str, Scorer] = {}
    draws = list(dict.fromkeys(args.draws or [DEFAULT_DRAWS]))
    if min(draws) < 1:
        raise UsageError("--draws must be at least 1")
    for path in args.dpo:
        dpo = load_policy(path, device="cpu")
        label = path.name if path.name not in ("dpo",) else f"{path.parent.name}/{path.name}"
        for m in dict.fromkeys([*draws, PAPER_DRAWS] if args.paper_draws else draws):
            sc = ImplicitScorer(dpo, sl, draws=m)
            scorers[f"{label} M={m}"] = lambda cloud, cands, seed, sc=sc: sc.score(cloud, cands, seed=seed)
    for path in args.reward:
        ex = ExplicitScorer.from_checkpoint(path, device="cpu")
        if ex.model.sl_model_id not in (None, sl.model_id):
            raise UsageError(f"the reward head {path} was trained on SL model {ex.model.sl_model_id}, "
                             f"not on --sl {args.sl} ({sl.model_id})")
        scorers[f"{path.name} (explicit)"] = lambda cloud, cands, seed, ex=ex: ex.score(cloud, cands, seed=seed)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=Console(stderr=True), transient=args.json) as prog:
        bar = prog.add_task(f"{args.task}: scoring states", total=len(seeds) * args.steps)
        states = collect_states(args.task, sl, scorers, seeds, args.steps, args.candidates,
                                progress=lambda: prog.advance(bar), follow=args.follow)
        ceiling = None
        if args.trials:
            from hardware.tasks import get_task

            total = args.trials * get_task(args.task).max_steps
            bar2 = prog.add_task(f"{args.task}: oracle-selected trials (steps, at most)", total=total)
            ceiling = selection_ceiling(args.task, args.sl, args.trials, args.candidates, args.first_seed,
                                        on_step=lambda t, r: prog.advance(bar2))
            prog.update(bar2, completed=total)
    result = {"task": args.task, "sl": str(args.sl), "seeds": args.seeds, "first_seed": args.first_seed,
              "steps": args.steps, "follow": args.follow, "candidates": args.candidates, "states": len(states),
              "scorers": summarise(states)}
    if ceiling is not None:
        result["selection_ceiling"] = ceiling
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({**result, "per_state": [
            {"seed": s.seed, "step": s.step, "gains": [None if not np.isfinite(g) else g for g in s.gains],
             "a0_gain": s.a0_gain, "rewards": {k: v.tolist() for k, v in s.rewards.items()}} for s in states]}))
    if args.json:
        print(json.dumps(result))
        return 0
    t = Table(title=f"selection on {len(states)} unseen {args.task} states ({args.candidates} SL candidates each)")
    for c in ("scorer", "pick gain (95 % CI)", "spearman", "top-1", "recovered"):
        t.add_column(c, justify="right")

    def cell(row: dict, key: str, fmt: str) -> str:
        if key not in row:
            return ""
        return f"{row[key]['mean']:{fmt}} ± {row[key]['ci95']:{fmt}}"

    for name, row in result["scorers"].items():
        t.add_row(name, cell(row, "pick_gain", ".4f"), cell(row, "spearman", ".2f"), cell(row, "top1", ".2f"),
                  cell(row, "recovered", ".2f"))
    Console().print(t)
    if ceiling is not None:
        Console().print(f"selection ceiling ({args.trials} trials, the oracle picks among {args.candidates} SL "
                        f"candidates): final {ceiling['final']:.3f} ± {ceiling['final_ci95']:.3f}, "
                        f"success {ceiling['success']:.0%}")
    return 0
