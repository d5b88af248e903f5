"""``python -m console.cli``: the ``deformpam`` command (what the Makefile and the benchmarks run).

Guarded: worker processes started by "spawn" (the stage-1 lookahead pool) import this module again
as ``__mp_main__`` and must not run the command a second time."""

import sys

from console.cli import main

if __name__ == "__main__":
    sys.exit(main())
