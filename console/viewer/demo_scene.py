"""Look at the viewer by hand: a simulated state with 8 random candidates.

    .venv/bin/python -m console.viewer.demo_scene                 # rope; open the printed URL
    .venv/bin/python -m console.viewer.demo_scene --task tshirt --mode ranking
    .venv/bin/python -m console.viewer.demo_scene --screenshot runs/viewer.png   # headless, then exit

Clicks are logged; in ranking mode the panel's buttons finish the ranking; press Ctrl-C to stop.
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from console.viewer import Viewer, ViewerEvent, ViewerState
from hardware.cloud import PointCloud
from hardware.tasks import TaskSpec, get_task


def random_candidates(task: TaskSpec, points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n (2, 3) candidates of the task's primitive: a first point on the object and a second
    one on it (fling) or 8-25 cm away (sweep, pick-and-place), inside the workspace."""
    first = points[rng.choice(len(points), n)].astype(np.float64)
    if task.primitive.value == "fling":
        second = points[rng.choice(len(points), n)].astype(np.float64)
    else:
        ang = rng.uniform(0, 2 * np.pi, n)
        dist = rng.uniform(0.08, 0.25, n)
        second = first + np.stack([np.cos(ang) * dist, np.sin(ang) * dist, np.zeros(n)], axis=1)
    cands = np.stack([first, second], axis=1)
    cands[..., 2] = np.clip(cands[..., 2], 0.0, None)
    return task.clip_to_workspace(cands.reshape(-1, 3)).reshape(n, 2, 3)


def demo_state(task_name: str = "rope", seed: int = 0, n: int = 8, mode: str = "guided") -> ViewerState:
    """The simulated cell's object as a coloured cloud (about 3000 points), n random
    candidates with random rewards, two of them unsafe, a short metrics history."""
    from hardware.sim.registry import make_cell

    task = get_task(task_name)
    rng = np.random.default_rng(seed)
    cell = make_cell(task_name, seed)
    pts, cols = cell.obj.surface_samples()
    keep = np.sort(rng.choice(len(pts), min(3000, len(pts)), replace=False))
    cloud = PointCloud(pts[keep], cols[keep])
    cands = random_candidates(task, cloud.points, n, rng)
    rewards = rng.normal(0.0, 1.0, n)
    ok = [True] * n
    reasons = [""] * n
    for i, why in zip(
        rng.choice(n, 2, replace=False),
        ("arm-table clearance 3.1 cm < 6 cm", "no IK solution for the right arm"),
        strict=True,
    ):
        ok[i], reasons[i] = False, why
    hist = [
        {"iou": v, "coverage": min(1.0, v * 1.2), "emd": 0.08 - 0.05 * v} for v in (0.07, 0.15, 0.22, 0.31)
    ]
    state = ViewerState(
        cloud=cloud, task=task, candidates=cands, rewards=rewards, safety_ok=tuple(ok), safety_reasons=tuple(reasons),
        selected=int(np.argmax(np.where(ok, rewards, -np.inf))), step=len(hist) - 1, mode=mode,
        metrics_history=hist, notes=(("Session", "demo"), ("Trial", "0")),
    )  # fmt: skip
    return state.start_ranking().replace(selected=None) if mode == "ranking" else state


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="rope", choices=("granular", "rope", "tshirt"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mode", default="guided", choices=("guided", "ranking", "autonomous", "review"))
    ap.add_argument("--host", default="127.0.0.1", help="bind address (viser has no authentication)")
    ap.add_argument("--port", type=int, default=8080)
    ap.add_argument("--screenshot", metavar="PNG", help="render once in headless Chromium, save, exit")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")

    viewer = Viewer(demo_state(args.task, args.seed, mode=args.mode), host=args.host, port=args.port)
    try:
        if args.screenshot:
            from console.viewer._browser import screenshot_viewer

            print(screenshot_viewer(viewer, args.screenshot))
            return 0

        @viewer.on_event
        def log(e: ViewerEvent) -> None:
            logging.info("%s: %s", type(e).__name__, e.state.message or getattr(e, "index", ""))

        print(f"viewer at {viewer.url}  (Ctrl-C to stop)")
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        return 0
    finally:
        viewer.close()


if __name__ == "__main__":
    raise SystemExit(main())
