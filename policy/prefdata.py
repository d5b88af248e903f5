"""Stage-2 training shared by DPO and the explicit reward head: framed states, pair batches, the
epoch/batch loop over them (``train_pair_epochs``), plots.

Each preference state is validated and normalised once (its own frame, like stage 1); every
batch then draws its own subsample and augmentation, applied to the cloud and to every action of
the state together, so a pair's winner and loser always move with their cloud. Every draw of a
batch derives from (seed, epoch, iteration[, rank]), so a run resumed from a saved epoch repeats
the uninterrupted one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from hardware.errors import UsageError
from policy.data import AugmentConfig, augment, split_by_trial
from policy.normalize import Normalizer, fixed_count
from policy.pairs import PairConfig, PreferenceError, PreferenceState, count_pairs, state_pairs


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
    centre = np.stack([s.centre for s in states]).astype(np.float32)
    for i, s in enumerate(states):
        pts, acts = fixed_count(s.points, n_points, rng), s.actions
        if aug is not None:
            pts, acts, centre[i] = augment(pts, acts, aug, scale, ordered, rng, s.centre)
        xyz[i] = pts
        k = len(s.pairs)
        win[i, :k], lose[i, :k] = acts[s.pairs[:, 0]], acts[s.pairs[:, 1]]
        win[i, k:], lose[i, k:] = acts[s.pairs[0, 0]], acts[s.pairs[0, 1]]
        mask[i, :k] = 1.0
    return PairBatch(*(torch.from_numpy(a) for a in (xyz, win, lose, mask, centre)))


def generator(*key: int) -> torch.Generator:
    """A CPU generator seeded from a tuple of integers (device-independent draws)."""
    return torch.Generator().manual_seed(int(np.random.SeedSequence(list(key)).generate_state(1)[0]))


@dataclass(frozen=True)
class BatchKey:
    """Where a batch sits in a run: every random draw of the batch derives from it."""

    epoch: int
    iteration: int
    rank: int = 0
    world: int = 1

    def seed(self, seed: int, *extra: int) -> tuple[int, ...]:
        """(seed, epoch, iteration, *extra), plus the rank under DDP (a single process keeps its old keys)."""
        return (seed, self.epoch, self.iteration, *extra) + ((self.rank,) if self.world > 1 else ())


@dataclass(frozen=True)
class PairLoop:
    """What a pair-batch training iterates over, and how: the parts DPO and the reward head share.

    batch_size: states per optimiser step, all ranks together (each rank takes its slice).
    """

    prepared: Sequence[PreparedPairs]
    train_idx: Sequence[int]
    n_points: int
    augment: AugmentConfig | None
    scale: float
    ordered: bool
    batch_size: int
    epochs: int
    seed: int
    device: torch.device
    rank: int = 0
    world: int = 1

    @property
    def n_batches(self) -> int:
        return max(1, math.ceil(len(self.train_idx) / self.batch_size))

    @property
    def total_steps(self) -> int:
        return self.epochs * self.n_batches


@dataclass
class PairProgress:
    """The running state of a pair-batch training: what a resumed run restores and the summary reports.

    wall_s: seconds spent in training steps, over every run of this training (validation excluded).
    pairs_seen: pairs over all ranks; first_loss: the very first step's loss (log 2 for DPO).
    """

    history: list[dict] = field(default_factory=list)
    step: int = 0
    wall_s: float = 0.0
    pairs_seen: int = 0
    first_loss: float | None = None

    @property
    def epoch(self) -> int:
        return len(self.history)


#: ``pair_fn(cpu_batch) -> (loss, accuracy)`` of one held-out batch (no gradients are taken).
PairFn = Callable[[PairBatch], "tuple[torch.Tensor | float, float]"]


@torch.no_grad()
def validate_pairs(prepared: Sequence[PreparedPairs], idx: Sequence[int], *, batch_size: int, n_points: int,
                   scale: float, ordered: bool, seed: Sequence[int], pair_fn: PairFn) -> dict[str, float] | None:
    """Held-out loss and pair accuracy, weighted by pairs, on subsamples drawn from ``seed`` alone and no
    augmentation, so every epoch's figure compares with the last; None without held-out states. Every
    stage-2 trainer validates through it, its own loss in ``pair_fn``."""
    if not idx:
        return None
    rng = np.random.default_rng(list(seed))
    loss_sum = acc_sum = count = 0.0
    for s in range(0, len(idx), batch_size):
        batch = collate_pairs([prepared[i] for i in idx[s:s + batch_size]], n_points, rng, None, scale, ordered)
        loss, acc = pair_fn(batch)
        n = float(batch.mask.sum())
        loss_sum, acc_sum, count = loss_sum + float(loss) * n, acc_sum + float(acc) * n, count + n
    return {"loss": loss_sum / count, "acc": acc_sum / count}


def pair_training_fields(history: list[dict], states: Sequence[PreferenceState], kept: list[int],
                         train_idx: list[int], val_idx: list[int], pairs: PairConfig | None) -> dict:
    """The data and final-epoch fields every stage-2 summary reports (the same names for each trainer)."""
    last = history[-1]
    return {"states_train": len(train_idx), "states_val": len(val_idx), "states_without_pairs": len(states) - len(kept),
            "pair_groups": count_pairs([states[kept[i]] for i in train_idx], pairs),
            "final_train_loss": last["train_loss"], "final_train_acc": last["train_acc"],
            "final_val_loss": last["val_loss"], "final_val_acc": last["val_acc"]}


#: ``step_fn(device_batch, key) -> (loss, accuracy)``: one batch's differentiable loss and its pair accuracy.
StepFn = Callable[[PairBatch, BatchKey], tuple[torch.Tensor, float]]
#: ``validate_fn() -> {"loss", "acc"}`` on held-out states, or None without any.
ValidateFn = Callable[[], "dict[str, float] | None"]


def _reduce_sums(values: list[float], loop: PairLoop) -> list[float]:
    if loop.world <= 1:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=loop.device)
    dist.all_reduce(t)
    return t.tolist()


def train_pair_epochs(loop: PairLoop, net: torch.nn.Module, opt: torch.optim.Optimizer,
                      params: list[torch.nn.Parameter], step_fn: StepFn, validate_fn: ValidateFn,
                      lr_fn: Callable[[int, int], float], *, grad_clip: float | None, description: str,
                      metric: str, progress: bool, state: PairProgress | None = None,
                      on_epoch: Callable[[PairProgress], None] | None = None) -> PairProgress:
    """Run epochs ``state.epoch`` .. ``loop.epochs`` of pair batches: seeded permutation, batch slicing
    (per rank under DDP), collate + augment, lr schedule, backward, clip, step, then validation and
    one history row per epoch; ``on_epoch`` (saving, say) after each. Returns the updated state."""
    from policy.train_sl import progress_bar

    st = state or PairProgress()
    total = loop.total_steps
    steps_run, run_wall = 0, 0.0
    last = st.history[-1] if st.history else None
    with progress_bar(progress and loop.rank == 0, metric) as bar:
        job = bar.add_task(description, total=total, completed=st.epoch * loop.n_batches,
                           loss=last["train_loss"] if last else float("nan"), acc=last["train_acc"] if last else 0.0,
                           val=_val_text(last), its=0.0)
        for epoch in range(st.epoch, loop.epochs):
            net.train()
            perm = np.random.default_rng([loop.seed, epoch]).permutation(loop.train_idx)
            loss_sum = acc_sum = n_sum = 0.0
            for it in range(loop.n_batches):
                glob = perm[it * loop.batch_size:(it + 1) * loop.batch_size]
                if len(glob) < loop.world:
                    continue
                part = glob if loop.world == 1 else np.array_split(glob, loop.world)[loop.rank]
                key = BatchKey(epoch, it, loop.rank, loop.world)
                t0 = time.perf_counter()
                rng = np.random.default_rng(list(key.seed(loop.seed)))
                batch = collate_pairs([loop.prepared[i] for i in part], loop.n_points, rng, loop.augment, loop.scale,
                                      loop.ordered).to(loop.device)
                for g in opt.param_groups:
                    g["lr"] = lr_fn(st.step, total)
                loss, acc = step_fn(batch, key)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if grad_clip:
                    torch.nn.utils.clip_grad_norm_(params, grad_clip)
                opt.step()
                st.step += 1
                steps_run += 1
                lv, n = float(loss.detach()), float(batch.mask.sum())
                st.first_loss = lv if st.first_loss is None else st.first_loss
                dt = time.perf_counter() - t0
                run_wall += dt
                st.wall_s += dt
                loss_sum, acc_sum, n_sum = loss_sum + lv * n, acc_sum + acc * n, n_sum + n
                bar.update(job, advance=1, loss=lv, acc=acc, its=steps_run / max(run_wall, 1e-9))
            loss_sum, acc_sum, n_sum = _reduce_sums([loss_sum, acc_sum, n_sum], loop)
            if n_sum == 0:
                raise UsageError(f"{len(loop.train_idx)} training states cannot feed {loop.world} processes")
            st.pairs_seen += int(n_sum)
            val = validate_fn()
            st.history.append({"epoch": epoch + 1, "step": st.step, "train_loss": loss_sum / n_sum,
                               "train_acc": acc_sum / n_sum, "val_loss": val and val["loss"],
                               "val_acc": val and val["acc"], "lr": lr_fn(max(st.step - 1, 0), total)})
            bar.update(job, val=_val_text(st.history[-1]))
            if on_epoch is not None:
                on_epoch(st)
    return st


def _val_text(row: dict | None) -> str:
    if row is None or row.get("val_loss") is None:
        return "-"
    return f"{row['val_loss']:.4f}/{row['val_acc']:.2f}"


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
