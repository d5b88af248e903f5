"""Print the safety/segmentation speed figures as JSON (see hardware/bench.py).

Usage: .venv/bin/python benchmarks/safety_bench.py [--repeats N] [--seed S]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hardware.bench import bench_safety  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--repeats", type=int, default=12, help="actions/frames measured in all (split over tasks)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    out = bench_safety(repeats=args.repeats, seed=args.seed)
    out["machine"] = platform.processor() or platform.machine()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
