"""The simulated RGB-D camera: renders the cell the way the real camera would see it.

The fake camera exists so the whole observe → segment → act path runs without hardware:
it returns an unsegmented ``RGBDFrame`` (table, floor, distractor clutter and the
object together), so the segmenter is exercised exactly as on the real cell.

Rendering is split by cost. The static scene (table top, floor, distractors) is ray-cast
analytically once per camera, at the first ``connect()``. Each capture then only
z-buffer-splats the object's ``surface_samples()`` over that background and adds
seeded depth noise, which keeps a 640x480 capture in the tens of milliseconds.

Where the object comes from (``source``), read again at every capture:

* an object with ``surface_samples()`` (a ``SimObject``): that object;
* anything with an ``.obj`` attribute (a ``SimCell``): ``source.obj``, so the camera
  follows the cell when its object is stepped or replaced;
* a zero-argument callable returning such an object (or None);
* ``None``: an empty table.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from scipy import ndimage

from hardware.camera_spec import DEFAULT_CAMERA_SPEC, CameraSpec  # the spec a capture renders through
from hardware.cloud import CameraIntrinsics, RGBDFrame
from hardware.errors import CameraNotConnectedError, ConfigError, InvalidCloudError
from hardware.tasks import TABLE, TASKS

FLOOR_Z = -0.75  # the floor under the table top (m)
MAX_RANGE = 6.0  # rays longer than this give no return (depth 0), like a real sensor

_MAX_HW = 6  # largest splat half-width (px)
_DEPTH_BAND = 0.005  # samples this close behind the nearest one count as the same surface (m)
_LIGHT = np.array([0.3, -0.5, 1.0]) / np.linalg.norm([0.3, -0.5, 1.0])
_WALL_RGB = (58, 60, 64)
_PALETTE = (
    (200, 40, 40),
    (40, 90, 200),
    (40, 160, 70),
    (230, 190, 40),
    (140, 60, 170),
    (235, 120, 30),
    (30, 160, 160),
)


@runtime_checkable
class SurfaceSource(Protocol):
    """The part of ``SimObject`` the camera needs."""

    def surface_samples(self) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class Distractor:
    """A rigid clutter object standing on the table, outside every task workspace.

    kind: "box" (half-extents hx, hy, turned by yaw about z) or "cylinder" (radius).
    center: (x, y) of its footprint (m); height: top above the table (m); color: RGB.
    """

    kind: str
    center: tuple[float, float]
    height: float
    color: tuple[int, int, int]
    half_extents: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0
    radius: float = 0.0

    @property
    def footprint_radius(self) -> float:
        return float(np.hypot(*self.half_extents)) if self.kind == "box" else self.radius

    def corners(self) -> np.ndarray:
        """The 8 corners (8, 3) of a box enclosing it, for visibility checks."""
        r = self.footprint_radius
        cx, cy = self.center
        z0 = TABLE.hi[2]
        return np.array([[cx + sx * r, cy + sy * r, z0 + sz * self.height]
                         for sx in (-1, 1) for sy in (-1, 1) for sz in (0, 1)])


def _make_distractors(spec: CameraSpec, n: int, rng: np.random.Generator) -> tuple[Distractor, ...]:
    """Place up to ``n`` seeded clutter objects on visible table outside all workspaces."""
    table_lo, table_hi = np.asarray(TABLE.lo[:2]), np.asarray(TABLE.hi[:2])
    spaces = [(np.asarray(t.workspace.lo[:2]), np.asarray(t.workspace.hi[:2])) for t in TASKS.values()]
    placed: list[Distractor] = []
    for _ in range(400 * max(n, 1)):
        if len(placed) >= n:
            break
        color = _PALETTE[int(rng.integers(len(_PALETTE)))]
        if rng.random() < 0.5:
            d = Distractor("box", (0.0, 0.0), float(rng.uniform(0.03, 0.10)), color,
                           half_extents=(float(rng.uniform(0.02, 0.045)), float(rng.uniform(0.02, 0.045))),
                           yaw=float(rng.uniform(0, np.pi)))
        else:
            d = Distractor("cylinder", (0.0, 0.0), float(rng.uniform(0.05, 0.12)), color,
                           radius=float(rng.uniform(0.025, 0.045)))
        r = d.footprint_radius
        c = rng.uniform(table_lo + r + 0.02, table_hi - r - 0.02)
        if any(np.all(c > lo - r - 0.03) and np.all(c < hi + r + 0.03) for lo, hi in spaces):
            continue
        if any(np.hypot(*(c - np.asarray(o.center))) < r + o.footprint_radius + 0.02 for o in placed):
            continue
        d = Distractor(d.kind, (float(c[0]), float(c[1])), d.height, d.color, d.half_extents, d.yaw, d.radius)
        if spec.sees(d.corners(), margin_px=4).all():
            placed.append(d)
    return tuple(placed)


def _shade(rgb, normal: np.ndarray) -> np.ndarray:
    lam = np.clip(normal @ _LIGHT, 0.0, 1.0)
    return np.asarray(rgb, dtype=np.float64) * (0.45 + 0.55 * lam)[:, None]


def _table_rgb(xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Light wood with a faint grain, fixed to the table (not the pixels) so views agree."""
    p1, p2 = rng.uniform(0, 2 * np.pi, 2)
    speckle = rng.uniform(-1.0, 1.0, (256, 256))
    x, y = xy[:, 0], xy[:, 1]
    grain = np.sin(2 * np.pi * (y * 22.0 + 0.5 * np.sin(2 * np.pi * x * 1.1 + p1) + 0.08 * np.sin(x * 40 + p2)))
    ix = np.floor(x / 0.004).astype(np.int64) % 256
    iy = np.floor(y / 0.004).astype(np.int64) % 256
    gain = 1.0 + 0.025 * grain + 0.02 * speckle[ix, iy]
    return np.array([182.0, 160.0, 130.0]) * gain[:, None]


