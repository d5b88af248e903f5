"""Benchmark of the CLI's start-up (figures in docs/BENCHMARKS.md, section "CLI start-up").

    .venv/bin/python benchmarks/cli_help.py               # 20 runs of each --help, one JSON object
    .venv/bin/python benchmarks/cli_help.py --repeats 50

Same as ``deformpam bench cli --json``: the wall time of ``deformpam --help`` and of every
``deformpam COMMAND --help``, each in a fresh interpreter, with ``python -c pass`` as the floor and
the load average before and after (console/bench/cli_help.py).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from console.bench.cli_help import bench_help  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=20, help="runs of each command (default 20)")
    p.add_argument("--json", action="store_true", help="accepted for symmetry; the output is always JSON")
    args = p.parse_args(argv)
    print(json.dumps(bench_help(repeats=args.repeats), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
