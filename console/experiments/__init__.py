"""The paper's experiment on the simulated cell, run through the product's own path: ``pipeline`` (the
stages, resumable), ``report`` (figures, table, the paper's claims checked) and ``command`` (``deformpam
experiment``, also reachable as ``deformpam bench pipeline``).

Nothing is imported here, so the command's parser stays light for ``--help``."""
