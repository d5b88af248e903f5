"""How fast the CLI answers ``--help`` (figures in docs/BENCHMARKS.md, "CLI start-up").

Each sample is a fresh interpreter, as a user's command is: ``python -m console.cli [COMMAND] --help``
timed from spawn to exit. Commands are interleaved round-robin, so a change in the machine's load
touches every figure alike, and ``python -c pass`` is timed the same way as the floor no command can
go below. The load average is read before and after: the target (≤ 0.5 s) is for a quiet machine.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from console.choices import COMMANDS
from hardware.errors import UsageError

ROOT = Path(__file__).resolve().parents[2]
TARGET_S = 0.5


def top_level_commands() -> list[str]:
    """The names of ``deformpam``'s commands (``console.choices.COMMANDS``, checked against the parser by
    tests/console/cli/test_cli_quiet.py: the bench measures the CLI without importing it)."""
    return list(COMMANDS)


def _time_once(argv: list[str]) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, *argv], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    dt = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({proc.returncode}): {proc.stderr.decode()[-500:]}")
    return dt


def bench_help(repeats: int = 20, commands: list[str] | None = None) -> dict:
    """Median, p90 and max wall seconds of ``--help`` for the top level and each command."""
    if repeats < 1:
        raise UsageError(f"repeats must be >= 1, got {repeats}")
    names = top_level_commands() if commands is None else list(commands)
    cases = {"python -c pass": ["-c", "pass"], "deformpam --help": ["-m", "console.cli", "--help"]}
    cases |= {f"deformpam {c} --help": ["-m", "console.cli", c, "--help"] for c in names}
    load_before = os.getloadavg()
    samples: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(repeats):
        for label, argv in cases.items():
            samples[label].append(_time_once(argv))
    load_after = os.getloadavg()
    figures = {
        label: {"median_s": round(statistics.median(v), 4), "p90_s": round(sorted(v)[int(0.9 * (len(v) - 1))], 4),
                "max_s": round(max(v), 4), "n": len(v)}
        for label, v in samples.items()
    }
    worst = max(f["median_s"] for k, f in figures.items() if k != "python -c pass")
    return {"commands": figures, "worst_help_median_s": worst, "target_s": TARGET_S,
            "load_before": [round(x, 2) for x in load_before], "load_after": [round(x, 2) for x in load_after],
            "cpus": os.cpu_count(), "python": sys.version.split()[0]}
