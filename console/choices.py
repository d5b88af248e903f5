"""The names the CLI offers as choices, in a module that imports nothing.

``deformpam --help`` and ``deformpam COMMAND --help`` build every parser, so the command modules
take their choices from here and import numpy, the store, torch and PyBullet only in the function
that runs the command. Each tuple mirrors its package's own table; tests/console/cli/test_cli_quiet.py
checks that they agree.
"""

from __future__ import annotations

COMMANDS = ("demo", "run", "sim", "experiment", "bench", "sessions", "train")  # console.cli.COMMANDS, in order
TASKS = ("granular", "rope", "tshirt")  # hardware.tasks.TASKS
MODES = ("guided", "ranking", "autonomous")  # sessions.SessionMode's interactive modes (deformpam run --mode)
PRESETS = ("default", "small", "tiny")  # policy.config.PRESETS
PIPELINE_METHODS = ("sl", "sl+sl", "dpo+implicit-ras", "sl+explicit-ras", "deformpam", "random")  # console.experiments.pipeline.ALL_METHODS
EXTRA_PIPELINE_METHODS = ("heatmap", "heatmap-pam")  # console.experiments.pipeline.EXTRA_METHODS
SESSIONS_ENV = "DEFORMPAM_SESSIONS"  # sessions.store.ENV_VAR
