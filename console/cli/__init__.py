"""The ``deformpam`` command line: one entry point, one subcommand per job.

Each subcommand lives in its own module (``console.cli.<name>``; the programs with their own package
keep theirs: ``console.experiments.command``, ``console.bench.command``) and registers itself here;
``--help`` on any of them explains what it does and what it writes. ``python -m console.cli`` runs
``main`` (``__main__.py``), as the ``deformpam`` script does.
"""

from __future__ import annotations

import argparse
import sys

from console.bench import command as bench
from console.cli import demo, run, sessions, sim, train
from console.experiments import command as experiment
from console.runtime.threads import apply_threads, choose_threads, prepare_openmp
from hardware.errors import DeformpamError

COMMANDS = (demo, run, sim, experiment, bench, sessions, train)
#: Commands that run torch: they get the thread policy (console.runtime.threads) before any work.
TORCH_COMMANDS = frozenset({"demo", "run", "experiment", "bench", "train"})


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="deformpam",
        description=(
            "Operator console for learning long-horizon deformable-object manipulation "
            "(DeformPAM: supervised diffusion policy + preference-based action alignment). "
            "Runs on a simulated cell by default: no robot and no GPU needed."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Run 'deformpam COMMAND --help' for the options of each command.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in COMMANDS:
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    prepare_openmp()  # before anything imports torch: idle OpenMP threads sleep instead of spinning
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        if args.command in TORCH_COMMANDS:
            args.thread_choice = apply_threads(choose_threads(getattr(args, "threads", None),
                                                              workload=getattr(args, "workload", "compute")))
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except DeformpamError as exc:  # the project refused: say what is wrong, no traceback (a bug shows one)
        print(f"deformpam {args.command}: error: {exc}", file=sys.stderr)
        return 2
