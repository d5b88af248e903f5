"""Viewer benchmarks as library calls (behind ``benchmarks/viewer_update.py`` and ``deformpam bench perf``).

``bench_update`` measures ``Viewer.update(state)`` over a stream of distinct states (new cloud,
candidates with rewards and verdicts, moving selection, growing metric history) with a websocket
client connected and draining, so the server serialises and sends every update while it is timed.
``update_ms`` is the server-side call; ``delivered_ms`` runs until the client received the last frame.
"""

from __future__ import annotations

import platform
import statistics
import threading
import time

import numpy as np
import viser
from websockets.sync.client import connect

from console.viewer import Viewer, ViewerState
from hardware.cloud import PointCloud
from hardware.tasks import ROPE


def make_states(
    n_updates: int, points: int, candidates: int, vary: int = 0, seed: int = 0
) -> list[ViewerState]:
    """Distinct states; with ``vary`` > 0 the point count changes by up to +-vary each update,
    as a segmented cloud does after voxel de-duplication."""
    rng = np.random.default_rng(seed)
    base = rng.uniform((-0.25, -0.25, 0.0), (0.25, 0.25, 0.03), (points + vary, 3)).astype(np.float32)
    colors = rng.integers(0, 255, (points + vary, 3), dtype=np.uint8)
    states = []
    for k in range(n_updates):
        m = points + (int(rng.integers(-vary, vary + 1)) if vary else 0)
        cloud = PointCloud(base[:m] + rng.normal(0, 0.002, (m, 3)).astype(np.float32), colors[:m])
        cands = rng.uniform((-0.35, -0.35, 0.0), (0.35, 0.35, 0.05), (candidates, 2, 3))
        ok = rng.random(candidates) > 0.2
        states.append(
            ViewerState(
                cloud=cloud,
                task=ROPE,
                candidates=cands,
                rewards=rng.normal(size=candidates),
                safety_ok=tuple(bool(v) for v in ok),
                safety_reasons=tuple("" if v else "arm-table clearance 3 cm < 6 cm" for v in ok),
                selected=k % candidates,
                step=k % 20,
                metrics_history=[
                    {"iou": 0.1 + 0.01 * j, "coverage": 0.2, "emd": 0.05} for j in range(k % 20 + 1)
                ],
                message=f"update {k}",
            )  # fmt: skip
        )
    return states


class Drain:
    """A websocket client that reads everything the viewer sends (frames are compressed, so it
    only notes when each one arrives)."""

    def __init__(self, port: int) -> None:
        self.ws = connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
            open_timeout=10,
        )
        self.arrivals: list[float] = []
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            for _frame in self.ws:
                with self.lock:
                    self.arrivals.append(time.perf_counter())
        except Exception:
            pass

    def delivered_after(self, t0: float, quiet_s: float = 0.05, timeout_s: float = 5.0) -> float | None:
        """Arrival time of the last frame of the burst that started after ``t0`` (the burst ends
        when nothing arrives for ``quiet_s``), or None when nothing arrived."""
        deadline = time.perf_counter() + timeout_s
        while time.perf_counter() < deadline:
            with self.lock:
                after = [t for t in self.arrivals if t >= t0]
            if after and time.perf_counter() - after[-1] > quiet_s:
                return after[-1]
            time.sleep(0.005)
        return None

    def close(self) -> None:
        self.ws.close()
        self.thread.join(timeout=5)


def bench_update(n_updates: int, points: int, candidates: int, vary: int = 0) -> dict:
    states = make_states(n_updates + 5, points, candidates, vary)
    viewer = Viewer(states[0], port=0)
    drain = Drain(viewer.get_port())
    try:
        time.sleep(0.5)  # let the initial scene go out
        for s in states[1:5]:  # warm-up
            viewer.update(s)
        time.sleep(0.2)
        upd, dlv = [], []
        for s in states[5:]:
            t0 = time.perf_counter()
            viewer.update(s)
            upd.append(time.perf_counter() - t0)
            arrived = drain.delivered_after(t0)
            if arrived is not None:
                dlv.append(arrived - t0)
    finally:
        drain.close()
        viewer.close()
    ms = lambda v: round(1000 * v, 2)  # noqa: E731
    return {
        "benchmark": "viewer_update",
        "points": points,
        "candidates": candidates,
        "point_count_varies_by": vary,
        "updates": n_updates,
        "update_ms": {
            "median": ms(statistics.median(upd)),
            "p90": ms(float(np.percentile(upd, 90))),
            "max": ms(max(upd)),
        },
        "delivered_ms": {
            "median": ms(statistics.median(dlv)) if dlv else None,
            "p90": ms(float(np.percentile(dlv, 90))) if dlv else None,
            "received": len(dlv),
        },
        "target_ms": 100,
        "viser": viser.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
