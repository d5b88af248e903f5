"""Fuzz: seeded random actions in and around every task's workspace. Every accepted
plan is re-checked densely and independently of the certification (``recheck``'s cheap
path: samples no link is seen to move more than 2 cm between, every clearance measured at
each, joint limits, velocities): zero unsafe accepts. Reports the share of reachable
in-workspace actions accepted (reachable: not refused for reach, IK, joint limits or the
arms' boxes; the rest are refused only for clearances or planning).

Sized by counts, never by time: ``make test`` checks the first 200 actions per task (600 in all);
the full 670 per task (2010) run with ``--full`` (``make test-full``) and give the figures in
docs/BENCHMARKS.md. The timeout is a safety net against hangs, generous even on a loaded machine.
Runs in two worker processes (one PyBullet world each) to use both cores.
"""

from __future__ import annotations

import collections
import json
import multiprocessing as mp
import time

import numpy as np
import pytest

PER_TASK = 200  # make test: the first 200 of each task's seeded actions
FULL_PER_TASK = 670  # --full: 2010 actions in all, the benchmark's size
UNREACHABLE = {"reach", "ik", "joint_limits", "workspace", "grasp_separation"}  # "the arms cannot get there"


def fuzz_actions(task_name: str, n: int, seed: int) -> list[np.ndarray]:
    """Seeded point pairs: half inside the workspace at object heights, half in a 20 cm band
    around it (off the workspace, off the table, too high or low)."""
    from hardware.tasks import get_task

    task = get_task(task_name)
    rng = np.random.default_rng(seed)
    lo, hi = np.array(task.workspace.lo), np.array(task.workspace.hi)
    out = []
    for i in range(n):
        if i % 2 == 0:
            pts = rng.uniform(lo, hi, (2, 3))
            pts[:, 2] = rng.uniform(0.0, 0.03, 2)
        else:
            pts = rng.uniform(lo - [0.2, 0.2, 0.05], hi + [0.2, 0.2, 0.1], (2, 3))
        out.append(pts)
    return out


def run_slice(args: tuple[str, int, int, int]) -> dict:
    task_name, n, seed, part = args
    from hardware.cell import load_cell
    from hardware.primitives import Action
    from hardware.safety import SafetyChecker
    from hardware.tasks import get_task

    task = get_task(task_name)
    checker = SafetyChecker(load_cell(), task=task)
    stats = collections.Counter()
    reasons = collections.Counter()
    unsafe: list[str] = []
    t_check = t_recheck = 0.0
    for pts in fuzz_actions(task_name, n, seed)[part::2]:
        a = Action(task.primitive, pts, task.params)
        try:
            task.validate_action(a)
            in_ws = True
        except ValueError:
            in_ws = False
        t0 = time.perf_counter()
        v = checker.check(a)
        t_check += time.perf_counter() - t0
        stats["total"] += 1
        stats["in_workspace"] += in_ws
        if v.ok:
            stats["accepted"] += 1
            if not in_ws:
                unsafe.append(f"accepted an action outside the workspace: {a.describe()}")
            t0 = time.perf_counter()
            report = checker.recheck(v.plan, max_motion=0.02, measured=True)
            t_recheck += time.perf_counter() - t0
            if report.violations or np.any(np.diff(v.plan.times) <= 0):
                unsafe.append(f"{a.describe()}: {report.violations[:3]}")
            if not (np.allclose(v.plan.start, checker.world.home) and np.allclose(v.plan.end, checker.world.home)):
                unsafe.append(f"{a.describe()}: the plan does not start and end at home")
            stats["planned"] += bool(v.planned)
        else:
            first = v.reasons[0].check
            reasons[first] += 1
            if in_ws and first not in UNREACHABLE:
                stats["reachable_refused"] += 1
    checker.close()
    return {"task": task_name, "stats": dict(stats), "reasons": dict(reasons), "unsafe": unsafe,
            "check_s": t_check, "recheck_s": t_recheck}


@pytest.mark.parametrize("per_task", [
    pytest.param(PER_TASK, marks=pytest.mark.timeout(900)),  # ~15 s on a quiet machine: hangs only
    pytest.param(FULL_PER_TASK, marks=[pytest.mark.full, pytest.mark.timeout(2400)]),
])
def test_fuzz_zero_unsafe_accepts_and_most_reachable_actions_accepted(tmp_path, per_task):
    tasks = ("granular", "rope", "tshirt")
    jobs = [(t, per_task, 1000 + i, part) for i, t in enumerate(tasks) for part in (0, 1)]
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(2) as pool:
        results = pool.map(run_slice, jobs, chunksize=1)
    wall = time.perf_counter() - t0
    summary = {}
    all_unsafe = []
    for t in tasks:
        rs = [r for r in results if r["task"] == t]
        s = collections.Counter()
        why = collections.Counter()
        for r in rs:
            s.update(r["stats"])
            why.update(r["reasons"])
            all_unsafe += r["unsafe"]
        reachable = s["accepted"] + s["reachable_refused"]
        summary[t] = {"actions": s["total"], "in_workspace": s["in_workspace"], "accepted": s["accepted"],
                      "reachable_in_workspace": reachable,
                      "accepted_share_of_reachable": round(s["accepted"] / max(reachable, 1), 4),
                      "planned": s["planned"], "refusals": dict(why),
                      "check_s": round(sum(r["check_s"] for r in rs), 1),
                      "recheck_s": round(sum(r["recheck_s"] for r in rs), 1)}
    total = sum(v["actions"] for v in summary.values())
    print(json.dumps({"wall_s": round(wall, 1), "per_task": summary}, indent=1))
    assert total == per_task * len(tasks)  # every action was checked
    assert all_unsafe == [], all_unsafe[:5]
    for t, v in summary.items():
        assert v["accepted"] > 0.3 * v["in_workspace"], (t, v)
        assert v["accepted_share_of_reachable"] >= 0.85, (t, v)
    (tmp_path / "fuzz.json").write_text(json.dumps(summary))


