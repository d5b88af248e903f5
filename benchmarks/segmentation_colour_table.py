"""Segmentation with the colour table against the HSV arithmetic it replaces (issue 16, decision 0087).

    .venv/bin/python benchmarks/segmentation_colour_table.py      # one JSON object

Per task: three FakeCamera frames of one seeded state, segmented 40 times each way, interleaved (the
same segmenter, ``ObjectPrior.matches`` switched between the table lookup and ``matches_hsv``); medians
in ms after two warm-ups. Both ways give the same masks (tests/hardware/test_segmentation.py).
"""

from __future__ import annotations

import json
import os
import statistics
import time

from hardware.cell import load_cell
from hardware.segmentation import ObjectPrior, Open3DSegmenter
from hardware.sim.camera import FakeCamera
from hardware.sim.registry import make_cell
from hardware.tasks import get_task


def main() -> None:
    table = ObjectPrior.matches
    out = {}
    try:
        for task in ("rope", "tshirt", "granular"):
            cam = FakeCamera(make_cell(task, 100000), seed=0)
            cam.connect()
            seg = Open3DSegmenter(get_task(task), load_cell())
            frames = [cam.capture() for _ in range(3)]
            for f in frames:  # warm: open3d, the ray cache, the colour table
                seg.segment(f)
            res: dict[str, list[float]] = {"table": [], "hsv": []}
            for i in range(40):
                for which in (("table", "hsv") if i % 2 else ("hsv", "table")):
                    ObjectPrior.matches = table if which == "table" else ObjectPrior.matches_hsv
                    t0 = time.perf_counter()
                    seg.segment(frames[i % 3])
                    res[which].append((time.perf_counter() - t0) * 1e3)
            out[task] = {k: round(statistics.median(v[2:]), 1) for k, v in res.items()}
            cam.disconnect()
    finally:
        ObjectPrior.matches = table
    print(json.dumps({"segment_ms": out, "load_average": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
