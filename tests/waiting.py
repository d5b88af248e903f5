"""Deadlines for tests that must wait: generous, scaled by one setting, never a speed assertion.

A test asserts on what was done, not on how long it took. Where it has to wait (a browser page, a
worker process, the Textual app's worker) it waits for the event itself, and the deadline only
catches a hang. ``DEFORMPAM_TEST_SLOWDOWN`` (default 1) multiplies every deadline here and every
pytest-timeout (tests/conftest.py), so CI runners and loaded machines can raise them in one place.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

SLOWDOWN_ENV = "DEFORMPAM_TEST_SLOWDOWN"


def slowdown() -> float:
    """The factor from ``$DEFORMPAM_TEST_SLOWDOWN`` (>= 1; unset, empty or invalid: 1)."""
    try:
        return max(1.0, float(os.environ.get(SLOWDOWN_ENV) or 1.0))
    except ValueError:
        return 1.0


def deadline(seconds: float) -> float:
    """``seconds`` scaled by the slowdown factor: the most a wait may take before it is a hang."""
    return seconds * slowdown()


def wait_for(pred: Callable[[], object], timeout: float, interval: float = 0.05) -> bool:
    """Poll ``pred`` until it is truthy or ``timeout`` seconds (not scaled here) have passed."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(interval)
    return bool(pred())
