"""Geometry and colours of the candidate glyphs, as arrays (no viser here).

Every candidate is drawn from three batched meshes that hold one instance per candidate
(or two, for markers of a fling): a sphere ``markers`` mesh, a cylinder ``shafts`` mesh and a
cone ``heads`` mesh. Batched meshes are clickable per instance in viser (``instance_index``)
and updating their instance arrays is far cheaper than re-creating one mesh per glyph.

Sweep and pick-and-place: a sphere at the start, a shaft and a cone ending at the end point.
Fling: a grasp sphere at each of the two points, joined by a thin shaft (no cone).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from hardware.primitives import PrimitiveKind

GREY = np.array([150, 150, 150], np.uint8)  # failed the safety check
NEUTRAL = np.array([60, 120, 230], np.uint8)  # no rewards to colour by
HIGHLIGHT = np.array([255, 0, 200], np.uint8)  # the selected candidate's halo
PICK = np.array([255, 140, 0], np.uint8)  # operator-picked points
REWARD_CMAP = "viridis"
HEIGHT_CMAP = "copper"

# Sizes in metres, tuned for table-top objects seen from about 1.2 m.
MARKER_R = 0.012
GRASP_R = 0.016
SHAFT_R = 0.005
LINE_R = 0.0035
HEAD_LEN = 0.035
HEAD_R = 0.014
HALO_SCALE = 1.4  # halo radius / (thickened) marker radius
LABEL_LIFT = 0.045


@lru_cache(maxsize=4)
def _lut(name: str) -> np.ndarray:
    """A 256-entry uint8 RGB table of a matplotlib colour map (imported on first use)."""
    from matplotlib import colormaps

    return (colormaps[name](np.linspace(0.0, 1.0, 256))[:, :3] * 255 + 0.5).astype(np.uint8)


def colormap(name: str, values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """uint8 (N, 3) colours of ``values`` on colour map ``name`` over [lo, hi]."""
    v = np.asarray(values, dtype=np.float64)
    span = hi - lo
    f = np.full(v.shape, 0.5) if span <= 1e-12 else np.clip((v - lo) / span, 0.0, 1.0)
    return _lut(name)[np.round(f * 255).astype(int)]


def srgb_to_linear(colors: np.ndarray) -> np.ndarray:
    """uint8 sRGB -> uint8 linear RGB. viser's client reads batched-mesh instance colours as
    linear (three.js ``Color.setRGB`` in the working colour space) and converts to sRGB on
    output, which washes colours out; sending linear values makes the screen show ``colors``."""
    c = np.asarray(colors, dtype=np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return np.round(lin * 255.0).astype(np.uint8)


def colorbar(name: str = REWARD_CMAP, width: int = 256, height: int = 14) -> np.ndarray:
    """A horizontal colour bar image (height, width, 3) uint8 for the legend."""
    row = colormap(name, np.linspace(0, 1, width), 0.0, 1.0)
    return np.repeat(row[None], height, axis=0)


def reward_range(rewards: np.ndarray | None) -> tuple[float, float] | None:
    if rewards is None or len(rewards) == 0:
        return None
    return float(np.min(rewards)), float(np.max(rewards))


def candidate_colors(rewards: np.ndarray | None, unsafe: np.ndarray) -> np.ndarray:
    """uint8 (n, 3): reward on the colour map (min..max of this set), grey where unsafe,
    one neutral colour when there are no rewards."""
    n = len(unsafe)
    if rewards is None:
        cols = np.tile(NEUTRAL, (n, 1))
    else:
        lo, hi = reward_range(rewards) or (0.0, 1.0)
        cols = colormap(REWARD_CMAP, rewards, lo, hi)
    cols = cols.copy()
    cols[np.asarray(unsafe, bool)] = GREY
    return cols


def height_colors(points: np.ndarray) -> np.ndarray:
    """uint8 (P, 3) colours by z over the cloud's own z range."""
    z = np.asarray(points)[:, 2]
    if len(z) == 0:
        return np.zeros((0, 3), np.uint8)
    return colormap(HEIGHT_CMAP, z, float(z.min()), float(z.max()))


