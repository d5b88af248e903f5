"""Median seconds of physics per simulated primitive, per task (same as `deformpam bench sim --json`)."""

from __future__ import annotations

import sys

from console.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "sim", "--json", *sys.argv[1:]]))
