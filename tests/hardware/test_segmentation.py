"""Segmentation of FakeCamera frames (distractors, depth noise) and its typed errors."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.cloud import RGBDFrame
from hardware.errors import (
    AmbiguousObjectError,
    EmptyFrameError,
    ObjectNotFoundError,
    ObjectOffTableError,
    SegmentationError,
)
from hardware.segmentation import PRIORS, Open3DSegmenter, Segmenter
from hardware.sim.camera import FakeCamera
from hardware.sim.registry import make_cell, make_expert

TASKS = ("granular", "rope", "tshirt")


class Moved:
    """A sim object's surface, transformed (shifted, scaled about its centre, recoloured) and
    optionally repeated: staged scenes for the error cases."""

    def __init__(self, obj, offsets=((0.0, 0.0, 0.0),), scale=1.0, color=None):
        self.obj, self.offsets, self.scale, self.color = obj, offsets, scale, color

    def surface_samples(self):
        pts, cols = self.obj.surface_samples()
        c = pts.mean(axis=0)
        c[2] = 0.0
        base = (pts - c) * self.scale + c
        pts = np.concatenate([base + np.asarray(o, dtype=np.float32) for o in self.offsets])
        cols = np.concatenate([cols] * len(self.offsets))
        if self.color is not None:
            cols = np.tile(np.asarray(self.color, dtype=np.uint8), (len(pts), 1))
        return pts.astype(np.float32), cols


def capture(source, seed=0):
    with FakeCamera(source, seed=seed) as cam:
        return cam.capture_with_truth()


@pytest.fixture(scope="module")
def segmenters():
    return {t: Open3DSegmenter(t) for t in TASKS}


def test_the_default_segmenter_fits_the_protocol(segmenters):
    assert all(isinstance(s, Segmenter) for s in segmenters.values())


@pytest.mark.parametrize("frames", [24, pytest.param(50, marks=pytest.mark.full)])
def test_object_iou_is_at_least_95_percent_over_seeded_frames(segmenters, frames):
    # Two cameras (distractor layouts, noise streams) per task, each rendering whatever
    # state ``current`` holds: building a camera renders its static scene, which is slow.
    # Sized by counts: make test sees 24 frames (4 states a task, both cameras), --full the 50 of
    # docs/BENCHMARKS.md; the frames of the smaller run are the first of the larger one.
    current: dict[str, object] = {}
    cams = {t: [FakeCamera(lambda t=t: current[t], seed=10 * k + TASKS.index(t)) for k in range(2)] for t in TASKS}
    ious = {t: [] for t in TASKS}
    for i in range(frames):  # frames / 2 seeded states, each seen before and after an expert step
        task = TASKS[(i // 2) % 3]
        if i % 2 == 0:
            sim = make_cell(task, 100 + i)
        else:
            ann = make_expert(task).annotate(sim, k=0, rng=np.random.default_rng(i))
            sim.step(ann.a0, with_emd=False)
        current[task] = sim.obj
        cam = cams[task][(i // 6) % 2]
        cam.connect()
        frame, truth = cam.capture_with_truth()
        seg = segmenters[task].segment(frame)
        iou = (seg.mask & truth).sum() / (seg.mask | truth).sum()
        ious[task].append(float(iou))
        assert len(seg.cloud) == seg.mask.sum() and seg.cloud.colors is not None
        assert seg.plane[2] > 0.99  # the table plane was found (or taken from the cell): horizontal
    worst = {t: round(min(v), 4) for t, v in ious.items()}
    print("segmentation IoU per task: min", worst, "mean", {t: round(float(np.mean(v)), 4) for t, v in ious.items()})
    assert sum(len(v) for v in ious.values()) == frames
    assert min(worst.values()) >= 0.95, worst


def test_an_empty_frame_an_empty_table_or_an_unseen_object_are_empty_frame_errors(segmenters):
    frame, _ = capture(None)
    blank = RGBDFrame(frame.color, np.zeros_like(frame.depth), frame.intrinsics, frame.camera_to_world)
    with pytest.raises(EmptyFrameError, match="no valid depth"):
        segmenters["rope"].segment(blank)
    with pytest.raises(EmptyFrameError, match="nothing stands on the table"):
        segmenters["rope"].segment(frame)
    rope = make_cell("rope", 3).obj
    fallen, _ = capture(Moved(rope, offsets=((1.05, 0.0, -0.75),)))  # on the floor, hidden by the table
    with pytest.raises(EmptyFrameError):
        segmenters["rope"].segment(fallen)


def test_an_object_off_the_workspace_part_of_the_table_is_reported_not_segmented(segmenters):
    rope = make_cell("rope", 3).obj
    frame, _ = capture(Moved(rope, offsets=((0.5, 0.0, 0.0),)))  # on the side strip by the right arm
    with pytest.raises(ObjectOffTableError, match="outside the workspace"):
        segmenters["rope"].segment(frame)


@pytest.mark.parametrize(("task", "seed", "offset"), [("rope", 3, (0.0, -0.45, 0.0)), ("tshirt", 2, (0.5, 0.0, 0.0))])
def test_an_object_sticking_out_of_the_workspace_is_an_error(segmenters, task, seed, offset):
    obj = make_cell(task, seed).obj
    frame, _ = capture(Moved(obj, offsets=(offset,)))
    with pytest.raises(ObjectOffTableError, match="extends beyond the workspace"):
        segmenters[task].segment(frame)


def test_two_candidate_objects_are_ambiguous(segmenters):
    rope = make_cell("rope", 4).obj
    two = Moved(rope, offsets=((-0.17, 0.0, 0.0), (0.17, 0.0, 0.0)), scale=0.45)
    frame, _ = capture(two)
    with pytest.raises(AmbiguousObjectError, match="2 separate clusters"):
        segmenters["rope"].segment(frame)


def test_something_that_is_not_the_object_is_not_returned(segmenters):
    rope = make_cell("rope", 5).obj
    frame, _ = capture(Moved(rope, color=(40, 160, 70)))  # a green rope
    with pytest.raises(ObjectNotFoundError, match="none looks like the rope"):
        segmenters["rope"].segment(frame)


class Heaped:
    """A pile's surface stretched upwards until its top stands ``top`` m above the table."""

    def __init__(self, obj, top):
        self.obj, self.top = obj, top

    def surface_samples(self):
        pts, cols = self.obj.surface_samples()
        pts = pts.copy()
        pts[:, 2] *= self.top / float(pts[:, 2].max())
        return pts.astype(np.float32), cols


