"""``deformpam train``: fit the policy's models on recorded sessions.

Data is read from a sessions root (the store that ``deformpam run`` and ``deformpam collect``
write, or one that ``deformpam sessions import`` filled from an exported folder)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rich.console import Console

from hardware.tasks import TASKS, get_task
from sessions import ENV_VAR, Selection, build_sl_dataset, open_store


def _add_data(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", required=True, choices=sorted(TASKS), help="the task whose states to train on")
    p.add_argument("--data", type=Path, default=None, metavar="DIR",
                   help=f"sessions root to read (default: ${ENV_VAR}, else ./data/sessions)")
    p.add_argument("--session", action="append", metavar="ID", help="only these sessions (repeatable; prefixes ok)")
    p.add_argument("--operator", default=None, help="only sessions of this operator")
    p.add_argument("--out", type=Path, required=True, help="checkpoint folder to write (resumes if it holds one)")
    p.add_argument("--epochs", type=int, default=None, help="passes over the data (default: 2000 on CUDA, a short CPU schedule)")
    p.add_argument("--lr", type=float, default=None, help="learning rate (default depends on device; see docs)")
    p.add_argument("--batch-size", type=int, default=None, help="states per optimiser step")
    p.add_argument("--seed", type=int, default=0, help="seed of everything random in training")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:1, …")
    p.add_argument("--no-resume", action="store_true", help="start over even if --out holds a training state")
    p.add_argument("--json", action="store_true", help="print the training summary as JSON")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the policy (stage 1 SL; stage 2 DPO and reward head)",
                       description="Train the models of the method from recorded sessions.")
    tsub = p.add_subparsers(dest="train", metavar="STAGE")
    s = tsub.add_parser(
        "sl", help="stage 1: supervised diffusion policy on a0 + auxiliary actions",
        description=("Stage 1. Every state with an annotated optimal action a0 (and its auxiliary actions) "
                     "is a training example; all K+1 actions of a state are denoised in one pass. Writes "
                     "OUT/policy.json + OUT/model.safetensors (the checkpoint), OUT/loss.png and a resumable "
                     "training state. Multi-GPU: torchrun --nproc-per-node G -m console.cli train sl …"),
    )
    _add_data(s)
    s.add_argument("--with-stage2-a0", action="store_true",
                   help="also use the optimal actions annotated in stage-2 sessions (the SL+SL baseline)")
    s.set_defaults(func=train_sl)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _selection(args: argparse.Namespace) -> tuple[object, Selection]:
    store = open_store(args.data, create=False)
    sessions = tuple(store.resolve_session_id(s) for s in args.session) if args.session else None
    return store, Selection(task=args.task, sessions=sessions, operator=args.operator)


def train_sl(args: argparse.Namespace) -> int:
    from policy.train_sl import TrainConfig, train

    console = Console(stderr=args.json)
    store, sel = _selection(args)
    data = build_sl_dataset(store, sel, use_ranking_a0=args.with_stage2_a0)
    if not data.states:
        raise ValueError(f"no annotated '{args.task}' states in {store.root} for this selection")
    for problem in data.skipped:
        console.print(f"[yellow]skipped[/] {problem}")
    console.print(f"training on {len(data.states)} states ({len(data.train)} train / {len(data.validation)} "
                  f"validation) from {len(data.trials)} trials")
    kw = {k: v for k, v in (("epochs", args.epochs), ("lr", args.lr), ("batch_size", args.batch_size)) if v is not None}
    cfg = TrainConfig(seed=args.seed, device=args.device, resume=not args.no_resume, progress=True, **kw)
    summary = train(data, get_task(args.task), args.out, cfg)
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        console.print(f"checkpoint: {args.out}/policy.json   loss curve: {args.out}/loss.png")
    return 0