N_STARTS = 24  # actions per task fuzzed from other starts (counts, not durations)


def invalid_starts(checker, rng: np.random.Generator) -> list[tuple[str, np.ndarray]]:
    """Broken joint readings: NaN / ±inf at a random joint, a wrong length, a joint beyond its limit."""
    from hardware.safety.jointstate import LIMIT_TOLERANCE

    w = checker.world
    out = []
    for bad in (np.nan, np.inf, -np.inf):
        q = w.home.copy()
        q[rng.integers(14)] = bad
        out.append((f"{bad} joint", q))
    out.append(("13 values", w.home[:13].copy()))
    out.append(("15 values", np.append(w.home, 0.0)))
    j = int(rng.integers(14))
    q = w.home.copy()
    q[j] = w.upper[j] + 5 * LIMIT_TOLERANCE if rng.random() < 0.5 else w.lower[j] - 5 * LIMIT_TOLERANCE
    out.append((f"joint {j} beyond its limit", q))
    return out


def idle_start(checker, idle: int, rng: np.random.Generator) -> np.ndarray | None:
    """Home, but the idle arm somewhere random inside its limits where it is itself safe."""
    for _ in range(200):
        q = checker.world.home.copy()
        cols = slice(7 * idle, 7 * idle + 7)
        q[cols] = rng.uniform(checker.lower[cols], checker.upper[cols])
        if not checker._config_problems(q, (0, 1), "", contact=False):
            return q
    return None


def test_fuzz_invalid_starts_are_refused_and_idle_arms_away_from_home_are_certified():
    """Every broken start is refused as a joint_state before any planning; from starts with the idle
    arm away from home, every accepted plan names each arm in every segment that moves it, ends at
    home, and passes the dense re-check."""
    from hardware.cell import load_cell
    from hardware.primitives import Action
    from hardware.safety import SafetyChecker
    from hardware.tasks import get_task

    unsafe: list[str] = []
    counts = collections.Counter()
    for seed, name in enumerate(("granular", "rope")):
        task = get_task(name)
        checker = SafetyChecker(load_cell(), task=task)
        rng = np.random.default_rng(4000 + seed)
        for pts in fuzz_actions(name, 2 * N_STARTS, 4100 + seed)[::2]:  # the in-workspace half
            a = Action(task.primitive, pts, task.params)
            for what, q in invalid_starts(checker, rng):
                v = checker.check(a, start=q)
                counts["invalid"] += 1
                if v.ok or v.reasons[0].check != "joint_state":
                    unsafe.append(f"{name} start with {what}: {v.summary()}")
            home = checker.check(a)
            if not home.ok:
                continue
            idle = 1 - checker.cell.arm_names.index(home.arms[0])
            q = idle_start(checker, idle, rng)
            if q is None:
                continue
            v = checker.check(a, start=q)
            counts["idle_tried"] += 1
            if not v.ok:
                continue
            counts["idle_accepted"] += 1
            plan = v.plan
            for s in plan.segments:
                for k, arm in enumerate(plan.arms):
                    cols = plan.positions[s.start:s.stop + 1, 7 * k:7 * k + 7]
                    if not np.all(cols == cols[0]) and arm not in s.arms:
                        unsafe.append(f"{name} {a.describe()}: segment {s.label!r} moves {arm} without naming it")
            if checker.cell.arm_names[idle] not in plan.segments[-1].arms:
                unsafe.append(f"{name} {a.describe()}: the way home does not name the idle arm")
            if not np.allclose(plan.end, checker.world.home):
                unsafe.append(f"{name} {a.describe()}: the plan does not end at home")
            report = checker.recheck(plan, max_motion=0.02, measured=True)
            if report.violations:
                unsafe.append(f"{name} {a.describe()} from an idle-arm start: {report.violations[:3]}")
        checker.close()
    print(json.dumps(counts))
    assert unsafe == [], unsafe[:5]
    assert counts["invalid"] >= 2 * N_STARTS * 6
    assert counts["idle_accepted"] >= 5, counts  # not vacuous: plans that bring an idle arm home were audited
