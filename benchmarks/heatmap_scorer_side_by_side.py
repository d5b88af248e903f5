"""heatmap-pam's propose + score, serial against side by side (docs/decisions/0095), interleaved A/B.

    .venv/bin/python benchmarks/heatmap_scorer_side_by_side.py --task tshirt     # one JSON line
    .venv/bin/python benchmarks/heatmap_scorer_side_by_side.py --task rope --repeats 60

"serial" is the path before decision 0095: the DPO head encodes and scores after the proposal, on the
caller's thread, and the SL head's per-point features are computed again for its score. "side by side"
is the current one: the DPO head encodes beside the proposal and scores on the reward's worker thread,
and the SL head's features come from its proposal. Both run on the shipped checkpoints
(``policy/checkpoints/TASK/heatmap`` and ``heatmap-dpo``), one torch thread each, on the same toy cloud
and seeds, alternating every repeat; medians after a warm-up. The rewards are the same either way
(tests/policy/test_heatmap.py).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from deformpam_toys import sheet_cloud
from policy.heatmap import HeatmapPolicy
from policy.methods import build_method


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="tshirt", choices=["rope", "tshirt"], help="shipped heatmap-pam models")
    ap.add_argument("--repeats", type=int, default=40, help="timed decisions of each kind (default 40)")
    ap.add_argument("--warmup", type=int, default=3, help="untimed decisions of each kind first (default 3)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ck = f"policy/checkpoints/{args.task}"
    method = build_method("heatmap-pam", {"heatmap": f"{ck}/heatmap", "heatmap-dpo": f"{ck}/heatmap-dpo"},
                          device="cpu")
    cloud = sheet_cloud(seed=0)
    cached = HeatmapPolicy.features

    def recomputed(self, state):  # the features computed again for every use, as before 0095
        state.derived.clear()
        return cached(self, state)

    rows: dict[str, list[dict[str, float]]] = {"serial": [], "side_by_side": []}
    load0 = os.getloadavg()[0]
    try:
        for r in range(args.warmup + args.repeats):
            for kind in rows:
                method.scorer.parallel = kind == "side_by_side"
                HeatmapPolicy.features = cached if kind == "side_by_side" else recomputed
                t0 = time.perf_counter()
                scored = method.propose_and_score(cloud, 8, seed=r)
                total = (time.perf_counter() - t0) * 1e3
                if r >= args.warmup:
                    rows[kind].append({"total": total, **scored.timings_ms})
    finally:
        HeatmapPolicy.features = cached
        method.scorer.close()
    med = {k: {p: round(statistics.median(x[p] for x in v), 2) for p in ("total", "propose", "score")}
           for k, v in rows.items()}
    print(json.dumps({"task": args.task, "repeats": args.repeats, "threads": 1, "ms": med,
                      "speedup": round(med["serial"]["total"] / med["side_by_side"]["total"], 3),
                      "load_average": {"start": round(load0, 2), "end": round(os.getloadavg()[0], 2)}}))


if __name__ == "__main__":
    main()
