"""Would a pixel-strided frame make segmentation fast enough without costing accuracy? (issue 16)

    .venv/bin/python benchmarks/segmentation_stride.py              # 24 frames, stride 2, one JSON object
    .venv/bin/python benchmarks/segmentation_stride.py --frames 12 --stride 3

The frames are those of the segmentation accuracy test (tests/hardware/test_segmentation.py): seeded
states of each task, before and after an expert step, through two FakeCameras with distractors and
noise. Each frame is segmented at full resolution and after keeping every --stride-th pixel in both
directions (the intrinsics divided by the stride, so every kept pixel back-projects to the same
point); the strided mask is spread back to full resolution. Per task: the object-mask IoU against the
camera's ground truth, the median time of each (interleaved, 3 repeats a frame), the object's point
count, and the 99th percentile distance from each full-resolution point to the nearest strided one
(what the policy's input loses).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

import numpy as np
from scipy.spatial import cKDTree

from hardware.cloud import RGBDFrame
from hardware.segmentation import Open3DSegmenter
from hardware.sim.camera import FakeCamera
from hardware.sim.registry import make_cell, make_expert

TASKS = ("granular", "rope", "tshirt")


def strided(frame: RGBDFrame, s: int) -> RGBDFrame:
    """Every s-th pixel in both directions, with intrinsics that keep each kept pixel's ray."""
    k = frame.intrinsics
    d, c = frame.depth[::s, ::s], frame.color[::s, ::s]
    ki = dataclasses.replace(k, width=d.shape[1], height=d.shape[0], fx=k.fx / s, fy=k.fy / s, cx=k.cx / s, cy=k.cy / s)
    return RGBDFrame(np.ascontiguousarray(c), np.ascontiguousarray(d), ki, frame.camera_to_world, frame.timestamp,
                     frame.meta)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=24, help="frames, cycling through the tasks (default 24)")
    ap.add_argument("--stride", type=int, default=2, help="keep every N-th pixel in both directions (default 2)")
    args = ap.parse_args()
    s = args.stride
    segs = {t: Open3DSegmenter(t) for t in TASKS}
    current: dict[str, object] = {}
    cams = {t: [FakeCamera(lambda t=t: current[t], seed=10 * k + TASKS.index(t)) for k in range(2)] for t in TASKS}
    res = {t: {"iou_full": [], "iou_strided": [], "ms_full": [], "ms_strided": [], "points_full": [],
               "points_strided": [], "p99_gap_mm": []} for t in TASKS}
    for i in range(args.frames):
        task = TASKS[(i // 2) % 3]
        if i % 2 == 0:
            sim = make_cell(task, 100 + i)
        else:
            sim.step(make_expert(task).annotate(sim, k=0, rng=np.random.default_rng(i)).a0, with_emd=False)
        current[task] = sim.obj
        cam = cams[task][(i // 6) % 2]
        cam.connect()
        frame, truth = cam.capture_with_truth()
        small = strided(frame, s)
        r = res[task]
        for _ in range(3):
            t0 = time.perf_counter()
            full = segs[task].segment(frame)
            t1 = time.perf_counter()
            part = segs[task].segment(small)
            t2 = time.perf_counter()
            r["ms_full"].append((t1 - t0) * 1e3)
            r["ms_strided"].append((t2 - t1) * 1e3)
        h, w = truth.shape
        spread = np.repeat(np.repeat(part.mask, s, 0), s, 1)[:h, :w]
        r["iou_full"].append(float((full.mask & truth).sum() / (full.mask | truth).sum()))
        r["iou_strided"].append(float((spread & truth).sum() / (spread | truth).sum()))
        r["points_full"].append(len(full.cloud))
        r["points_strided"].append(len(part.cloud))
        gap, _ = cKDTree(part.cloud.points).query(full.cloud.points)
        r["p99_gap_mm"].append(float(np.percentile(gap, 99) * 1e3))
    out = {}
    for t, r in res.items():
        out[t] = {"frames": len(r["iou_full"]),
                  "iou_full": {"min": min(r["iou_full"]), "mean": float(np.mean(r["iou_full"]))},
                  "iou_strided": {"min": min(r["iou_strided"]), "mean": float(np.mean(r["iou_strided"]))},
                  "ms_full": statistics.median(r["ms_full"]), "ms_strided": statistics.median(r["ms_strided"]),
                  "points_full": float(np.mean(r["points_full"])), "points_strided": float(np.mean(r["points_strided"])),
                  "p99_gap_mm": float(np.mean(r["p99_gap_mm"]))}
    import os

    print(json.dumps({"benchmark": "segmentation_stride", "stride": s, "tasks": out,
                      "load_average": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
