"""Top-down pictures of a state over its target: what an engineer looks at first."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hardware.metrics import Metrics, aligned_targets, occupancy  # noqa: E402
from hardware.primitives import Action, PrimitiveKind  # noqa: E402
from hardware.tasks import TaskSpec  # noqa: E402


def draw_action(ax, action: Action, color: str = "tab:red", label: str | None = None) -> None:
    """Draw a primitive glyph: an arrow for sweep/pick-place, two grasps joined for fling."""
    p, q = action.points[0, :2], action.points[1, :2]
    if action.primitive is PrimitiveKind.FLING:
        ax.plot([p[0], q[0]], [p[1], q[1]], "-", color=color, lw=1.5)
        ax.plot(*p, "o", color=color, ms=7, mfc="none", mew=2)
        ax.plot(*q, "s", color=color, ms=7, mfc="none", mew=2)
    else:
        ax.annotate("", xy=q, xytext=p, arrowprops=dict(arrowstyle="->", color=color, lw=2))
        ax.plot(*p, "o", color=color, ms=4)
    if label:
        ax.text(*p, label, color=color, fontsize=8)


def save_topdown(
    path: str | Path,
    points: np.ndarray,
    task: TaskSpec,
    title: str = "",
    metrics: Metrics | None = None,
    action: Action | None = None,
    candidates: list[Action] | None = None,
) -> Path:
    """Write a PNG: target occupancy in grey, the object's occupancy in colour, optional action glyphs."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frame = task.metric_frame
    tgt = aligned_targets(points, task.target_points(), task, rotation_tolerant=False)[0]
    t_occ = occupancy(tgt, frame, task.disc_radius)
    s_occ = occupancy(points, frame, task.disc_radius)
    img = np.ones((*t_occ.shape, 3))
    img[t_occ] = (0.80, 0.80, 0.80)
    img[s_occ & ~t_occ] = (0.93, 0.55, 0.25)
    img[s_occ & t_occ] = (0.20, 0.55, 0.30)
    lo = frame.origin
    extent = (lo[0], lo[0] + frame.size, lo[1], lo[1] + frame.size)
    fig, ax = plt.subplots(figsize=(4.2, 4.4), dpi=100)
    ax.imshow(img, origin="lower", extent=extent, interpolation="nearest")
    for c in candidates or []:
        draw_action(ax, c, color="tab:blue")
    if action is not None:
        draw_action(ax, action, color="tab:red")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    sub = ""
    if metrics is not None:
        sub = f"IoU {metrics.iou:.3f}  coverage {metrics.coverage:.3f}  EMD {metrics.emd * 100:.1f} cm"
    ax.set_title(f"{title}\n{sub}" if sub else title, fontsize=9)
    ax.text(0.01, 0.01, "grey: target  green: on target  orange: off target", transform=ax.transAxes, fontsize=6)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def save_metric_curves(path: str | Path, curves: dict[str, list[dict[str, float]]], title: str = "") -> Path:
    """Per-step IoU, coverage and EMD, one line per run (label → list of per-step metric dicts)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2), dpi=100)
    for ax, name in zip(axes, ("iou", "coverage", "emd"), strict=True):
        for label, steps in curves.items():
            ys = [s[name] for s in steps]
            ax.plot(range(len(ys)), ys, marker=".", label=label, alpha=0.8)
        ax.set_xlabel("step")
        ax.set_ylabel(name + (" (m)" if name == "emd" else ""))
        ax.grid(alpha=0.3)
    if len(curves) <= 8:
        axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def save_metric_bands(path: str | Path, runs: dict[str, list[list[dict[str, float]]]], title: str = "") -> Path:
    """Mean ± one standard deviation per step over many trials, one band per label.

    ``runs[label]`` is a list of trials, each a list of per-step metric dicts (step 0 = initial);
    trials that ended early are held at their last value (a finished task stays finished).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2), dpi=100)
    for ax, name in zip(axes, ("iou", "coverage", "emd"), strict=True):
        for label, trials in runs.items():
            arr = padded_metric(trials, name)
            mean, std = arr.mean(axis=0), arr.std(axis=0)
            xs = np.arange(arr.shape[1])
            ax.plot(xs, mean, label=f"{label} (n={len(trials)})")
            ax.fill_between(xs, mean - std, mean + std, alpha=0.2)
        ax.set_xlabel("step")
        ax.set_ylabel(name + (" (m)" if name == "emd" else ""))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def padded_metric(trials: list[list[dict[str, float]]], name: str) -> np.ndarray:
    """(trials, steps) array of one metric, each trial held at its last value to the longest length."""
    n = max(len(t) for t in trials)
    return np.array([[t[min(i, len(t) - 1)][name] for i in range(n)] for t in trials], dtype=float)
