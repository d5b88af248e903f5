"""PyBullet, imported in one place and quietly.

Its C library prints ``pybullet build time: ...`` when it loads (on fd 2 in the pinned wheel), which
no Python-level redirection catches, so every ``deformpam`` command that checks safety would print
it. Here fds 1 and 2 point at a temporary file for the import; afterwards the banner is dropped and
anything else the import printed is passed on to stderr, so no real warning is lost. Everything
else imports ``pb`` from this module: ruff's banned-api rule (pyproject.toml) refuses a direct
``import pybullet`` elsewhere.
"""

from __future__ import annotations

import ctypes
import os
import sys
import tempfile
from types import ModuleType

BANNER = "pybullet build time:"


def _import_quietly() -> ModuleType:
    sys.stdout.flush()
    sys.stderr.flush()
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    with tempfile.TemporaryFile() as caught:
        try:
            for fd in saved:
                os.dup2(caught.fileno(), fd)
            import pybullet  # noqa: TID251 (this is the one place)
        finally:  # also when the import fails: its messages then explain why
            ctypes.CDLL(None).fflush(None)  # C stdio may still hold the banner in its buffer
            for fd, copy in saved.items():
                os.dup2(copy, fd)
                os.close(copy)
            caught.seek(0)
            rest = [ln for ln in caught.read().decode(errors="replace").splitlines() if not ln.startswith(BANNER)]
            if rest:
                print("\n".join(rest), file=sys.stderr)
    return pybullet


pb = _import_quietly()
