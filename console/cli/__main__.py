"""``python -m console.cli``: the ``deformpam`` command (what the Makefile and the benchmarks run)."""

import sys

from console.cli import main

sys.exit(main())
