"""The computer this process runs on: how many CPUs it may use.

Here rather than in the console because the policy needs it too (whether the implicit reward's two
models can run side by side), and imports only go from the console down to the hardware layer.
"""

from __future__ import annotations

import os


def usable_cores() -> int:
    """CPUs this process may run on (its affinity mask, which containers and taskset narrow)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)
