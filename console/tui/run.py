"""``deformpam run`` without ``--headless`` (and ``deformpam demo``): the Textual console and the viewer
on the simulated cell."""

from __future__ import annotations

import argparse
import sys


def run_interactive(args: argparse.Namespace) -> int:
    """``deformpam run`` in a terminal: the method the checkpoint flags name, then ``run_console``."""
    from console.cmd_run import method_from_args
    from hardware.tasks import get_task
    from sessions import open_store

    require_terminal()
    task = get_task(args.task)
    method = method_from_args(args, task.name)
    if args.mode in ("ranking", "autonomous") and method is None:
        raise ValueError(f"--mode {args.mode} needs --policy CKPT (a policy that proposes candidates)")
    store = open_store(args.sessions)
    try:
        return run_console(task, args.mode, store, method=method, seed=args.seed, n_candidates=args.candidates,
                           host=args.host, port=args.port, object_name=args.object)
    finally:
        store.close()


def require_terminal() -> None:
    if not sys.stdin.isatty() or not sys.stdout.isatty():
        raise ValueError("the interactive console needs a terminal (stdin and stdout a TTY): add --headless")


def run_console(task, mode: str, store, *, method=None, seed: int = 0, n_candidates: int = 8,
                host: str = "127.0.0.1", port: int = 8080, object_name: str | None = None) -> int:
    """Start the viewer (its URL printed; 127.0.0.1 unless ``host`` says otherwise) and the Textual app
    on a new session of the simulated cell; needs a terminal."""
    from console.runtime.wiring import build_cell_loop
    from console.tui.app import ConsoleApp
    from console.viewer import Viewer

    require_terminal()
    setup = build_cell_loop(task, store, mode, seed=seed, method=method, n_candidates=n_candidates,
                           operator="console")
    viewer = None
    try:
        viewer = Viewer(host=host, port=port)
        what = f", method {method.name}" if method is not None else ""
        print(f"viewer: {viewer.url}  (session {setup.loop.session_id}{what})", flush=True)
        if viewer.port_note:
            print(f"viewer: NOTE {viewer.port_note}; open {viewer.url}", flush=True)
        setup.loop.start_trial(seed=seed, initial_metrics=setup.sim.metrics())
        ConsoleApp(setup.loop, viewer=viewer, mode=mode, object_name=object_name).run()
    finally:
        if viewer is not None:
            viewer.close()
        setup.close()
    print(f"recorded in {store.root} (deformpam sessions --sessions {store.root} show {setup.loop.session_id})")
    return 0
