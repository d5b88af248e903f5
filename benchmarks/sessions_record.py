"""Benchmark of the session store (figures in docs/BENCHMARKS.md, section "Sessions").

    .venv/bin/python benchmarks/sessions_record.py            # default sizes
    .venv/bin/python benchmarks/sessions_record.py --json     # one JSON object

Measures, in a fresh store under a temporary folder (or --root):
- the median wall time of ``record_step`` for one step with a 3000-point cloud, 8 candidates with
  rewards, a0 + 9 auxiliary actions, a ranking, a safety record, an execution record and metrics
  (everything made durable: blob fsynced and renamed, transaction committed with synchronous=FULL);
- the time to build the SL and the preference dataset from 1000 recorded steps (all blobs read,
  checksummed and decoded).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sessions.bench import bench_record  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--record-steps", type=int, default=200, help="steps whose record time is measured (default 200)")
    p.add_argument("--dataset-steps", type=int, default=1000, help="steps the datasets are built from (default 1000)")
    p.add_argument("--points", type=int, default=3000, help="points per cloud (default 3000)")
    p.add_argument("--candidates", type=int, default=8, help="candidates per step (default 8)")
    p.add_argument("--per-trial", type=int, default=20, help="steps per trial (default 20)")
    p.add_argument("--root", type=Path, help="store folder (default: a fresh temporary one, removed afterwards)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    if args.root is not None:
        if args.root.exists() and any(args.root.iterdir()):
            p.error(f"--root {args.root} must be new or empty")
        result = bench_record(args.root, args.record_steps, args.dataset_steps, args.points, args.candidates, args.per_trial)
    else:
        with tempfile.TemporaryDirectory(prefix="deformpam-bench-") as tmp:
            result = bench_record(Path(tmp), args.record_steps, args.dataset_steps, args.points, args.candidates, args.per_trial)
    if args.json:
        print(json.dumps(result))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"session store ({result['machine']})")
    t.add_column("measure")
    t.add_column("value", justify="right")
    t.add_row(f"record one step, median of {result['record_steps']} ({result['points']} points, "
              f"{result['candidates']} candidates)", f"{result['record_step_ms']:.1f} ms")
    t.add_row("record one step, 90th percentile", f"{result['record_step_p90_ms']:.1f} ms")
    t.add_row(f"build SL dataset from {result['dataset_steps']} steps", f"{result['build_sl_s']:.2f} s")
    t.add_row(f"build preference dataset from {result['dataset_steps']} steps", f"{result['build_preference_s']:.2f} s")
    t.add_row("observation blob per step", f"{result['blob_kb_per_step']:.1f} KiB")
    Console().print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
