"""What every trainer shows: the progress bar and the loss plot. Apart from the trainers themselves, so
that each head's trainer (``train_sl``, ``heatmap``, stage 2) uses the same two without importing the
others (``policy.train_sl`` re-exports both)."""

from __future__ import annotations

from pathlib import Path


def progress_bar(enabled: bool, metric: str | None = None):
    """The rich progress bar of every trainer (SL, DPO, reward head): loss, ``metric`` (an accuracy field
    ``acc``, when given), validation, it/s, ETA. One constructor, so every stage reads the same. It writes
    to stderr, so a command's ``--json`` output on stdout stays parseable."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    metric_col = [TextColumn(metric + " {task.fields[acc]:.2f}")] if metric else []
    return Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]:.4f}"), *metric_col, TextColumn("val {task.fields[val]}"),
        TextColumn("{task.fields[its]:.2f} it/s"), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
        console=Console(stderr=True), disable=not enabled, transient=False,
    )


def plot_losses(history: list[dict], path: Path, title: str, *, ylabel: str | None = None, log: bool = True) -> None:
    """Train and validation loss per epoch (log scale unless ``log=False``: a likelihood loss can go
    below zero), as a PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ep = [h["epoch"] for h in history]
    ax.plot(ep, [h["train_loss"] for h in history], label="train")
    val = [(h["epoch"], h["val_loss"]) for h in history if h.get("val_loss") is not None]
    if val:
        ax.plot([v[0] for v in val], [v[1] for v in val], label="validation (held-out trials)")
    if log:
        ax.set_yscale("log")
    else:  # a linear scale would spend itself on the first epochs: frame the rest of the run
        rest = [h[k] for h in history[max(1, len(history) // 20):] for k in ("train_loss", "val_loss")
                if h.get(k) is not None]
        if rest:
            lo, hi = min(rest), max(rest)
            pad = 0.1 * (hi - lo) + 1e-6
            ax.set_ylim(lo - pad, hi + pad)
    ax.set_xlabel("epoch")
    ax.set_ylabel(ylabel or "loss (ε-MSE, or x0-MSE for an x0 model)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left")
    fid = [(h["epoch"], h["within_2cm"]) for h in history if h.get("within_2cm") is not None]
    if fid:  # sample fidelity beside the loss: ε-MSE alone does not say whether samples land on the object
        ax2 = ax.twinx()
        ax2.plot([f[0] for f in fid], [f[1] for f in fid], "o-", color="tab:green", label="samples within 2 cm")
        ax2.set_ylim(0, 1)
        ax2.set_ylabel("share of samples within 2 cm of a label")
        ax2.legend(loc="upper right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
