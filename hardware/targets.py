"""Target shapes of the three tasks, as geometry the simulator, the metrics and
the experts all share (one definition, so the sim cannot drift from the score)."""

from __future__ import annotations

import numpy as np

from hardware.geometry import polygon_contains, sample_polygon

# Letter T for granular shaping: top bar 0.30 x 0.08 m, stem 0.08 x 0.22 m, centred at the origin.
LETTER_T = np.array(
    [
        [-0.15, 0.15],
        [0.15, 0.15],
        [0.15, 0.07],
        [0.04, 0.07],
        [0.04, -0.15],
        [-0.04, -0.15],
        [-0.04, 0.07],
        [-0.15, 0.07],
    ]
)

ROPE_LENGTH = 1.0  # metres, the closed loop's rest length
ROPE_CIRCLE_RADIUS = ROPE_LENGTH / (2 * np.pi)

# Flat T-shirt outline, neck towards +y, centred near the origin (metres, about 0.67 m sleeve to sleeve).
TSHIRT_OUTLINE = 0.8 * np.array(
    [
        [-0.22, -0.32],
        [0.22, -0.32],
        [0.22, 0.12],
        [0.36, 0.04],
        [0.42, 0.16],
        [0.18, 0.28],
        [0.07, 0.30],
        [0.0, 0.26],
        [-0.07, 0.30],
        [-0.18, 0.28],
        [-0.42, 0.16],
        [-0.36, 0.04],
        [-0.22, 0.12],
    ]
)


def polygon_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def letter_t_points(n: int = 2000, seed: int = 0) -> np.ndarray:
    """Points (n, 3) filling the letter T on the table (z = 0)."""
    xy = sample_polygon(LETTER_T, n, np.random.default_rng(seed))
    return np.column_stack([xy, np.zeros(n)]).astype(np.float32)


def in_letter_t(xy: np.ndarray) -> np.ndarray:
    return polygon_contains(LETTER_T, xy)


def circle_points(n: int = 400, radius: float = ROPE_CIRCLE_RADIUS, center=(0.0, 0.0)) -> np.ndarray:
    """Points (n, 3) evenly along a circle on the table (the rope's target)."""
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack(
        [center[0] + radius * np.cos(th), center[1] + radius * np.sin(th), np.zeros(n)]
    ).astype(np.float32)


def tshirt_points(n: int = 2000, seed: int = 0) -> np.ndarray:
    """Points (n, 3) filling the flat T-shirt outline (z = 0)."""
    xy = sample_polygon(TSHIRT_OUTLINE, n, np.random.default_rng(seed))
    return np.column_stack([xy, np.zeros(n)]).astype(np.float32)
