"""Where candidate labels go so that they do not pile up (no viser here).

Eight candidates of one step often cluster on the object, and a label at each glyph's middle
then sits on top of its neighbours'. ``spread_labels`` keeps each label at its anchor when it
is free and otherwise moves it, deterministically, to the nearest free spot on rings around
the anchor; the viewer joins a moved label to its glyph with a thin leader line, so the
operator still sees which glyph it names.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

LABEL_SPACING = 0.05  # m, in the table plane: about one label's height plus a gap at ~1.2 m
RING_ANGLES = 12  # tries per ring; the first points away from the default camera (+y)
MAX_RINGS = 64  # far enough that a free spot always exists for a step's candidates


def spread_labels(
    anchors: np.ndarray,
    spacing: float = LABEL_SPACING,
    order: Sequence[int] | None = None,
) -> np.ndarray:
    """Label positions (n, 3) float32, pairwise at least ``spacing`` apart in xy.

    anchors: (n, 3) where each label would go on its own. order: which labels are placed
    first and so keep their anchor (default: index order; the viewer puts the selected one
    first). The result depends only on the inputs, so a re-render never makes labels jump.
    z is kept from the anchor: the spacing is measured in the table plane, which is what the
    default camera looks down on.
    """
    a = np.asarray(anchors, dtype=np.float64).reshape(-1, 3)
    n = len(a)
    if spacing <= 0:
        raise ValueError(f"spacing must be > 0, got {spacing}")
    idx = list(range(n)) if order is None else [int(i) for i in order]
    if sorted(idx) != list(range(n)):
        raise ValueError(f"order must be a permutation of 0..{n - 1}, got {list(order or ())}")
    ang = np.pi / 2 + 2 * np.pi * np.arange(RING_ANGLES) / RING_ANGLES
    dirs = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    out = a.copy()
    placed: list[np.ndarray] = []
    need = spacing * (1 - 1e-9)
    for i in idx:
        tries = [a[i, :2]] + [a[i, :2] + r * spacing * d for r in range(1, MAX_RINGS + 1) for d in dirs]
        for p in tries:
            if all(np.hypot(*(p - q)) >= need for q in placed):
                break
        else:  # pragma: no cover - MAX_RINGS rings hold far more than a step's candidates
            raise RuntimeError("no free label spot")
        out[i, :2] = p
        placed.append(p)
    return out.astype(np.float32)


def leader_segments(
    glyphs: np.ndarray, anchors: np.ndarray, labels: np.ndarray, min_move: float = 1e-4
) -> np.ndarray:
    """Line segments (k, 2, 3) float32 from each glyph point to its label, for the labels that
    ``spread_labels`` moved off their anchor (those left in place need no leader)."""
    g = np.asarray(glyphs, dtype=np.float32).reshape(-1, 3)
    a = np.asarray(anchors, dtype=np.float32).reshape(-1, 3)
    b = np.asarray(labels, dtype=np.float32).reshape(-1, 3)
    moved = np.linalg.norm(b - a, axis=1) > min_move
    return np.stack([g[moved], b[moved]], axis=1).reshape(-1, 2, 3)
