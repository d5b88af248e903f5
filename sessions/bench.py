"""Session-store benchmarks as library calls (behind ``benchmarks/sessions_record.py`` and ``deformpam bench perf``).

Measures, in a fresh store: the median wall time of ``record_step`` for one fully annotated step (blob
fsynced and renamed, transaction committed with synchronous=FULL), and the time to build the SL and the
preference dataset from many recorded steps (all blobs read, checksummed and decoded).
"""

from __future__ import annotations

import platform
import statistics
import time
from pathlib import Path

from hardware.metrics import Metrics  # imported before timing: POT loads slowly
from sessions.datasets import Selection, build_preference_dataset, build_sl_dataset
from sessions.store import SQLiteSessionStore
from sessions.synthetic import synthetic_step


def bench_record(root: Path, record_steps: int = 200, dataset_steps: int = 1000, points: int = 3000,
                 candidates: int = 8, per_trial: int = 20) -> dict:
    """Median ms of a durable ``record_step`` and the seconds to build both datasets, in a fresh store at ``root``."""
    store = SQLiteSessionStore(root)
    sid = store.create_session("rope", "ranking", "bench").id
    total = max(record_steps, dataset_steps)
    times: list[float] = []
    trial, index = -1, per_trial
    for n in range(total):
        if index >= per_trial:
            if trial >= 0:
                store.end_trial(sid, trial, "max_steps")
            trial = store.start_trial(sid, seed=trial + 1).index
            index = 0
        step = synthetic_step("rope", trial, index, seed=n, n_points=points, n_candidates=candidates,
                              metrics=Metrics(0.5, 0.6, 0.03))
        t0 = time.perf_counter()
        store.record_step(sid, step)
        dt = time.perf_counter() - t0
        if n < record_steps:
            times.append(dt)
        index += 1
    store.close()
    blob_bytes = sum(p.stat().st_size for p in (root / "blobs" / sid).iterdir())
    store = SQLiteSessionStore(root)
    t0 = time.perf_counter()
    sl = build_sl_dataset(store, Selection("rope"))
    sl_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    pref = build_preference_dataset(store, Selection("rope"))
    pref_s = time.perf_counter() - t0
    store.close()
    assert len(sl) == len(pref) == total, (len(sl), len(pref), total)
    times.sort()
    return {
        "record_step_ms": statistics.median(times) * 1e3,
        "record_step_p90_ms": times[int(0.9 * (len(times) - 1))] * 1e3,
        "record_steps": record_steps,
        "points": points,
        "candidates": candidates,
        "dataset_steps": total,
        "build_sl_s": sl_s,
        "build_preference_s": pref_s,
        "blob_kb_per_step": blob_bytes / total / 1024,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
    }
