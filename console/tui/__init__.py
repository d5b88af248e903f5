"""The operator's Textual console on the cell loop: ``app`` (``ConsoleApp``), ``keys`` (every binding and
when it applies), ``screens`` (questions, the key list, the read-only review), ``widgets`` (status line,
metric plot) and ``run`` (the console and the viewer launched from a ``console.runtime.config.RunConfig``).

Nothing is imported here: Textual loads with ``console.tui.app``."""
