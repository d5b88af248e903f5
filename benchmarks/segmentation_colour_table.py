"""Segmentation with the colour table against the HSV arithmetic it replaces (issue 16, decision 0087).

    .venv/bin/python benchmarks/segmentation_colour_table.py      # one JSON object

Per task: three FakeCamera frames of one seeded state, segmented 40 times each way, interleaved (the
same segmenter, ``ObjectPrior.matches`` switched between the table lookup and ``matches_hsv``); medians
in ms after two warm-ups. Both ways give the same masks (tests/hardware/test_segmentation.py).
"""
import json
import os
import statistics
import time

from hardware.cell import load_cell
from hardware.segmentation import ObjectPrior, Open3DSegmenter
from hardware.sim.camera import FakeCamera
from hardware.sim.registry import make_cell
from hardware.tasks import get_task

table = ObjectPrior.matches
out = {}
for task in ("rope", "tshirt", "granular"):
    cell = make_cell(task, 100000); cam = FakeCamera(cell, seed=0); cam.connect()
    seg = Open3DSegmenter(get_task(task), load_cell())
    frames = [cam.capture() for _ in range(3)]
    for f in frames: seg.segment(f)
    res = {"table": [], "hsv": []}
    for i in range(40):
        for which in (("table", "hsv") if i % 2 else ("hsv", "table")):
            ObjectPrior.matches = table if which == "table" else ObjectPrior.matches_hsv
            t0 = time.perf_counter(); r = seg.segment(frames[i % 3]); res[which].append((time.perf_counter() - t0) * 1e3)
    ObjectPrior.matches = table
    out[task] = {k: round(statistics.median(v[2:]), 1) for k, v in res.items()}
    cam.disconnect()
print(json.dumps({"segment_ms": out, "load": round(os.getloadavg()[0], 2)}))