def test_a_pile_swept_into_a_tall_heap_is_still_the_pile(segmenters):
    """A sweep can heap the nuts above 12 cm (an SL + SL evaluation trial did, docs/BENCHMARKS.md): the
    pile's prior must still take it for the pile, or the trial ends without its final observation."""
    pile = make_cell("granular", 6).obj
    frame, truth = capture(Heaped(pile, 0.15))
    seg = segmenters["granular"].segment(frame)
    assert (seg.mask & truth).sum() / (seg.mask | truth).sum() >= 0.9
    assert float(np.asarray(seg.cloud.points)[:, 2].max()) > 0.13


def test_errors_are_value_errors_and_priors_exist_for_every_task():
    assert issubclass(SegmentationError, ValueError)
    assert set(PRIORS) == set(TASKS)


def test_the_table_plane_is_fitted_once_per_camera_pose_and_again_when_it_no_longer_holds(monkeypatch):
    """Issue 16: RANSAC on every frame cost 20-27 ms; the table does not move."""
    sim = make_cell("rope", 100)
    frame, truth = capture(lambda: sim.obj)
    seg = Open3DSegmenter("rope")
    fits = []
    real = seg._table_plane
    monkeypatch.setattr(seg, "_table_plane", lambda *a: (fits.append(1), real(*a))[1])
    first = seg.segment(frame)
    second = seg.segment(frame)
    assert len(fits) == 1 and second.plane == first.plane and np.array_equal(second.mask, first.mask)
    # the kept plane's heights come from depth along each pixel's ray (decision 0098): the same cloud
    assert np.allclose(np.asarray(second.cloud.points), np.asarray(first.cloud.points), atol=1e-6)
    (key,) = seg._planes
    a, b, c, d = seg._planes[key]
    seg._planes[key] = (a, b, c, d - 0.05)  # a plane 5 cm off the table holds none of its points
    third = seg.segment(frame)
    # Re-fitted: the table again (open3d's RANSAC is not bit-reproducible with several OpenMP threads,
    # so the same frame can give a plane that differs in the last digits).
    assert len(fits) == 2 and seg._planes[key] == third.plane
    assert np.allclose(third.plane, first.plane, atol=1e-3)
    assert (third.mask & first.mask).sum() / (third.mask | first.mask).sum() >= 0.99
    assert (third.mask & truth).sum() / (third.mask | truth).sum() >= 0.95
    fourth = seg.segment(frame)  # the re-fitted plane kept, its own per-pixel slopes
    assert len(fits) == 2 and np.array_equal(fourth.mask, third.mask)


