"""Benchmark of the viewer's scene update (figures in docs/BENCHMARKS.md, section "Viewer").

    .venv/bin/python benchmarks/viewer_update.py            # prints one JSON object
    .venv/bin/python benchmarks/viewer_update.py --updates 200 --points 3000 --candidates 8

Measures ``Viewer.update(state)`` for a stream of distinct states, each with a new cloud of
``--points`` coloured points (``--vary V``: a count that changes by up to +-V, which makes the
viewer re-create the cloud's handle), ``--candidates`` new candidates with rewards and safety verdicts,
a moving selection, a growing metrics history and a new panel message. The states are built
before timing. A websocket client stays connected and drains what the server sends, so the
server also serialises and sends every update while it is measured (as with a browser open).

Two figures: ``update_ms`` is the server-side call (what the console's thread waits for; the
target is <= 100 ms); ``delivered_ms`` runs until that client has received the last frame the
update caused (it includes viser's send window and compression).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from console.viewer.bench import bench_update  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=100)
    ap.add_argument("--points", type=int, default=3000)
    ap.add_argument("--candidates", type=int, default=8)
    ap.add_argument("--vary", type=int, default=0, help="change the point count by up to +-VARY per update")
    ap.add_argument("--json", action="store_true", help="accepted for symmetry; the output is always JSON")
    args = ap.parse_args(argv)
    print(json.dumps(bench_update(args.updates, args.points, args.candidates, args.vary), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
