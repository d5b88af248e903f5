"""Seeded synthetic steps: full records without a cell, for benchmarks, crash tests and examples.

Every value is a pure function of (task, seed, trial, index), so a test can regenerate what a
killed process was recording and compare it field by field with what the store kept.
"""

from __future__ import annotations

import numpy as np

from hardware.annotation import RankingAnnotation
from hardware.cloud import CameraIntrinsics, PointCloud, RGBDFrame
from hardware.tasks import TaskSpec, get_task
from sessions.records import (
    Decision,
    ExecutionRecord,
    Observation,
    SafetyRecord,
    Stage1Annotation,
    StepRecord,
)


def _rng(seed: int, trial: int, index: int) -> np.random.Generator:
    return np.random.default_rng([seed, trial, index, 0x5E55])


def synthetic_observation(rng: np.random.Generator, task: TaskSpec, n_points: int, with_frame: bool) -> Observation:
    lo, hi = np.asarray(task.workspace.lo), np.asarray(task.workspace.hi)
    centre = rng.uniform(lo[:2] * 0.5, hi[:2] * 0.5)
    xy = centre + rng.normal(0.0, 0.08, size=(n_points, 2))
    z = np.abs(rng.normal(0.0, 0.01, size=(n_points, 1)))
    pts = np.concatenate([xy, z], axis=1).astype(np.float32)
    cols = rng.integers(0, 256, size=(n_points, 3), dtype=np.uint8)
    frame = None
    if with_frame:
        k = CameraIntrinsics(64, 48, 60.0, 60.0, 32.0, 24.0)
        t = np.eye(4)
        t[2, 3] = 1.0
        frame = RGBDFrame(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8),
                          rng.uniform(0.5, 1.5, (48, 64)).astype(np.float32), k, t, timestamp=float(rng.uniform(0, 1e3)),
                          meta={"serial": "synthetic"})
    return Observation(PointCloud(pts, cols), frame)


def synthetic_actions(rng: np.random.Generator, task: TaskSpec, n: int) -> tuple:
    lo, hi = np.asarray(task.workspace.lo), np.asarray(task.workspace.hi)
    pts = rng.uniform(lo, hi, size=(n, 2, 3))
    pts[..., 2] = task.params.contact_height
    return tuple(task.make_action(p) for p in pts)


def synthetic_step(
    task: TaskSpec | str,
    trial: int,
    index: int,
    *,
    seed: int = 0,
    n_points: int = 3000,
    n_candidates: int = 8,
    n_auxiliary: int = 9,
    with_frame: bool = False,
    with_annotations: bool = True,
    metrics=None,
) -> StepRecord:
    """A complete step of ``task``: N candidates with rewards, a selection, stage-1 and stage-2 labels,
    a passing safety check and execution. ``metrics``: a Metrics to record as metrics_after (optional)."""
    spec = get_task(task) if isinstance(task, str) else task
    rng = _rng(seed, trial, index)
    obs = synthetic_observation(rng, spec, n_points, with_frame)
    cands = synthetic_actions(rng, spec, n_candidates)
    rewards = tuple(float(r) for r in rng.normal(size=n_candidates))
    chosen = int(np.argmax(rewards)) if n_candidates else None
    decision = Decision.selected(chosen) if chosen is not None else Decision.skipped()
    stage1 = ranking = None
    if with_annotations:
        a0, *aux = synthetic_actions(rng, spec, 1 + n_auxiliary)
        stage1 = Stage1Annotation(a0, tuple(aux))
        order = [int(i) for i in rng.permutation(n_candidates)]
        cut = int(rng.integers(0, n_candidates + 1))
        ranking = RankingAnnotation(n_candidates, tuple(order[:cut]), tuple(order[cut:]), a0=a0,
                                    a0_better=bool(rng.random() < 0.5))
    return StepRecord(
        trial=trial,
        index=index,
        observation=obs,
        decision=decision,
        candidates=cands,
        rewards=rewards if n_candidates else None,
        scorer="synthetic:normal" if n_candidates else None,
        stage1=stage1,
        ranking=ranking,
        safety=(SafetyRecord(True, (), {"check_ms": 1.5}, chosen),) if chosen is not None else (),
        execution=ExecutionRecord(True, (), {"driver": "synthetic"}, 0.5) if chosen is not None else None,
        metrics_after=metrics,
        timings={"propose": 0.031, "score": 0.048},
        created=1_700_000_000.0 + trial * 1000.0 + index,
    )
