"""Stage-2 training data shared by DPO and the explicit reward head: framed states, pair batches, plots.

Each preference state is validated and normalised once (its own frame, like stage 1); every
batch then draws its own subsample and augmentation, applied to the cloud and to every action of
the state together, so a pair's winner and loser always move with their cloud.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from policy.data import AugmentConfig, augment, split_by_trial
from policy.normalize import Normalizer, fixed_count
from policy.pairs import PairConfig, PreferenceError, PreferenceState, state_pairs


@dataclass
class PreparedPairs:
    """One state in its normalised frame: de-duplicated cloud, actions (candidates, then a0), pairs (P, 2)."""

    points: np.ndarray
    actions: np.ndarray
    pairs: np.ndarray
    centre: np.ndarray
    trial: tuple[str, int]


def prepare_preference_states(states: Sequence[PreferenceState], normalizer: Normalizer,
                              pairs: PairConfig | None = None) -> tuple[list[PreparedPairs], list[int]]:
    """(prepared states that have at least one pair, their indices into ``states``)."""
    out, kept = [], []
    for i, s in enumerate(states):
        sp = state_pairs(s, i, pairs)
        if len(sp.pairs) == 0:
            continue
        frame = normalizer.frame(sp.points)
        out.append(PreparedPairs(
            points=frame.to_norm(normalizer.dedup(sp.points)).astype(np.float32),
            actions=frame.to_norm(sp.actions).astype(np.float32),
            pairs=sp.pairs, centre=frame.centre_feature(), trial=sp.trial,
        ))
        kept.append(i)
    return out, kept


def split_states(states: Sequence[PreferenceState], kept: list[int], val_fraction: float,
                 seed: int) -> tuple[list[int], list[int]]:
    """Train/validation positions into the prepared list: whole trials held out (or the states' own split)."""
    if not kept:
        raise PreferenceError("no preference state gives any pair (every ranking is empty or a single candidate)")
    tr, va = split_by_trial([states[i] for i in kept], val_fraction, seed)
    return tr, va


@dataclass
class PairBatch:
    """Tensors of one batch. xyz (B, P, 3); win / lose (B, Q, 2, 3) normalised; mask (B, Q); centre (B, 2)."""

    xyz: torch.Tensor
    win: torch.Tensor
    lose: torch.Tensor
    mask: torch.Tensor
    centre: torch.Tensor

    def to(self, device: torch.device) -> PairBatch:
        return PairBatch(*(t.to(device, non_blocking=True) for t in (self.xyz, self.win, self.lose, self.mask,
                                                                     self.centre)))

    @property
    def n_pairs(self) -> int:
        return int(self.mask.sum().item())


def collate_pairs(states: Sequence[PreparedPairs], n_points: int, rng: np.random.Generator,
                  aug: AugmentConfig | None, scale: float, ordered: bool) -> PairBatch:
    """Subsample and augment each state, gather its pairs, pad to the largest pair count (masked)."""
    q = max(len(s.pairs) for s in states)
    xyz = np.empty((len(states), n_points, 3), dtype=np.float32)
    win = np.zeros((len(states), q, 2, 3), dtype=np.float32)
    lose = np.zeros((len(states), q, 2, 3), dtype=np.float32)
    mask = np.zeros((len(states), q), dtype=np.float32)
    for i, s in enumerate(states):
        pts, acts = fixed_count(s.points, n_points, rng), s.actions
        if aug is not None:
            pts, acts = augment(pts, acts, aug, scale, ordered, rng)
        xyz[i] = pts
        k = len(s.pairs)
        win[i, :k], lose[i, :k] = acts[s.pairs[:, 0]], acts[s.pairs[:, 1]]
        win[i, k:], lose[i, k:] = acts[s.pairs[0, 0]], acts[s.pairs[0, 1]]
        mask[i, :k] = 1.0
    centre = np.stack([s.centre for s in states]).astype(np.float32)
    return PairBatch(*(torch.from_numpy(a) for a in (xyz, win, lose, mask, centre)))


def generator(*key: int) -> torch.Generator:
    """A CPU generator seeded from a tuple of integers (device-independent draws)."""
    return torch.Generator().manual_seed(int(np.random.SeedSequence(list(key)).generate_state(1)[0]))


def progress_bar(enabled: bool, metric: str):
    """rich progress: loss, ``metric`` (implicit or pair accuracy), validation, it/s, ETA."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]:.4f}"), TextColumn(metric + " {task.fields[acc]:.2f}"),
        TextColumn("val {task.fields[val]}"), TextColumn("{task.fields[its]:.2f} it/s"), TimeElapsedColumn(),
        TextColumn("ETA"), TimeRemainingColumn(), disable=not enabled, transient=False,
    )


def plot_history(history: list[dict], path: Path, title: str, acc_label: str) -> None:
    """Loss (left) and accuracy (right) per epoch, train and validation, as a PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4), dpi=100)
    FigureCanvasAgg(fig)
    ep = [h["epoch"] for h in history]
    for j, (key, label) in enumerate((("loss", "loss"), ("acc", acc_label))):
        ax = fig.add_subplot(1, 2, j + 1)
        ax.plot(ep, [h[f"train_{key}"] for h in history], label="train")
        val = [(h["epoch"], h[f"val_{key}"]) for h in history if h.get(f"val_{key}") is not None]
        if val:
            ax.plot([v[0] for v in val], [v[1] for v in val], label="validation (held-out trials)")
        if key == "acc":
            ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel("epoch")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
