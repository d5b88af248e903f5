"""The safety checker of this tree against the one at a git revision, on the same actions, interleaved (issue 16).

    .venv/bin/python benchmarks/safety_ab.py --base HEAD~1                 # one JSON object
    .venv/bin/python benchmarks/safety_ab.py --base 3fceab4 --actions 12 --repeats 3 --task tshirt

Actions: seeded random primitives of each task (the points uniform in its workspace), refused ones
included, so a change that alters what is refused shows. ``hardware/safety/checker.py`` at ``--base`` is
loaded beside the tree's module (it imports today's world, constraints and planner); each checker has its
own PyBullet world, and every action is checked by both in turn per repeat (one untimed round first).
Per task: the median ms of a check for both and their ratio, the exact distance queries per check, and
how many verdicts differ (accepted or refused, the refusing check, the planned waypoints and joint rows:
0 where a change is meant to keep the result).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from at_revision import module_at, short_commit  # noqa: E402  (beside this script)

from hardware.bench import random_action  # noqa: E402
from hardware.cell import load_cell  # noqa: E402
from hardware.primitives import Action  # noqa: E402
from hardware.safety.checker import SafetyChecker  # noqa: E402
from hardware.tasks import TASKS  # noqa: E402


def load_at(rev: str):
    """``hardware.safety.checker`` as it was at ``rev`` (a module of its own; it imports today's helpers)."""
    return module_at(rev, "hardware/safety/checker.py", "checker_base")


def actions(task, n: int, seed: int) -> list[Action]:
    rng = np.random.default_rng(seed)
    return [random_action(task, rng) for _ in range(n)]


def summary(v) -> tuple:
    """What a verdict decides: accepted, the refusing check, and the plan's joint rows."""
    fail = v.reasons[0].check if v.reasons else None
    rows = b"" if v.plan is None else np.round(v.plan.positions, 9).tobytes()
    return bool(v.ok), fail, rows


def run_task(name: str, base_mod, n: int, repeats: int, seed: int) -> dict:
    task = TASKS[name]
    cell = load_cell()
    checkers = {"base": base_mod.SafetyChecker(cell, task=task), "tree": SafetyChecker(cell, task=task)}
    acts = actions(task, n, seed)
    ms = {k: [] for k in checkers}
    ok_ms = {k: [] for k in checkers}  # the accepted actions alone: the check a decision waits for
    exact = {k: [] for k in checkers}
    differ = 0
    accepted = 0
    for r in range(repeats + 1):
        for i, a in enumerate(acts):
            got = {}
            order = list(checkers) if (r + i) % 2 == 0 else list(checkers)[::-1]
            for k in order:  # alternate who goes first: neither gets the warmer caches every time
                ch = checkers[k]
                before = ch.world.n_exact
                t = time.perf_counter()
                v = ch.check(a)
                dt = (time.perf_counter() - t) * 1e3
                got[k] = summary(v)
                if r:
                    ms[k].append(dt)
                    if v.ok:
                        ok_ms[k].append(dt)
                    exact[k].append(ch.world.n_exact - before)
            if r == 1:
                differ += got["base"] != got["tree"]
                accepted += got["tree"][0]
    med = {k: statistics.median(v) for k, v in ms.items()}
    ok = {k: statistics.median(v) if v else float("nan") for k, v in ok_ms.items()}
    return {"actions": n, "accepted": accepted, "repeats": repeats,
            "base_ms": round(med["base"], 2), "tree_ms": round(med["tree"], 2),
            "ratio": round(med["base"] / med["tree"], 3),
            "accepted_base_ms": round(ok["base"], 2), "accepted_tree_ms": round(ok["tree"], 2),
            "accepted_ratio": round(ok["base"] / ok["tree"], 3),
            "base_exact_queries": statistics.median(exact["base"]),
            "tree_exact_queries": statistics.median(exact["tree"]),
            "verdicts_differ": differ}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", required=True, help="git revision whose hardware/safety/checker.py is the baseline")
    p.add_argument("--task", action="append", choices=sorted(TASKS), help="task(s) to measure (default: all)")
    p.add_argument("--actions", type=int, default=12, help="seeded random actions per task")
    p.add_argument("--repeats", type=int, default=3, help="timed rounds over the actions")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    base_mod = load_at(args.base)
    out = {"base": args.base, "base_commit": short_commit(args.base), "machine": platform.processor() or platform.machine(),
           "load_average": round(os.getloadavg()[0], 2), "tasks": {}}
    for name in args.task or sorted(TASKS):
        out["tasks"][name] = run_task(name, base_mod, args.actions, args.repeats, args.seed)
    out["load_average_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
