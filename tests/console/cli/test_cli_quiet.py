"""A quiet, fast CLI: ``--help`` on every command answers without loading the heavy stack, and no
command prints a third-party banner.

Speed is asserted through what is imported, never through time (the measured figure is
``benchmarks/cli_help.py``, in docs/BENCHMARKS.md): a ``--help`` that imports torch, PyBullet, open3d,
viser, or even numpy and the session store, is slow on any machine.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from console.cli import build_parser
from tests.waiting import deadline

ROOT = Path(__file__).resolve().parents[3]
# What --help must not import: the four named in issue 13, what they pull in, and numpy (with the
# store) since nothing in a parser needs an array.
HEAVY = ("torch", "pybullet", "open3d", "viser", "ompl", "scipy", "ot", "matplotlib", "diffusers", "textual",
         "numpy", "sessions.store", "hardware.tasks")
BANNERS = ("pybullet build time",)

# Runs ``main(argv)`` for each argv given as JSON, then prints the heavy modules that were imported.
HELP_ALL = """\
import json, sys
from console.cli import main
for argv in json.loads(sys.argv[1]):
    try:
        main(argv)
    except SystemExit:
        pass
heavy = json.loads(sys.argv[2])
print(json.dumps(sorted(m for m in heavy if m in sys.modules)))
"""


def command_paths(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every command and sub-command of the parser, as argv prefixes (``()`` is the top level)."""
    paths = [prefix]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                paths += command_paths(sub, (*prefix, name))
    return paths


def run_python(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=deadline(300))


def test_the_command_list_covers_every_command():
    paths = command_paths(build_parser())
    assert {("run",), ("demo",), ("sessions", "list"), ("train", "dpo"), ("experiment",), ("bench", "pipeline")} <= set(paths)
    assert len(paths) > 20


def test_help_of_every_command_imports_nothing_heavy_and_prints_only_help():
    argvs = [[*p, "--help"] for p in command_paths(build_parser())]
    proc = run_python("-c", HELP_ALL, json.dumps(argvs), json.dumps(HEAVY))
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    *helps, last = proc.stdout.rstrip("\n").split("\n")
    assert json.loads(last) == [], f"--help imported {json.loads(last)}"
    text = "\n".join(helps)
    assert text.count("usage: deformpam") == len(argvs)
    assert not any(b in text for b in BANNERS)


def test_the_entry_point_answers_help_quietly():
    proc = run_python("-X", "importtime", "-m", "console.cli", "--help")
    assert proc.returncode == 0
    assert proc.stdout.startswith("usage: deformpam")
    imported = {line.split("|")[-1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")}
    assert imported and not [m for m in HEAVY if m in imported]
    others = [line for line in proc.stderr.splitlines() if not line.startswith("import time:")]
    assert others == []  # nothing but the import-time table: no banner, no warning


def test_pybullet_loads_without_its_banner():
    proc = run_python("-c", "from hardware.safety.world import pb; print(pb.isNumpyEnabled() in (0, 1))")
    assert (proc.returncode, proc.stdout, proc.stderr) == (0, "True\n", "")


def test_the_cli_choices_match_the_packages_tables():
    from console import choices
    from console.experiments.pipeline import ALL_METHODS, EXTRA_METHODS
    from console.tui.app import MODES
    from hardware.tasks import TASKS
    from policy.config import PRESETS
    from sessions.store import ENV_VAR

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert tuple(sub.choices) == choices.COMMANDS  # what ``deformpam bench cli`` times
    cli = {"tasks": choices.TASKS, "presets": choices.PRESETS, "methods": choices.PIPELINE_METHODS,
           "extra": choices.EXTRA_PIPELINE_METHODS, "env": choices.SESSIONS_ENV, "modes": choices.MODES}
    assert cli == {"tasks": tuple(TASKS), "presets": PRESETS, "methods": ALL_METHODS, "extra": EXTRA_METHODS,
                   "env": ENV_VAR, "modes": tuple(m.value for m in MODES)}


def test_bench_cli_reports_a_median_per_command_and_the_load():
    from console.bench.cli_help import bench_help

    out = bench_help(repeats=2, commands=["run"])
    assert set(out["commands"]) == {"python -c pass", "deformpam --help", "deformpam run --help"}
    assert all(f["n"] == 2 and 0 < f["median_s"] <= f["max_s"] for f in out["commands"].values())
    assert out["worst_help_median_s"] == max(out["commands"][k]["median_s"] for k in
                                             ("deformpam --help", "deformpam run --help"))
    assert len(out["load_before"]) == len(out["load_after"]) == 3
