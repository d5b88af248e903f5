"""``deformpam run`` without ``--headless``: the Textual console and the viewer on the simulated cell."""

from __future__ import annotations

import argparse
import sys


def run_interactive(args: argparse.Namespace) -> int:
    """Start the viewer (127.0.0.1, its URL printed) and the Textual app; needs a terminal."""
    if not sys.stdin.isatty() or not sys.stdout.isatty():
        raise ValueError("the interactive console needs a terminal (stdin and stdout a TTY): add --headless")
    from console.app import ConsoleApp
    from console.headless import build_sim_loop
    from console.viewer import Viewer
    from hardware.tasks import get_task
    from sessions import open_store

    task = get_task(args.task)
    proposer, ids = None, {}
    if args.policy is not None:
        from policy import DiffusionPolicy

        proposer = DiffusionPolicy.load(args.policy, task=task)
        ids["sl"] = proposer.model_id
    if args.mode in ("ranking", "autonomous") and proposer is None:
        raise ValueError(f"--mode {args.mode} needs --policy CKPT (a policy that proposes candidates)")
    store = open_store(args.sessions)
    setup = build_sim_loop(task, store, args.mode, seed=args.seed, proposer=proposer,
                           n_candidates=args.candidates, operator="console", policy_ids=ids)
    viewer = None
    try:
        viewer = Viewer(host="127.0.0.1", port=8080)
        print(f"viewer: {viewer.url}  (session {setup.loop.session_id})", flush=True)
        setup.loop.start_trial(seed=args.seed, initial_metrics=setup.sim.metrics())
        ConsoleApp(setup.loop, viewer=viewer, mode=args.mode).run()
    finally:
        if viewer is not None:
            viewer.close()
        setup.close()
        store.close()
    print(f"recorded in {store.root} (deformpam sessions show {setup.loop.session_id})")
    return 0