def test_voxel_grouping_matches_the_row_wise_unique_it_replaced():
    rng = np.random.default_rng(0)
    q = rng.uniform([-0.3, -0.2, 0.7], [0.3, 0.2, 0.9], (5000, 3))
    keys = np.floor(q / 0.01).astype(np.int64)
    _, inverse_rows = np.unique(keys, axis=0, return_inverse=True)
    seg = Open3DSegmenter("rope")
    calls = {}

    class FakeO3d:  # capture the centroids handed to DBSCAN, label each by its index
        class geometry:
            class PointCloud:
                def __init__(self, pts):
                    calls["centroids"] = np.asarray(pts)

                def cluster_dbscan(self, eps, min_points):
                    return np.arange(len(calls["centroids"]))

        class utility:
            Vector3dVector = staticmethod(np.asarray)

    labels = seg._cluster(FakeO3d, q)
    assert np.array_equal(labels, inverse_rows.ravel())  # the same voxel numbering, point for point


def reference_matches(prior, colors):
    """The prior's HSV box, computed the plain way on every colour (what ``matches`` did before it
    skipped the hue where value and saturation already fail)."""
    c = np.asarray(colors, dtype=np.float32) / 255.0
    mx, mn = c.max(axis=1), c.min(axis=1)
    delta = mx - mn
    sat = np.where(mx > 0, delta / np.maximum(mx, 1e-6), 0.0)
    r, g, b = c[:, 0], c[:, 1], c[:, 2]
    safe = np.maximum(delta, 1e-6)
    h = np.where(mx == r, ((g - b) / safe) % 6.0, np.where(mx == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0))
    hue = (h * 60.0) % 360.0
    lo, hi = prior.hue
    in_hue = (hue >= lo) & (hue <= hi) if lo <= hi else (hue >= lo) | (hue <= hi)
    return (in_hue & (sat >= prior.saturation[0]) & (sat <= prior.saturation[1])
            & (mx >= prior.value[0]) & (mx <= prior.value[1]) & (delta > 1e-3))


@pytest.mark.parametrize("task", TASKS)
def test_the_colour_test_is_the_hsv_box_on_every_colour(task):
    rng = np.random.default_rng(1)
    colors = rng.integers(0, 256, (200_000, 3), dtype=np.uint8)
    colors[:50] = [[0, 0, 0], [255, 255, 255], [128, 128, 128], [255, 0, 0], [0, 0, 255]] * 10  # edge cases
    got = PRIORS[task].matches(colors)
    assert got.dtype == bool and np.array_equal(got, reference_matches(PRIORS[task], colors))
    assert got.any() and not got.all()
    # The table lookup (8-bit colours) and the arithmetic (anything else) agree on every colour.
    assert np.array_equal(PRIORS[task].matches_hsv(colors), got)
    assert np.array_equal(PRIORS[task].matches(colors.astype(np.float64)), got)


def test_the_crop_by_depth_is_the_world_box_test(segmenters):
    """The crop is two depth comparisons a pixel (the ray's entry and exit depths of the crop box);
    it must select the pixels whose world point lies in the box, as projecting every pixel did."""
    sim = make_cell("tshirt", 100)
    frame, _ = capture(lambda: sim.obj)
    seg = segmenters["tshirt"]
    enter, leave = seg._crop_depths(frame)
    depth = frame.depth.ravel().astype(np.float64)
    pts = frame.camera_to_world[:3, 3] + seg._world_rays(frame).astype(np.float64) * depth[:, None]
    lo, hi = seg.crop_box()
    inside = np.all((pts >= lo) & (pts <= hi), axis=1)
    by_depth = (depth >= enter) & (depth <= leave)
    assert inside.sum() > 1000 and (~inside).sum() > 1000
    assert (by_depth != inside).sum() <= 1e-4 * len(depth)  # float32 rounding at the box's faces only


