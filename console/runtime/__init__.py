"""The cell's runtime, no UI: the step loop (``loop``), the cell wiring (``wiring.build_cell_loop``), the
scripted stand-ins for the operator keyed by session mode (``operators``), the headless runner
(``headless.run_headless``) and the launch settings of a run (``config.RunConfig``).

Nothing is imported here, so ``console.runtime.config`` stays light for the CLI's ``--help``."""