def _floor_rgb(xy: np.ndarray) -> np.ndarray:
    tile = (np.floor(xy[:, 0] / 0.5) + np.floor(xy[:, 1] / 0.5)) % 2
    return np.array([92.0, 94.0, 100.0]) * (1.0 + 0.08 * tile)[:, None]


def _hit_box(o: np.ndarray, d: np.ndarray, b: Distractor) -> tuple[np.ndarray, np.ndarray]:
    """Ray depth (inf on miss) and world normals against a yawed box, slab method."""
    c, s = np.cos(b.yaw), np.sin(b.yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # box → world
    z0 = TABLE.hi[2]
    centre = np.array([b.center[0], b.center[1], z0 + b.height / 2])
    half = np.array([b.half_extents[0], b.half_extents[1], b.height / 2])
    ol = (o - centre) @ rot  # ray origin in the box frame
    dl = d @ rot
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dl
        t1, t2 = (-half - ol) * inv, (half - ol) * inv
    tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
    tmin = np.nan_to_num(tmin, nan=-np.inf)
    tmax = np.nan_to_num(tmax, nan=np.inf)
    t_near, t_far = tmin.max(axis=1), tmax.min(axis=1)
    hit = (t_near <= t_far) & (t_near > 0)
    axis = tmin.argmax(axis=1)
    n_local = np.zeros_like(dl)
    n_local[np.arange(len(dl)), axis] = -np.sign(dl[np.arange(len(dl)), axis])
    return np.where(hit, t_near, np.inf), n_local @ rot.T


def _hit_cylinder(o: np.ndarray, d: np.ndarray, cyl: Distractor) -> tuple[np.ndarray, np.ndarray]:
    """Ray depth (inf on miss) and world normals against an upright capped cylinder."""
    z0 = TABLE.hi[2]
    top = z0 + cyl.height
    oc = o[:2] - np.asarray(cyl.center)
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2.0 * (oc[0] * d[:, 0] + oc[1] * d[:, 1])
    cc = oc @ oc - cyl.radius**2
    disc = b * b - 4 * a * cc
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / (2 * a)
    z_side = o[2] + t_side * d[:, 2]
    t_side = np.where((disc >= 0) & (t_side > 0) & (z_side >= z0) & (z_side <= top), t_side, np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        t_cap = (top - o[2]) / d[:, 2]
    cap_xy = o[:2] + t_cap[:, None] * d[:, :2] - np.asarray(cyl.center)
    t_cap = np.where((t_cap > 0) & (np.einsum("ij,ij->i", cap_xy, cap_xy) <= cyl.radius**2), t_cap, np.inf)
    t = np.minimum(t_side, t_cap)
    side_xy = o[:2] + np.nan_to_num(t_side, posinf=0.0)[:, None] * d[:, :2] - np.asarray(cyl.center)
    n = np.zeros_like(d)
    n[:, :2] = side_xy / cyl.radius
    n[t_cap <= t_side] = (0.0, 0.0, 1.0)
    return t, n


@dataclass(frozen=True, eq=False)
class _Background:
    depth: np.ndarray  # float32 (H*W,), inf where there is no return
    color: np.ndarray  # uint8 (H*W, 3)


@functools.lru_cache(maxsize=4)
def _render_background(spec: CameraSpec, distractors: tuple[Distractor, ...], seed: int) -> _Background:
    """Ray-cast the static scene; depth is along the optical axis (unit-depth rays).

    Cached (read-only arrays) because it costs a few hundred ms and many cameras share a
    scene: one per trial, or one per test.
    """
    rng = np.random.default_rng([seed, 2])
    k = spec.intrinsics
    pose = spec.extrinsic()
    u, v = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height, dtype=np.float64))
    rays_cam = np.stack([((u - k.cx) / k.fx).ravel(), ((v - k.cy) / k.fy).ravel(), np.ones(u.size)], axis=1)
    d = rays_cam @ pose[:3, :3].T  # world direction per pixel; moving t along it adds t of depth
    o = pose[:3, 3]
    n_px = d.shape[0]
    depth = np.full(n_px, np.inf)
    rgb = np.tile(np.asarray(_WALL_RGB, dtype=np.float64), (n_px, 1))

    def plane(z: float) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (z - o[2]) / d[:, 2]
        t = np.where(np.isfinite(t) & (t > 0), t, np.inf)
        return t, o[:2] + np.nan_to_num(t, posinf=0.0)[:, None] * d[:, :2]

    t_floor, xy = plane(FLOOR_Z)
    sel = t_floor < depth
    depth[sel], rgb[sel] = t_floor[sel], _floor_rgb(xy[sel])

    t_table, xy = plane(TABLE.hi[2])
    on_table = np.all((xy >= TABLE.lo[:2]) & (xy <= TABLE.hi[:2]), axis=1)
    sel = on_table & (t_table < depth)
    depth[sel], rgb[sel] = t_table[sel], _table_rgb(xy[sel], rng)

    for obj in distractors:
        # Only the pixels its enclosing box projects to can see it.
        uv, _ = spec.project(obj.corners())
        u0, v0 = np.maximum(np.floor(uv.min(axis=0)).astype(int) - 2, 0)
        u1, v1 = np.minimum(np.ceil(uv.max(axis=0)).astype(int) + 3, (k.width, k.height))
        if u0 >= u1 or v0 >= v1:
            continue
        vv, uu = np.mgrid[v0:v1, u0:u1]
        px = (vv * k.width + uu).ravel()
        t, n = _hit_box(o, d[px], obj) if obj.kind == "box" else _hit_cylinder(o, d[px], obj)
        sel = t < depth[px]
        depth[px[sel]], rgb[px[sel]] = t[sel], _shade(obj.color, n[sel])

    far = depth > MAX_RANGE
    depth[far] = np.inf
    rgb[far] = _WALL_RGB
    bg = _Background(depth.astype(np.float32), np.clip(rgb, 0, 255).astype(np.uint8))
    for arr in (bg.depth, bg.color):
        arr.flags.writeable = False
    return bg


