"""Stage-1 collection with the vetting's lookaheads in a process pool against one after the other (issue 12).

    .venv/bin/python benchmarks/stage1_lookahead_pool.py granular 8      # one JSON object

The vetted expert (K = 9) annotates and executes ``states`` states of seed 0 twice into throw-away
stores, after a one-state warm-up: once with a two-worker ``LookaheadPool`` (its start-up included),
once serial. Prints both wall times, their ratio, the load average, and whether the recorded labels
(a0 and every auxiliary) are the same bit for bit, which they must be: the pool changes how fast
stage 1 goes, never what it records.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import tempfile
import time
from pathlib import Path


def collect(task: str, states: int, workers: int) -> tuple[float, list]:
    """Wall time of one stage-1 collection and the labels it recorded. (The imports are here: spawned
    workers import this script again, and must not pay for torch.)"""
    from console.runtime.headless import run_headless
    from console.runtime.operators import expert_choice
    from hardware.sim.vetted import LookaheadPool
    from sessions import open_store

    with tempfile.TemporaryDirectory() as tmp:
        store = open_store(Path(tmp) / "s", create=True)
        try:
            t0 = time.perf_counter()
            with LookaheadPool(workers) if workers > 1 else contextlib.nullcontext() as pool:
                rep = run_headless(task, "guided", store, states=states, seed=0, choose=expert_choice(9, pool=pool))
            seconds = time.perf_counter() - t0
            labels = [[a.points.tolist() for a in (s.record.stage1.a0, *s.record.stage1.auxiliary)]
                      for s in store.steps(rep.session)]
        finally:
            store.close()
    return seconds, labels


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("task", choices=("granular", "rope", "tshirt"))
    ap.add_argument("states", type=int, nargs="?", default=8, help="states to collect each way (default 8)")
    ap.add_argument("--workers", type=int, default=2, help="pool size (default 2)")
    a = ap.parse_args()
    collect(a.task, 1, 1)  # warm-up, discarded: first imports, the segmenter's colour table, caches
    pooled, pooled_labels = collect(a.task, a.states, a.workers)
    serial, serial_labels = collect(a.task, a.states, 1)
    print(json.dumps({"task": a.task, "states": a.states, "workers": a.workers,
                      "seconds": {"pool": round(pooled, 1), "serial": round(serial, 1)},
                      "ratio": round(serial / pooled, 2), "same_labels": pooled_labels == serial_labels,
                      "load": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