def quat_z_to(d: np.ndarray) -> np.ndarray:
    """wxyz quaternions (N, 4) rotating +z onto the unit vectors ``d`` (N, 3)."""
    d = np.asarray(d, dtype=np.float64)
    z = np.array([0.0, 0.0, 1.0])
    c = d @ z
    axis = np.cross(np.broadcast_to(z, d.shape), d)
    q = np.concatenate([(1.0 + c)[:, None], axis], axis=1)
    flip = c < -1.0 + 1e-9  # opposite directions: half a turn about x
    q[flip] = (0.0, 1.0, 0.0, 0.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


@dataclass(frozen=True)
class GlyphLayout:
    """Instance arrays of the three batched meshes for one candidate set.

    markers_of[j] is the candidate of marker instance j (shafts and heads: instance i = candidate i).
    """

    marker_pos: np.ndarray  # (m, 3)
    marker_scale: np.ndarray  # (m,)
    markers_of: np.ndarray  # (m,) int
    shaft_pos: np.ndarray  # (n, 3) base of each shaft
    shaft_wxyz: np.ndarray  # (n, 4)
    shaft_scale: np.ndarray  # (n, 3) radius, radius, length
    head_pos: np.ndarray  # (n, 3) base of each cone
    head_wxyz: np.ndarray  # (n, 4)
    head_scale: np.ndarray  # (n, 3)
    label_pos: np.ndarray  # (n, 3)
    has_heads: bool


def layout(candidates: np.ndarray, kind: PrimitiveKind, selected: int | None = None) -> GlyphLayout:
    """Where each candidate's pieces go; the selected one is drawn thicker."""
    c = np.asarray(candidates, dtype=np.float64).reshape(-1, 2, 3)
    n = len(c)
    a, b = c[:, 0], c[:, 1]
    vec = b - a
    length = np.linalg.norm(vec, axis=1)
    d = np.where(length[:, None] > 1e-9, vec / np.maximum(length, 1e-9)[:, None], [0.0, 0.0, 1.0])
    wxyz = quat_z_to(d)
    thick = np.ones(n)
    if selected is not None:
        thick[selected] = 1.6
    if kind is PrimitiveKind.FLING:
        marker_pos = c.reshape(-1, 3)
        marker_scale = np.repeat(GRASP_R * thick, 2)
        markers_of = np.repeat(np.arange(n), 2)
        r = LINE_R * thick
        shaft_scale = np.stack([r, r, np.maximum(length, 1e-4)], axis=1)
        head_len = np.zeros(n)
        has_heads = False
    else:
        marker_pos = a
        marker_scale = MARKER_R * thick
        markers_of = np.arange(n)
        head_len = np.minimum(HEAD_LEN, 0.6 * length)
        r = SHAFT_R * thick
        shaft_scale = np.stack([r, r, np.maximum(length - head_len, 1e-4)], axis=1)
        has_heads = True
    head_pos = b - d * head_len[:, None]
    hr = HEAD_R * thick
    head_scale = np.stack([hr, hr, np.maximum(head_len, 1e-4)], axis=1)
    label_pos = (a + b) / 2 + np.array([0.0, 0.0, LABEL_LIFT])
    return GlyphLayout(
        marker_pos=marker_pos.astype(np.float32),
        marker_scale=marker_scale.astype(np.float32),
        markers_of=markers_of,
        shaft_pos=a.astype(np.float32),
        shaft_wxyz=wxyz.astype(np.float32),
        shaft_scale=shaft_scale.astype(np.float32),
        head_pos=head_pos.astype(np.float32),
        head_wxyz=wxyz.astype(np.float32),
        head_scale=head_scale.astype(np.float32),
        label_pos=label_pos.astype(np.float32),
        has_heads=has_heads,
    )


# ----- unit meshes ----------------------------------------------------------------------
@lru_cache(maxsize=1)
def unit_sphere(rings: int = 10, segments: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A UV sphere of radius 1: vertices (V, 3) float32, faces (F, 3) uint32."""
    th = np.linspace(0, np.pi, rings + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack(
        [
            np.outer(np.sin(th), np.cos(ph)),
            np.outer(np.sin(th), np.sin(ph)),
            np.outer(np.cos(th), np.ones_like(ph)),
        ],
        axis=-1,
    ).reshape(-1, 3)
    verts = np.concatenate([[[0, 0, 1]], ring, [[0, 0, -1]]])
    top, bottom = 0, len(verts) - 1
    faces = []
    for s in range(segments):
        faces.append((top, 1 + s, 1 + (s + 1) % segments))
    for r in range(rings - 2):
        for s in range(segments):
            i0 = 1 + r * segments + s
            i1 = 1 + r * segments + (s + 1) % segments
            j0, j1 = i0 + segments, i1 + segments
            faces += [(i0, j0, i1), (i1, j0, j1)]
    last = 1 + (rings - 2) * segments
    for s in range(segments):
        faces.append((last + s, bottom, last + (s + 1) % segments))
    return verts.astype(np.float32), np.asarray(faces, np.uint32)


def _ring(z: float, segments: int) -> np.ndarray:
    ph = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    return np.stack([np.cos(ph), np.sin(ph), np.full_like(ph, z)], axis=1)


@lru_cache(maxsize=1)
def unit_cylinder(segments: int = 14) -> tuple[np.ndarray, np.ndarray]:
    """Radius 1, from z = 0 to z = 1, capped."""
    verts = np.concatenate([_ring(0.0, segments), _ring(1.0, segments), [[0, 0, 0], [0, 0, 1]]])
    c0, c1 = 2 * segments, 2 * segments + 1
    faces = []
    for s in range(segments):
        t = (s + 1) % segments
        faces += [
            (s, t, segments + s),
            (t, segments + t, segments + s),
            (c0, t, s),
            (c1, segments + s, segments + t),
        ]
    return verts.astype(np.float32), np.asarray(faces, np.uint32)


@lru_cache(maxsize=1)
def unit_cone(segments: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Base radius 1 at z = 0, apex at z = 1, capped."""
    verts = np.concatenate([_ring(0.0, segments), [[0, 0, 1], [0, 0, 0]]])
    apex, base = segments, segments + 1
    faces = []
    for s in range(segments):
        t = (s + 1) % segments
        faces += [(s, t, apex), (base, t, s)]
    return verts.astype(np.float32), np.asarray(faces, np.uint32)


def box_edges(lo, hi) -> np.ndarray:
    """The 12 edges of an axis-aligned box as line segments (12, 2, 3) float32."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]
    return corners[np.array(edges)].astype(np.float32)
