"""The segmenter's outlier step: the statistical rule on every point, or only in rough image patches? (issue 16)

    .venv/bin/python benchmarks/segmentation_outliers.py               # 2 seeds a task, one JSON object
    .venv/bin/python benchmarks/segmentation_outliers.py --seeds 3 --repeats 5

Frames: seeded states of each task before and after expert steps (a flattened T-shirt has 2-3x the points
of a crumpled one), through a FakeCamera with distractors and depth noise. Each frame is segmented twice
per repeat, interleaved, with ``outlier_scope="all"`` (open3d's statistical outlier removal on every
object point) and ``"rough"`` (the same rule on the points of rough depth-image patches only, the
default), and without the step (``outlier_std=0``) for reference. The same frame with simulated flying pixels is segmented too: half of the pixels beside a
depth step of at least 1 cm return a depth between the two surfaces, as time-of-flight and stereo
cameras do at object edges (the FakeCamera has none of its own).

Per task and scope: the outlier step's median ms, the points kept, the object-mask IoU against the
camera's ground truth (clean frames), the share of kept points more than 4 mm from the clean object
surface (flying-pixel frames: what the step is for), and how many points the two scopes decide
differently.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics

import numpy as np
from scipy.spatial import cKDTree

from hardware.cloud import RGBDFrame
from hardware.segmentation import Open3DSegmenter
from hardware.sim.camera import FakeCamera
from hardware.sim.registry import make_cell, make_expert

TASKS = {"tshirt": (0, 2, 4), "rope": (0, 6), "granular": (0, 6)}  # expert steps before each frame
OFF_SURFACE_M = 0.004


def with_flying_pixels(frame: RGBDFrame, rng: np.random.Generator, step: float = 0.01) -> RGBDFrame:
    """Half of the pixels with a 4-neighbour >= ``step`` deeper or shallower return a depth between the two."""
    z = frame.depth.astype(np.float64)
    h, w = z.shape
    pad = np.full((h + 2, w + 2), np.nan)
    pad[1:-1, 1:-1] = z
    out = z.copy()
    for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb = pad[1 + dr:1 + dr + h, 1 + dc:1 + dc + w]
        edge = np.isfinite(z) & np.isfinite(nb) & (np.abs(nb - z) >= step) & (out == z)
        fly = edge & (rng.random(z.shape) < 0.5)
        u = rng.uniform(0.2, 0.8, size=z.shape)
        out[fly] = z[fly] + u[fly] * (nb[fly] - z[fly])
    return dataclasses.replace(frame, depth=out.astype(np.float32))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=2, help="initial states per task (default 2)")
    ap.add_argument("--repeats", type=int, default=3, help="timed segmentations per frame and scope (default 3)")
    args = ap.parse_args()
    scopes = ("all", "rough", "none")
    out = {}
    for task, steps in TASKS.items():
        segs = {"all": Open3DSegmenter(task, outlier_scope="all"), "rough": Open3DSegmenter(task),
                "none": Open3DSegmenter(task, outlier_std=0.0)}
        current: dict[str, object] = {}
        cam = FakeCamera(lambda current=current: current["obj"], seed=3)
        cam.connect()
        expert = make_expert(task)
        r = {s: {"ms": [], "points": [], "iou": [], "off_surface": []} for s in scopes}
        differ, frames = [], 0
        for seed in range(200, 200 + args.seeds):
            sim, done = make_cell(task, seed), 0
            for n in steps:
                while done < n:
                    sim.step(expert.annotate(sim, k=0, rng=np.random.default_rng(done)).a0, with_emd=False)
                    done += 1
                current["obj"] = sim.obj
                frame, truth = cam.capture_with_truth()
                surface = cKDTree(frame.to_point_cloud(mask=truth).points)
                flying = with_flying_pixels(frame, np.random.default_rng(seed * 100 + n))
                frames += 1
                masks = {}
                for _ in range(args.repeats):
                    for s in scopes:
                        g = segs[s].segment(frame)
                        r[s]["ms"].append(g.timings_ms["outliers"])
                        masks[s] = g.mask
                for s in scopes:
                    g = segs[s].segment(flying)
                    r[s]["points"].append(len(g.cloud))
                    r[s]["iou"].append(float((masks[s] & truth).sum() / (masks[s] | truth).sum()))
                    r[s]["off_surface"].append(float((surface.query(g.cloud.points)[0] > OFF_SURFACE_M).mean()))
                differ.append(int((masks["all"] != masks["rough"]).sum()))
        out[task] = {"frames": frames, "points_differ_clean": statistics.median(differ)} | {
            s: {"outlier_ms": round(statistics.median(v["ms"]), 2), "points": round(float(np.mean(v["points"]))),
                "iou_clean": round(float(np.mean(v["iou"])), 4),
                "off_surface_flying": round(float(np.mean(v["off_surface"])), 4)} for s, v in r.items()}
        out[task]["ratio_all_over_rough"] = round(out[task]["all"]["outlier_ms"] / out[task]["rough"]["outlier_ms"], 2)
    print(json.dumps({"benchmark": "segmentation_outliers", "tasks": out, "load_average": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
