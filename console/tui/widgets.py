"""Small pieces of the console's text interface: parameter formatting, the metric plot, phase timings
and the persistent status line."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from textual.widgets import Static

from hardware.primitives import Action

GREY = "grey50"  # candidates that failed their safety check (or are off the table)
BLOCKS = " ▁▂▃▄▅▆▇█"


def _fmt_params(action: Action) -> str:
    p = np.asarray(action.points, dtype=float)
    return " → ".join("(" + ", ".join(f"{v:+.3f}" for v in row) + ")" for row in p)


def metric_plot(values: Sequence[float], lo: float, hi: float, height: int = 4,
                threshold: float | None = None) -> list[str]:
    """A column chart of ``values`` (one column per step) as ``height`` text rows, top row first.

    Each row is 8 sub-levels high (eighth blocks), so 4 rows resolve 1/32 of ``hi - lo``. The row
    holding ``threshold`` ends with "◀" (the success level); values outside [lo, hi] are clipped."""
    if height < 1:
        raise ValueError(f"height must be at least 1, got {height}")
    if not hi > lo:
        raise ValueError(f"the plot needs hi > lo, got lo={lo} hi={hi}")
    levels = [int(round(min(max((float(v) - lo) / (hi - lo), 0.0), 1.0) * height * 8)) for v in values]
    thr_row = None
    if threshold is not None and lo <= threshold <= hi:
        thr_row = min(int((threshold - lo) / (hi - lo) * height), height - 1)
    rows = []
    for r in range(height - 1, -1, -1):
        line = "".join(BLOCKS[min(max(lv - 8 * r, 0), 8)] for lv in levels)
        rows.append(line + (" ◀" if r == thr_row else ""))
    return rows


PHASES = ("capture", "segment", "encode", "propose", "score", "check", "execute")  # a step's order


def fmt_seconds(s: float) -> str:
    return f"{s * 1e3:.0f} ms" if s < 1.0 else f"{s:.2f} s"


def fmt_timings(timings: Mapping[str, float]) -> str:
    """A step's phase timings in the order they happen ("capture 4 ms · segment 38 ms · ..."); phases
    this list does not know come last, in their own order."""
    names = [p for p in PHASES if p in timings] + [k for k in timings if k not in PHASES]
    return " · ".join(f"{k} {fmt_seconds(float(timings[k]))}" for k in names)


class StatusLine(Static):
    """The persistent status line (mode, trial and step, E-STOP, viewer, phase timings) on a screen that
    hides the main one; the app updates every mounted one, red while the E-STOP is engaged."""

    DEFAULT_CSS = """
    StatusLine { height: auto; padding: 0 1; background: $panel; }
    StatusLine.estop { background: $error; color: $text; text-style: bold; }
    """
