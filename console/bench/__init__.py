"""``deformpam bench``: the measurements of this machine (figures in docs/BENCHMARKS.md). ``command`` is the
command and its sub-commands (the figures of the other packages' benches: ``hardware.bench``,
``policy.bench``, ...), ``learning`` the ``ceiling`` and ``fit`` benches, ``perf`` the performance summary
with the decision latency on the simulated cell, ``cli_help`` how fast ``--help`` answers.

Nothing is imported here, so the command's parser stays light for ``--help``."""
