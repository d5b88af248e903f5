"""The hardware speed figures: the library function behind `deformpam bench safety`."""

from __future__ import annotations

import math

from hardware.bench import bench_safety


def test_bench_safety_reports_the_three_medians():
    out = bench_safety(repeats=1, tasks=("rope",))
    assert set(out) >= {"check_ms", "check_planned_ms", "segment_ms"}
    assert out["check_ms"] > 0 and out["segment_ms"] > 0
    assert out["n_check"] == 1 and out["n_segment"] == 1
    assert out["n_planned"] == 0 or out["check_planned_ms"] > 0
    assert all(not (isinstance(v, float) and math.isnan(v)) for k, v in out.items() if k != "check_planned_ms")
