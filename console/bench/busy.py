"""Decision latency on a busy machine (``deformpam bench busy``, issue 16).

Whole decisions on the simulated cell (``console.bench.perf.decision_latency``) with the viewer
serving a connected client, timed under four conditions: torch's own thread choice and OpenMP wait
policy against the product's (``console.runtime.threads``), each on a quiet machine and with cores
kept busy by another process (a spinning interpreter). Each condition runs in a fresh interpreter,
because the OpenMP wait policy is fixed when torch loads; the rounds interleave the conditions, so
the machine's own noise falls on all of them alike. The figure to read is the ratio busy / quiet per
policy: a fair share costs about ×2 with one of two cores taken, a collapse costs far more.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from console.bench.perf import PerfConfig
from hardware.errors import UsageError

#: (name, use the product's policy) of the two thread policies compared.
POLICIES = (("torch_default", False), ("product", True))


@dataclass(frozen=True)
class BusyConfig:
    """perf: what each decision run measures (task, checkpoints, steps, candidates). busy: cores kept
    busy in the busy conditions. rounds: runs of each condition. viewer: serve a connected client."""

    perf: PerfConfig
    busy: int = 1
    rounds: int = 2
    viewer: bool = True

    def __post_init__(self) -> None:
        if self.busy < 1 or self.rounds < 1:
            raise UsageError("--busy-cores and --rounds must be at least 1")


def _spinners(k: int) -> list[subprocess.Popen]:
    """``k`` processes that each keep one core busy until killed."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(k)]


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.kill()
    for p in procs:
        p.wait(timeout=30)


def child_env(product_policy: bool) -> dict[str, str]:
    """The environment of one decision run: torch's defaults (no wait policy, no thread setting) or
    the product's (idle threads sleep; the thread count chosen in the child, where the load is)."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                                                            "DEFORMPAM_THREADS")}
    if product_policy:
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    return env


def run_condition(cfg: BusyConfig, product_policy: bool, busy: int) -> dict[str, Any]:
    """One decision run in a fresh interpreter, with ``busy`` spinning processes beside it."""
    spin = _spinners(busy)
    try:
        time.sleep(0.5 if busy else 0.0)  # the spinners are running before the child chooses its threads
        arg = json.dumps({"perf": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg.perf).items()},
                          "product_policy": product_policy, "viewer": cfg.viewer})
        out = subprocess.run([sys.executable, "-m", "console.bench.busy", arg], env=child_env(product_policy),
                             capture_output=True, text=True, timeout=1800)
    finally:
        _stop(spin)
    if out.returncode:
        raise RuntimeError(f"the decision run failed (exit {out.returncode}): {out.stderr.strip()[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_busy(cfg: BusyConfig, status=None) -> dict[str, Any]:
    """Every condition ``rounds`` times, interleaved; medians per condition and the busy/quiet ratios."""
    say = status or (lambda _m: None)
    runs: dict[str, list[dict[str, Any]]] = {}
    load0 = os.getloadavg()
    for r in range(cfg.rounds):
        for name, product in POLICIES:
            for busy in (0, cfg.busy):
                key = f"{name}_{'busy' if busy else 'quiet'}"
                say(f"round {r + 1}/{cfg.rounds}: {key}")
                runs.setdefault(key, []).append(run_condition(cfg, product, busy))
    conditions = {}
    for key, rs in runs.items():
        conditions[key] = {"decision_latency_ms": statistics.median(x["decision_latency_ms"] for x in rs),
                           "threads": [x["threads"] for x in rs], "omp_wait_policy": rs[0]["omp_wait_policy"],
                           "steps": sum(x["steps"] for x in rs), "why": rs[-1]["why"]}
    ratios = {name: conditions[f"{name}_busy"]["decision_latency_ms"] / conditions[f"{name}_quiet"]["decision_latency_ms"]
              for name, _ in POLICIES}
    return {"benchmark": "busy", "task": cfg.perf.task, "busy_cores": cfg.busy, "rounds": cfg.rounds,
            "viewer": cfg.viewer, "conditions": conditions, "busy_over_quiet": ratios,
            "cpus": os.cpu_count(), "load_average": {"start": round(load0[0], 2), "end": round(os.getloadavg()[0], 2)}}


def _child(arg: str) -> dict[str, Any]:
    """The decision run of one condition (this interpreter's torch loaded under its environment)."""
    from console.runtime.threads import apply_threads, choose_threads

    spec = json.loads(arg)
    pc = spec["perf"]
    perf = replace(PerfConfig(), **{k: (Path(v) if k in ("policy", "dpo") and v else v) for k, v in pc.items()})
    import torch

    why = f"torch's default: {torch.get_num_threads()} threads"
    if spec["product_policy"]:
        why = apply_threads(choose_threads(workload="decide")).why
    from console.bench.perf import _method, decision_latency, perf_models

    sl, dpo, _ = perf_models(perf)
    after = None
    viewer = drain = None
    if spec["viewer"]:
        import numpy as np

        from console.viewer import Viewer, ViewerState
        from console.viewer.bench import Drain

        viewer = Viewer(ViewerState(task=sl.task), port=0)
        drain = Drain(viewer.get_port())

        def after(cloud, dec) -> None:
            viewer.update(ViewerState(cloud=cloud, task=sl.task, candidates=dec.candidates.points,
                                      rewards=None if dec.rewards is None else np.asarray(dec.rewards)))
    try:
        fig, _parts, counts = decision_latency(perf, _method(sl, dpo, perf), after_step=after)
    finally:
        if drain is not None:
            drain.close()
        if viewer is not None:
            viewer.close()
    return {"decision_latency_ms": fig.median, "steps": fig.n, "threads": torch.get_num_threads(),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(unset: libgomp spins, then sleeps)"),
            "why": why, "counts": counts}


if __name__ == "__main__":
    print(json.dumps(_child(sys.argv[1])))
