"""``deformpam run`` without ``--headless`` (and ``deformpam demo``): the Textual console and the viewer
on the simulated cell, launched from a ``RunConfig``."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

from hardware.errors import UsageError

if TYPE_CHECKING:
    from console.runtime.config import RunConfig


def run_interactive(config: RunConfig) -> int:
    """``deformpam run`` in a terminal: the method the config's checkpoints make, then ``run_console``."""
    from sessions import open_store

    require_terminal()
    method = config.build_method()
    store = open_store(config.sessions)
    try:
        return run_console(config, store, method=method)
    finally:
        store.close()


def require_terminal() -> None:
    if not sys.stdin.isatty() or not sys.stdout.isatty():
        raise UsageError("the interactive console needs a terminal (stdin and stdout a TTY): add --headless")


def run_console(config: RunConfig, store, *, method=None) -> int:
    """Start the viewer (its URL printed; ``config.host``, 127.0.0.1 by default) and the Textual app on a
    new session of the simulated cell in ``store``; ``method``: the config's, already built (None: no
    proposer). Needs a terminal."""
    from console.runtime.wiring import build_cell_loop
    from console.tui.app import ConsoleApp
    from console.viewer import Viewer
    from hardware.tasks import get_task

    require_terminal()
    task = get_task(config.task)
    setup = build_cell_loop(task, store, config.mode, seed=config.seed, method=method,
                            n_candidates=config.n_candidates, operator="console",
                            record_frames=config.record_frames)
    viewer = None
    try:
        viewer = Viewer(host=config.host, port=config.port)
        what = f", method {method.name}" if method is not None else ""
        print(f"viewer: {viewer.url}  (session {setup.loop.session_id}{what})", flush=True)
        if viewer.port_note:
            print(f"viewer: NOTE {viewer.port_note}; open {viewer.url}", flush=True)
        setup.loop.start_trial(seed=config.seed, initial_metrics=setup.sim.metrics())
        ConsoleApp(setup.loop, viewer=viewer, mode=config.mode, object_name=config.object_name).run()
    finally:
        if viewer is not None:
            viewer.close()
        setup.close()
    print(f"recorded in {store.root} (deformpam sessions --sessions {store.root} show {setup.loop.session_id})")
    return 0
