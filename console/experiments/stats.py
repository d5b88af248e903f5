"""Paired statistics of two evaluations (light: no plotting), shared by the report and ``sessions compare``."""

from __future__ import annotations

import math

import numpy as np


def paired_ci(a: list[float], b: list[float], level: float = 0.95) -> tuple[float, float, int]:
    """Mean of a − b over pairs (trial i of both evaluations starts from the same seed), the half-width
    of its Student-t interval, and the number of pairs; (nan, nan, n) with fewer than two pairs."""
    from scipy.stats import t as student_t

    d = np.asarray([x - y for x, y in zip(a, b, strict=False)
                    if x is not None and y is not None and math.isfinite(x) and math.isfinite(y)], dtype=float)
    if len(d) < 2:
        return float("nan"), float("nan"), len(d)
    half = float(student_t.ppf(0.5 + level / 2, len(d) - 1) * d.std(ddof=1) / math.sqrt(len(d)))
    return float(d.mean()), half, len(d)