def _with_floaters(frame, truth, rng, n_speckle=25, blob=3, lift=0.03):
    """The frame with ``n_speckle`` single object pixels and one ``blob`` x ``blob`` patch of them returning
    ``lift`` m nearer the camera (speckle and a floating blob: what the outlier step is for)."""
    depth = frame.depth.copy()
    rows, cols = np.nonzero(truth)
    inner = [(r, c) for r, c in zip(rows, cols, strict=True) if truth[r - 3:r + 4, c - 3:c + 4].all()]
    picks = rng.choice(len(inner), size=n_speckle + 1, replace=False)
    moved = np.zeros_like(truth)
    for p in picks[:n_speckle]:
        r, c = inner[p]
        moved[r, c] = True
    r, c = inner[picks[-1]]
    moved[r:r + blob, c:c + blob] = True
    depth[moved] -= lift
    return RGBDFrame(frame.color, depth, frame.intrinsics, frame.camera_to_world), moved


def test_the_outlier_step_on_rough_patches_removes_speckle_and_blobs_as_the_rule_on_every_point_does():
    """A crumpled T-shirt is large and mostly smooth: the default scope tests only its rough patches, and
    must still remove lifted single pixels and a 3 x 3 floating blob, decide like the rule on every point,
    and keep what no-filter keeps elsewhere."""
    sim = make_cell("tshirt", 200)
    frame, truth = capture(lambda: sim.obj, seed=3)
    noisy, moved = _with_floaters(frame, truth, np.random.default_rng(0))
    rough, every, none = (Open3DSegmenter("tshirt", outlier_scope="rough"), Open3DSegmenter("tshirt", outlier_scope="all"),
                          Open3DSegmenter("tshirt", outlier_std=0.0))
    seg_none = none.segment(noisy)
    assert (seg_none.mask & moved).sum() >= 25  # without the step most floaters are kept (clustering drops a few)
    seg_rough, seg_all = rough.segment(noisy), every.segment(noisy)
    assert not (seg_rough.mask & moved).any() and not (seg_all.mask & moved).any()
    n = int(seg_none.mask.sum())
    assert (seg_rough.mask != seg_all.mask).sum() <= 5e-3 * n  # 0.13 % here: the estimated mean and deviation
    assert seg_rough.mask.sum() >= 0.97 * n
    # ... and it took the screened path: under half of the points were tested.
    flat = np.flatnonzero(seg_none.mask.ravel())
    tested = rough._rough_points(flat, noisy.depth.ravel()[flat], noisy.depth.shape, noisy.intrinsics.fx)
    assert moved.ravel()[flat[tested]].sum() == (seg_none.mask & moved).sum()  # every floater is in a rough patch
    assert len(tested) < 0.3 * n


def test_rough_points_are_the_edges_and_depth_steps_of_the_image():
    """A 20 x 20 flat patch with one pixel lifted: the patch's border and the lifted pixel's 5 x 5
    surroundings are rough (the step, grown by a pixel), the rest is not."""
    h, w = 30, 30
    mask = np.zeros((h, w), dtype=bool)
    mask[5:25, 5:25] = True
    depth = np.full((h, w), 1.0, dtype=np.float32)
    depth[15, 15] = 0.95
    flat = np.flatnonzero(mask.ravel())
    got = np.zeros(h * w, dtype=bool)
    got[flat[Open3DSegmenter._rough_points(flat, depth.ravel()[flat], (h, w), fx=600.0)]] = True
    expect = np.zeros((h, w), dtype=bool)
    expect[5:25, 5:25] = True
    expect[7:23, 7:23] = False  # two pixels in from the edge: the edge pixel and the one beside it are rough
    expect[13:18, 13:18] = True  # the lifted pixel, its neighbours (rough), and theirs (grown)
    assert np.array_equal(got.reshape(h, w), expect)


def test_an_unknown_outlier_scope_is_a_config_error():
    from hardware.errors import ConfigError

    with pytest.raises(ConfigError, match="outlier_scope"):
        Open3DSegmenter("rope", outlier_scope="some")


def test_near_any_is_the_brute_force_answer():
    from hardware.segmentation import near_any

    rng = np.random.default_rng(4)
    for n, m, r in ((200, 3000, 0.015), (50, 10, 0.05), (1, 1, 0.01), (300, 500, 0.002)):
        q = rng.uniform(-0.3, 0.3, (n, 2))
        pts = rng.uniform(-0.2, 0.4, (m, 2))
        brute = (np.linalg.norm(q[:, None] - pts[None], axis=2) < r).any(axis=1)
        assert np.array_equal(near_any(q, pts, r), brute)
        assert 0 < brute.sum() < n or n == 1
    assert near_any(np.zeros((0, 2)), np.zeros((5, 2)), 0.01).shape == (0,)
