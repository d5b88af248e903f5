"""The segmenter of this tree against the one at a git revision, on the same frames, interleaved (issue 16).

    .venv/bin/python benchmarks/segmentation_ab.py --base HEAD~1            # one JSON object
    .venv/bin/python benchmarks/segmentation_ab.py --base 2feafa4 --seeds 3 --repeats 5

Frames: seeded states of each task before and after expert steps (a flattened T-shirt has 2-3x the points
of a crumpled one), through a FakeCamera with distractors and depth noise, as in
``segmentation_outliers.py``. ``hardware/segmentation.py`` at ``--base`` is loaded beside the tree's
module; each frame is segmented by both in turn per repeat, each segmenter kept across the frames of a
task (so its table plane is fitted once and reused, as in the console's loop; one untimed call first).
Per task: the median ms of every phase and of the whole call for both, their ratio, and how many mask
pixels the two decide differently (0 where a change is meant to keep the result).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics

import numpy as np
from at_revision import module_at  # beside this script

from hardware.segmentation import Open3DSegmenter
from hardware.sim.camera import FakeCamera
from hardware.sim.registry import make_cell, make_expert

TASKS = {"tshirt": (0, 2, 4), "rope": (0, 6), "granular": (0, 6)}  # expert steps before each frame


def load_at(rev: str):
    """``hardware.segmentation`` as it was at ``rev`` (a module of its own; it imports today's helpers)."""
    return module_at(rev, "hardware/segmentation.py", "segmentation_base")


def frames(task: str, seeds: int):
    current: dict[str, object] = {}
    cam = FakeCamera(lambda: current["obj"], seed=3)
    cam.connect()
    expert = make_expert(task)
    for seed in range(200, 200 + seeds):
        sim, done = make_cell(task, seed), 0
        for steps in TASKS[task]:
            while done < steps:
                sim.step(expert.annotate(sim, k=0, rng=np.random.default_rng(done)).a0, with_emd=False)
                done += 1
            current["obj"] = sim.obj
            yield cam.capture()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", required=True, help="git revision whose segmenter is the baseline")
    ap.add_argument("--seeds", type=int, default=2, help="initial states per task (default 2)")
    ap.add_argument("--repeats", type=int, default=3, help="timed segmentations per frame and side (default 3)")
    args = ap.parse_args()
    base_mod = load_at(args.base)
    out = {"base": args.base, "seeds": args.seeds, "repeats": args.repeats, "load": os.getloadavg()[0], "tasks": {}}
    for task in TASKS:
        sides = {"base": base_mod.Open3DSegmenter(task), "tree": Open3DSegmenter(task)}
        ms = {s: {} for s in sides}
        differ, pixels, n = 0, 0, 0
        for frame in frames(task, args.seeds):
            if n == 0:  # untimed: the colour table, the rays and the table plane are made once per segmenter
                for seg in sides.values():
                    seg.segment(frame)
            masks = {}
            for _ in range(args.repeats):
                for side, seg in sides.items():
                    r = seg.segment(frame)
                    for k, v in r.timings_ms.items():
                        ms[side].setdefault(k, []).append(v)
                    ms[side].setdefault("total", []).append(sum(r.timings_ms.values()))
                    masks[side] = r.mask
            differ += int(np.count_nonzero(masks["base"] != masks["tree"]))
            pixels += int(masks["base"].sum())
            n += 1
        med = {s: {k: round(statistics.median(v), 2) for k, v in ms[s].items()} for s in ms}
        out["tasks"][task] = {"frames": n, "median_ms": med,
                              "ratio_total": round(med["base"]["total"] / med["tree"]["total"], 3),
                              "mask_pixels_differ": differ, "mask_pixels_base": pixels}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
