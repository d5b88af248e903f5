"""Small geometric types shared across the hardware layer."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Box:
    """Axis-aligned box in the world frame (metres)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def contains(self, p: np.ndarray, tol: float = 0.0) -> np.ndarray:
        p = np.asarray(p)
        lo, hi = np.asarray(self.lo) - tol, np.asarray(self.hi) + tol
        return np.all((p >= lo) & (p <= hi), axis=-1)

    def clip(self, p: np.ndarray) -> np.ndarray:
        return np.clip(p, self.lo, self.hi)

    @property
    def size(self) -> np.ndarray:
        return np.asarray(self.hi) - np.asarray(self.lo)

    @property
    def center(self) -> np.ndarray:
        return (np.asarray(self.hi) + np.asarray(self.lo)) / 2


@dataclass(frozen=True)
class Frame2D:
    """A square top-down region of the table where metrics are computed.

    center: (x, y) metres; size: side length in metres; resolution: cells per side.
    """

    center: tuple[float, float]
    size: float
    resolution: int = 100

    @property
    def cell(self) -> float:
        return self.size / self.resolution

    @property
    def origin(self) -> np.ndarray:
        return np.asarray(self.center) - self.size / 2


def polygon_contains(poly: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon test, vectorised over points. poly: (V, 2); xy: (N, 2)."""
    x, y = xy[:, 0:1], xy[:, 1:2]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    cond = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (cond & (x < xint)).sum(axis=1) % 2 == 1


def sample_polygon(poly: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniformly inside a polygon (rejection sampling over its bounding box)."""
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    out: list[np.ndarray] = []
    have = 0
    while have < n:
        cand = rng.uniform(lo, hi, size=(max(2 * n, 64), 2))
        keep = cand[polygon_contains(poly, cand)]
        out.append(keep)
        have += len(keep)
    return np.concatenate(out)[:n]


def rotate_xy(xy: np.ndarray, angle: float, about: np.ndarray | None = None) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    if about is None:
        return xy @ rot.T
    return (xy - about) @ rot.T + about