def _resolve_source(source: Any) -> Callable[[], SurfaceSource | None]:
    if source is None:
        return lambda: None
    if isinstance(source, SurfaceSource):
        return lambda: source
    if hasattr(source, "obj"):
        return lambda: source.obj
    if callable(source):
        return source
    raise TypeError(
        f"FakeCamera source must be a SimObject, something with .obj (a SimCell), a callable "
        f"returning a SimObject, or None; got {type(source).__name__}"
    )


class FakeCamera:
    """A simulated RGB-D camera over a simulated cell, with the real camera's interface.

    source: where the object comes from, read at every capture (see the module docstring).
    spec: intrinsics and mounting pose (a cell file's camera entry).
    seed: fixes distractor placement, table texture and every capture's depth noise; the
        k-th capture of two cameras with the same seed, spec and scene is bitwise equal.
    depth_noise_std: Gaussian depth noise (m) added to every valid pixel.
    distractors / n_distractors: clutter on the table outside every task workspace, so a
        segmenter has something to reject.
    splat_radius: world-space half-size (m) of each surface sample's footprint; the pixel
        footprint shrinks with depth. At 3 mm, randomly placed samples ~3 mm apart render
        without holes (single-pixel gaps left between footprints are closed afterwards).
    clock: gives ``frame.timestamp`` (seconds); wall clock by default.
    """

    def __init__(
        self,
        source: Any = None,
        spec: CameraSpec = DEFAULT_CAMERA_SPEC,
        *,
        seed: int = 0,
        depth_noise_std: float = 0.001,
        distractors: bool = True,
        n_distractors: int = 4,
        splat_radius: float = 0.003,
        clock: Callable[[], float] = time.time,
    ):
        if depth_noise_std < 0:
            raise ConfigError(f"depth_noise_std must be >= 0, got {depth_noise_std}")
        if seed < 0:
            raise ConfigError(f"seed must be >= 0, got {seed}")
        if splat_radius < 0:
            raise ConfigError(f"splat_radius must be >= 0, got {splat_radius}")
        self._get_object = _resolve_source(source)
        self.spec = spec
        self.seed = int(seed)
        self.depth_noise_std = float(depth_noise_std)
        self.splat_radius = float(splat_radius)
        self._clock = clock
        self.distractors: tuple[Distractor, ...] = (
            _make_distractors(spec, n_distractors, np.random.default_rng([self.seed, 1])) if distractors else ()
        )
        self._background: _Background | None = None
        self._connected = False
        self.captures = 0  # how many frames this camera has produced; indexes the noise stream

    # -- the camera interface -------------------------------------------------------------
    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.spec.intrinsics

    @property
    def camera_to_world(self) -> np.ndarray:
        return self.spec.extrinsic()

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        """Start the (simulated) device: the static scene is rendered on first connect."""
        if self._background is None:
            self._background = _render_background(self.spec, self.distractors, self.seed)
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    def __enter__(self) -> FakeCamera:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()

    def capture(self) -> RGBDFrame:
        """One unsegmented RGB-D frame of the cell as it is now."""
        return self.capture_with_truth()[0]

    def capture_with_truth(self) -> tuple[RGBDFrame, np.ndarray]:
        """A frame plus the ground-truth object mask, bool (H, W): pixels showing the object."""
        if not self._connected or self._background is None:
            raise CameraNotConnectedError(
                "FakeCamera is not connected: call connect() (or use 'with camera:') before capture()"
            )
        index = self.captures
        k = self.intrinsics
        bg = self._background
        depth = bg.depth.copy()
        color = bg.color.copy()
        mask = np.zeros(depth.shape, dtype=bool)
        obj = self._get_object()
        if obj is not None:
            pts, cols = _checked_samples(obj.surface_samples())
            if len(pts):
                pix, z, src = self._splat(pts)
                # The object rests on the table: it wins ties with the table top within 1 mm.
                win = z < depth[pix] + 1e-3
                pix, z, src = pix[win], z[win], src[win]
                depth[pix] = z
                color[pix] = cols[src]
                mask[pix] = True
        valid = np.isfinite(depth)
        if self.depth_noise_std > 0:
            noise = np.random.default_rng([self.seed, 3, index]).standard_normal(depth.shape, dtype=np.float32)
            depth += noise * np.float32(self.depth_noise_std)
        depth[~valid] = 0.0
        np.maximum(depth, 0.0, out=depth)
        frame = RGBDFrame(
            color=color.reshape(k.height, k.width, 3),
            depth=depth.reshape(k.height, k.width),
            intrinsics=k,
            camera_to_world=self.camera_to_world,
            timestamp=float(self._clock()),
            meta={"device": "fake", "seed": self.seed, "capture_index": index},
        )
        self.captures += 1
        return frame, mask.reshape(k.height, k.width)

    def __repr__(self) -> str:
        state = "connected" if self._connected else "disconnected"
        return (f"FakeCamera({state}, {self.intrinsics.width}x{self.intrinsics.height}, seed={self.seed}, "
                f"{len(self.distractors)} distractors)")

    # -- rendering ------------------------------------------------------------------------
    def _splat(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Z-buffer the samples: per covered pixel, its flat index, depth and winning sample.

        Each sample paints a square of pixels sized by its depth. The square is treated as a
        small horizontal disc (deformables here mostly face up), so every painted pixel gets
        the depth where its own ray meets the sample's height, which keeps flat parts exact.
        """
        k = self.intrinsics
        pose = self.spec.extrinsic()
        cam = (pts.astype(np.float64) - pose[:3, 3]) @ pose[:3, :3]
        zc = cam[:, 2]
        front = np.flatnonzero(zc > 0.05)
        cam, zc = cam[front], zc[front]
        uf = k.fx * cam[:, 0] / zc + k.cx
        vf = k.fy * cam[:, 1] / zc + k.cy
        ui, vi = np.rint(uf).astype(np.int64), np.rint(vf).astype(np.int64)
        hw = np.clip(np.ceil(k.fx * self.splat_radius / zc - 0.5), 0, _MAX_HW).astype(np.int64)
        keep = np.flatnonzero((ui >= -hw) & (ui < k.width + hw) & (vi >= -hw) & (vi < k.height + hw))
        if len(keep) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, np.int64)
        src_all = front[keep]
        ui, vi, hw, zc, fu, fv = ui[keep], vi[keep], hw[keep], zc[keep], uf[keep] - ui[keep], vf[keep] - vi[keep]
        height = pts[src_all, 2].astype(np.float64) - pose[2, 3]
        # A pixel's unit-depth ray has world z component dz(u, v) = a u + b v + c, so the
        # ray meets the plane at a sample's height at depth height / dz(u, v).
        rz = pose[2, :3]
        a, b = rz[0] / k.fx, rz[1] / k.fy
        c = rz[2] - a * k.cx - b * k.cy
        # Paint into a buffer padded by the largest footprint so no footprint needs clipping.
        wp, hp = k.width + 2 * _MAX_HW, k.height + 2 * _MAX_HW
        base = ((vi + _MAX_HW) * wp + (ui + _MAX_HW)).astype(np.int32)
        dz0 = a * ui + b * vi + c
        fu, fv, height, dz0 = (x.astype(np.float32) for x in (fu, fv, height, dz0))
        a, b = np.float32(a), np.float32(b)
        pix_parts, z_parts, d2_parts, src_parts = [], [], [], []
        for h in np.unique(hw):
            sel = np.flatnonzero(hw == h)
            dv, du = (g.ravel() for g in np.mgrid[-h:h + 1, -h:h + 1])
            pix_parts.append((base[sel, None] + (dv * wp + du)).ravel())
            z = height[sel, None] / (dz0[sel, None] + (a * du + b * dv))
            z = np.where(z > 0.05, z, zc[sel, None])  # degenerate plane hit: use the sample depth
            z_parts.append(z.astype(np.float32).ravel())
            d2 = (du - fu[sel, None]) ** 2 + (dv - fv[sel, None]) ** 2
            d2_parts.append((d2 * 1e4).astype(np.int64).ravel())
            src_parts.append(np.repeat(sel, len(du)))
        pix = np.concatenate(pix_parts)
        z = np.concatenate(z_parts)
        # Pass 1, the z-test: the nearest surface at each pixel.
        zmin = np.full(wp * hp, np.inf, dtype=np.float32)
        np.minimum.at(zmin, pix, z)
        # Pass 2: among samples on that surface (within a depth band), the one whose centre
        # is nearest the pixel. Taking the nearest depth outright would pull faces that are
        # not horizontal towards the camera by up to a footprint. (distance², sample index)
        # are packed into one int64 so ties break by index, whatever the sample order.
        on = np.flatnonzero(z <= zmin[pix] + np.float32(_DEPTH_BAND))
        key = (np.concatenate(d2_parts)[on] << 32) | np.concatenate(src_parts)[on]
        empty = np.iinfo(np.int64).max
        zbuf = np.full(wp * hp, empty, dtype=np.int64)
        np.minimum.at(zbuf, pix[on], key)
        inner = zbuf.reshape(hp, wp)[_MAX_HW:_MAX_HW + k.height, _MAX_HW:_MAX_HW + k.width].copy()
        _fill_pinholes(inner, empty)
        inner = inner.ravel()
        covered = np.flatnonzero(inner != empty)
        winner = inner[covered] & 0xFFFFFFFF
        # The winner's depth at that pixel, from its height as above.
        cu, cv = covered % k.width, covered // k.width
        zw = height[winner].astype(np.float64) / (float(a) * cu + float(b) * cv + c)
        zw = np.where(zw > 0.05, zw, zc[winner])
        return covered, zw.astype(np.float32), src_all[winner]


def _fill_pinholes(zbuf: np.ndarray, empty: int) -> None:
    """Close single-pixel gaps that random sampling leaves between splats, in place.

    A gap pixel enclosed by the object (a 3x3 closing of its coverage) takes the nearest
    sample among its neighbours, so sparse spots do not show the table through the object.
    """
    rows = np.flatnonzero((zbuf != empty).any(axis=1))
    if len(rows) == 0:
        return
    cols = np.flatnonzero((zbuf != empty).any(axis=0))
    r0, r1 = max(rows[0] - 2, 0), min(rows[-1] + 3, zbuf.shape[0])
    c0, c1 = max(cols[0] - 2, 0), min(cols[-1] + 3, zbuf.shape[1])
    crop = zbuf[r0:r1, c0:c1]
    hit = crop != empty
    holes = ndimage.binary_closing(hit, structure=np.ones((3, 3), dtype=bool)) & ~hit
    if holes.any():
        # A 3x3 minimum by shifted views: scipy's filters round int64 keys through float64.
        padded = np.pad(crop, 1, constant_values=empty)
        h, w = crop.shape
        best = np.full(crop.shape, empty, dtype=np.int64)
        for dy in range(3):
            for dx in range(3):
                np.minimum(best, padded[dy:dy + h, dx:dx + w], out=best)
        crop[holes] = best[holes]


def _checked_samples(samples) -> tuple[np.ndarray, np.ndarray]:
    pts, cols = samples
    pts = np.asarray(pts)
    cols = np.asarray(cols)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InvalidCloudError(f"surface_samples points must have shape (M, 3), got {pts.shape}")
    if cols.shape != pts.shape:
        raise InvalidCloudError(f"surface_samples colours must have shape {pts.shape}, got {cols.shape}")
    if not np.all(np.isfinite(pts)):
        raise InvalidCloudError("surface_samples returned non-finite points")
    if len(pts) >= 2**31:
        raise InvalidCloudError(f"too many surface samples to render: {len(pts)}")
    return pts, np.asarray(cols, dtype=np.uint8)
