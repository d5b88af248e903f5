"""``deformpam train``: fit the policy's models on recorded sessions.

Data is read from a sessions root (the store that ``deformpam run`` and ``deformpam collect``
write, or one that ``deformpam sessions import`` filled from an exported folder)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console

from console.choices import PRESETS, SESSIONS_ENV, TASKS
from console.runtime.threads import add_threads_option
from hardware.errors import UsageError

if TYPE_CHECKING:  # the store and the trainers load when a stage runs, not for --help
    from sessions import Selection

#: CLI names of the DPO loss forms: the method's −log σ(m) and the paper code's −σ(m) (``DPOConfig.loss``).
LOSS_CHOICES = {"logsigmoid": "logsigmoid", "method": "logsigmoid", "sigmoid": "sigmoid", "paper": "sigmoid"}

DPO_DESCRIPTION = """\
Stage 2, Diffusion-DPO. The policy starts as a copy of the SL checkpoint (--sl), which also stays,
frozen, as the reference. Preference pairs come from every state with a stage-2 ranking annotation
(ranking-mode sessions: 'deformpam run --mode ranking --policy SL'): every ordered pair within the
ranking, ranked x unrankable, and a0 x every candidate when a0 was judged better. States whose
annotation gives no pair are skipped and counted. Writes OUT/policy.json + OUT/model.safetensors (a
policy checkpoint recording the SL model it was finetuned from), OUT/dpo.png (loss and implicit
accuracy per epoch) and a resumable training state: rerunning the same command continues from the
last saved epoch (more --epochs extend the run; another SL model, beta, loss, lr or data is refused).
Defaults are DPOConfig's: on CUDA the paper's schedule (lr 1e-5, 200 epochs, timesteps over the whole
schedule; docs/decisions/0050-dpo-beta-1-lr-1e-5.md); on the CPU 40 epochs at lr 1e-4 with the timesteps
in the implicit reward's low-noise band, which ranks unseen states better there
(docs/decisions/0083-cpu-dpo-defaults.md). Multi-GPU: torchrun --nproc-per-node G -m console.cli train dpo ..."""

REWARD_DESCRIPTION = """\
The explicit-reward baseline (sl+explicit-ras): a Bradley-Terry reward head on the SL network's
encoder (--sl; frozen unless --train-encoder), trained on the same preference pairs as DPO (states
with a stage-2 ranking annotation). Writes OUT/reward.json + OUT/reward.safetensors (recording the SL
model it sits on) and OUT/reward.png (loss and pair accuracy per epoch). Not resumable: a rerun
trains from the start and replaces OUT. Defaults are RewardConfig's (docs/decisions/0053-explicit-reward-head.md)."""


HEATMAP_DESCRIPTION = """\
Stage 1 with another head (not the paper's; issue 12): on the same encoder, a per-point heatmap picks
the action's first point on the cloud and a mixture of Gaussians places the second relative to it (for
the fling, a second heatmap over the cloth picks the other grasp; where the target is fixed on the
table, the pile, every point also sees its table-frame position). The same data as 'train sl' (states
with a stage-1 a0 and their auxiliary actions), split by trial. Writes OUT/heatmap.json +
OUT/heatmap.safetensors and OUT/heatmap.png. Run it with 'deformpam run --heatmap OUT' (method heatmap:
the most likely of its N candidates first); its own stage 2 is 'train heatmap-dpo' (the paper's implicit
reward needs the diffusion head). Not resumable: a rerun trains from the start and replaces OUT."""


HEATMAP_DPO_DESCRIPTION = """\
Stage 2 for the heatmap head (not the paper's): a copy of the SL heatmap head (--sl, from 'train
heatmap'; it also stays, frozen, as the reference) is finetuned with DPO on the head's exact
log-likelihood score, over the same preference pairs as 'train dpo' (ranking-mode sessions whose
candidates the heatmap head proposed: 'deformpam run --mode ranking --policy SL'). Its implicit reward
(finetune minus reference score) selects among the SL head's candidates: 'deformpam run --heatmap SL
--heatmap-dpo OUT' (method heatmap-pam). Writes OUT/heatmap.json + OUT/heatmap.safetensors and OUT/dpo.png.
Not resumable: a rerun trains from the start and replaces OUT. Defaults are HeatmapDPOConfig's."""


def _add_selection(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", required=True, choices=sorted(TASKS), help="the task whose states to train on")
    p.add_argument("--data", type=Path, default=None, metavar="DIR",
                   help=f"sessions root to read (default: ${SESSIONS_ENV}, else ./data/sessions)")
    p.add_argument("--session", action="append", metavar="ID", help="only these sessions (repeatable; prefixes ok)")
    p.add_argument("--operator", default=None, help="only sessions of this operator")


def _add_schedule(p: argparse.ArgumentParser, epochs_help: str) -> None:
    p.add_argument("--epochs", type=int, default=None, help=epochs_help)
    p.add_argument("--lr", type=float, default=None, help="learning rate (default depends on device; see docs)")
    p.add_argument("--batch-size", type=int, default=None, help="states per optimiser step")
    p.add_argument("--seed", type=int, default=0, help="seed of everything random in training")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:1, …")
    add_threads_option(p)
    p.add_argument("--json", action="store_true", help="print the training summary as JSON (progress goes to stderr)")


def _add_stage2(p: argparse.ArgumentParser, out_help: str) -> None:
    _add_selection(p)
    p.add_argument("--sl", type=Path, required=True, metavar="CKPT", help="the stage-1 SL checkpoint folder")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help=out_help)
    p.add_argument("--max-pairs", type=int, default=None, metavar="K",
                   help="at most K pairs per state, the most distant in the ranking first (default: all)")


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
    _add_selection(s)
    s.add_argument("--out", type=Path, required=True, help="checkpoint folder to write (resumes if it holds one)")
    _add_schedule(s, "passes over the data (default: 2000 on CUDA, a short CPU schedule)")
    s.add_argument("--no-resume", action="store_true", help="start over even if --out holds a training state")
    s.add_argument("--with-stage2-a0", action="store_true",
                   help="also use the optimal actions annotated in stage-2 sessions (the SL+SL baseline)")
    s.add_argument("--model", choices=list(PRESETS), default=None,
                   help="network preset: default (the paper-sized network), small (the CPU preset that "
                        "'deformpam experiment' trains), tiny (smoke tests); default: the checkpoint's own when "
                        "resuming, else 'default'")
    s.add_argument("--fidelity-every", type=int, default=0, metavar="E",
                   help="every E epochs, also measure sample fidelity on the validation states (share of 32 "
                        "samples within 2 cm of a label, median distance): in the history and on loss.png")
    s.add_argument("--noise-draws", type=int, default=None, metavar="D",
                   help="noise draws per labelled action and step, in one pass (default: TrainConfig's)")
    s.add_argument("--low-noise-weight", type=float, default=None, metavar="W",
                   help="weight the x0-MSE by clamp(SNR, 1, W), so low noise, where a sample's precision is "
                        "made, gets up to W times the weight (1 = plain x0-MSE; default: TrainConfig's)")
    s.set_defaults(func=train_sl)

    h = tsub.add_parser("heatmap", help="stage 1, another head: per-point pick heatmap + relative place "
                        "(not the paper's)", description=HEATMAP_DESCRIPTION,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_selection(h)
    h.add_argument("--out", type=Path, required=True, help="checkpoint folder to write (replaced if it exists)")
    _add_schedule(h, "passes over the data (default: HeatmapTrainConfig's 150)")
    h.add_argument("--model", choices=list(PRESETS), default="small",
                   help="encoder preset (default small, the CPU preset of 'deformpam experiment')")
    h.add_argument("--temperature", type=float, default=None, metavar="TAU",
                   help="proposals draw from the heatmap's softmax at this temperature (default: the task's, "
                        "HeatmapConfig.for_task: 1 for the fling, whose N grasp pairs must differ, else 0.1)")
    h.add_argument("--best-of", type=int, default=None, metavar="K",
                   help="where no reward chooses (method heatmap), offer the most likely of K draws at temperature 1 "
                        "(0: N draws at --temperature; default: the task's, HeatmapConfig.for_task: 32 on the rope, "
                        "docs/decisions/0097, else 0)")
    h.add_argument("--mirror", action="store_true",
                   help="also train on every state mirrored about the table's x = 0 (half of the samples), for "
                        "a task unchanged by it: the pile's T, the rope's circle (docs/decisions/0094); refused for the "
                        "T-shirt")
    h.add_argument("--a0-weight", type=float, default=None, metavar="W",
                   help="share of each state's training weight on its optimal action a0, the rest shared by its "
                        "auxiliary actions (default: all labels equal, the paper's objective)")
    h.add_argument("--with-stage2-a0", action="store_true",
                   help="also use the optimal actions annotated in stage-2 sessions: the expert's a0 on states "
                        "the policy reached itself (the SL+SL baseline, for this head)")
    h.set_defaults(func=train_heatmap)

    hd = tsub.add_parser("heatmap-dpo", help="stage 2 for the heatmap head: DPO on its exact likelihood "
                         "(not the paper's)", description=HEATMAP_DPO_DESCRIPTION,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_stage2(hd, "checkpoint folder to write (replaced if it exists)")
    _add_schedule(hd, "passes over the preference states (default: HeatmapDPOConfig's 40)")
    hd.add_argument("--beta", type=float, default=None, help="β of the loss on score differences (default 1)")
    hd.set_defaults(func=train_heatmap_dpo)

    d = tsub.add_parser("dpo", help="stage 2: Diffusion-DPO finetuning of the SL policy on ranked states",
                        description=DPO_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_stage2(d, "DPO checkpoint folder to write (resumes if it holds this run's training state)")
    _add_schedule(d, "passes over the preference states (default: the paper's 200 on CUDA, fewer on CPU)")
    d.add_argument("--beta", type=float, default=None,
                   help="β of the loss and of the implicit reward; the margin is scaled by β·T (default: DPOConfig's)")
    d.add_argument("--loss", choices=sorted(LOSS_CHOICES), default="logsigmoid",
                   help="logsigmoid (= method): −log σ(m), the method's loss (default); "
                        "sigmoid (= paper): −σ(m), as the paper's code")
    d.add_argument("--t-fraction", type=float, default=None, metavar="F",
                   help="draw training timesteps from the lowest F of the schedule (1: all of it, as "
                        "Diffusion-DPO; 0.1: the band the implicit reward reads; default 1 on CUDA, 0.1 on CPU)")
    d.add_argument("--frozen-encoder", action="store_true",
                   help="keep the point-cloud encoder bitwise the SL one (scoring then needs one encoder pass)")
    d.add_argument("--save-every", type=int, default=None, metavar="E", help="epochs between saved training states")
    d.add_argument("--no-resume", action="store_true", help="start over even if --out holds a training state")
    d.set_defaults(func=train_dpo)

    r = tsub.add_parser("reward", help="the explicit Bradley-Terry reward head on the SL encoder (baseline)",
                        description=REWARD_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_stage2(r, "reward checkpoint folder to write (replaced if it exists)")
    _add_schedule(r, "passes over the preference states (default: RewardConfig's)")
    r.add_argument("--head-layers", type=int, default=None, help="AdaLN blocks of the reward head")
    r.add_argument("--train-encoder", action="store_true", help="finetune a copy of the SL encoder too")
    r.set_defaults(func=train_reward)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _selection(args: argparse.Namespace) -> tuple[object, Selection]:
    from sessions import Selection, open_store

    store = open_store(args.data, create=False)
    sessions = tuple(store.resolve_session_id(s) for s in args.session) if args.session else None
    return store, Selection(task=args.task, sessions=sessions, operator=args.operator)


def _given(args: argparse.Namespace, **names: str) -> dict:
    """Config keyword arguments for the options the user gave (the others keep the config's defaults)."""
    return {field: getattr(args, opt) for field, opt in names.items() if getattr(args, opt) is not None}


def fidelity_hook(states, every: int, n: int = 32):
    """An ``on_epoch`` hook measuring sample fidelity on ``states`` every ``every`` epochs."""
    from policy.bench_fit import sample_fidelity

    states = list(states)

    def hook(epoch: int, policy) -> dict[str, float] | None:
        if epoch % every:
            return None
        f = sample_fidelity(policy, states, n=n, seed=epoch)
        return {"within_2cm": f.within, "median_cm": f.median_cm}

    return hook


def train_sl(args: argparse.Namespace) -> int:
    from hardware.tasks import get_task
    from policy.config import ModelConfig
    from policy.train_sl import TrainConfig, train
    from sessions import build_sl_dataset

    console = Console(stderr=args.json)
    store, sel = _selection(args)
    data = build_sl_dataset(store, sel, use_ranking_a0=args.with_stage2_a0)
    if not data.states:
        raise UsageError(f"no annotated '{args.task}' states in {store.root} for this selection")
    for problem in data.skipped:
        console.print(f"[yellow]skipped[/] {problem}")
    console.print(f"training on {len(data.states)} states ({len(data.train)} train / {len(data.validation)} "
                  f"validation) from {len(data.trials)} trials")
    kw = _given(args, epochs="epochs", lr="lr", batch_size="batch_size", noise_draws="noise_draws",
                low_noise_weight="low_noise_weight")
    if args.model is not None:
        kw["model"] = ModelConfig.preset(args.model, get_task(args.task))
    cfg = TrainConfig(seed=args.seed, device=args.device, resume=not args.no_resume, progress=True, **kw)
    on_epoch = fidelity_hook(data.validation or data.train, args.fidelity_every) if args.fidelity_every else None
    summary = train(data, get_task(args.task), args.out, cfg, on_epoch=on_epoch)
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        console.print(f"checkpoint: {args.out}/policy.json   loss curve: {args.out}/loss.png")
    return 0


def train_heatmap(args: argparse.Namespace) -> int:
    from hardware.tasks import get_task
    from policy.config import ModelConfig
    from policy.data import AugmentConfig
    from policy.heatmap import HeatmapConfig, HeatmapTrainConfig
    from policy.heatmap import train_heatmap as fit
    from sessions import build_sl_dataset

    console = Console(stderr=args.json)
    store, sel = _selection(args)
    data = build_sl_dataset(store, sel, use_ranking_a0=args.with_stage2_a0)
    if not data.states:
        raise UsageError(f"no annotated '{args.task}' states in {store.root} for this selection")
    for problem in data.skipped:
        console.print(f"[yellow]skipped[/] {problem}")
    console.print(f"training the heatmap head on {len(data.states)} states ({len(data.train)} train / "
                  f"{len(data.validation)} validation) from {len(data.trials)} trials")
    task = get_task(args.task)
    kw = _given(args, epochs="epochs", lr="lr", batch_size="batch_size")
    head = HeatmapConfig.for_task(task, **_given(args, temperature="temperature", best_of="best_of"))
    model = ModelConfig.preset(args.model, task)
    if args.mirror:
        kw["augment"] = AugmentConfig.for_task(task, model.canonical_yaw, mirror=True)
    cfg = HeatmapTrainConfig(seed=args.seed, device=args.device, model=model, head=head, a0_weight=args.a0_weight,
                             **kw)
    summary = fit(data, task, args.out, cfg)
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        console.print(f"checkpoint: {args.out}/heatmap.json   loss curve: {args.out}/heatmap.png")
    return 0


def train_heatmap_dpo(args: argparse.Namespace) -> int:
    from policy.heatmap_dpo import HeatmapDPOConfig
    from policy.heatmap_dpo import train_heatmap_dpo as fit

    console = Console(stderr=args.json)
    data = _preference_data(args, console)
    kw = _given(args, epochs="epochs", lr="lr", batch_size="batch_size", beta="beta")
    cfg = HeatmapDPOConfig(seed=args.seed, device=args.device, progress=True, pairs=_pairs(args), **kw)
    summary = fit(args.sl, data, args.out, cfg)
    _report(console, args, {**summary, "model_id": summary["model_id"]}, f"checkpoint: {args.out}/heatmap.json   "
            f"curves: {args.out}/dpo.png")
    return 0


def _check_sl(path: Path, task: str) -> None:
    """Refuse an SL checkpoint of another task before any data is read (the JSON only, no weights)."""
    from policy import heatmap
    from policy.checkpoint import read_meta

    if heatmap.is_heatmap_checkpoint(path):
        meta = read_meta(path, meta_file=heatmap.META_FILE, fmt=heatmap.FORMAT, versions=(heatmap.FORMAT_VERSION,),
                         required=heatmap.REQUIRED, kind="heatmap policy")
    else:
        meta = read_meta(path)
    found = meta["task"]
    if found != task:
        raise UsageError(f"--sl {path} is a '{found}' policy, not a '{task}' one")


def _preference_data(args: argparse.Namespace, console: Console):
    """The selected ranked states, with every skipped state named; a clear error when there are none."""
    from sessions import build_preference_dataset

    _check_sl(args.sl, args.task)
    store, sel = _selection(args)
    data = build_preference_dataset(store, sel)
    for problem in data.skipped:
        console.print(f"[yellow]skipped[/] {problem}")
    if not data.states:
        raise UsageError(f"no ranked '{args.task}' states (stage-2 ranking annotations) in {store.root} for this "
                         "selection: record ranking-mode sessions first (deformpam run --mode ranking --policy SL)")
    console.print(f"{len(data.states)} ranked states ({len(data.train)} train / {len(data.validation)} validation) "
                  f"from {len(data.trials)} trials")
    return data


def _pairs(args: argparse.Namespace):
    from policy.pairs import PairConfig

    return PairConfig(max_per_state=args.max_pairs) if args.max_pairs is not None else None


def _report(console: Console, args: argparse.Namespace, summary: dict, files: str) -> None:
    if summary.get("states_without_pairs"):
        console.print(f"[yellow]skipped[/] {summary['states_without_pairs']} ranked states whose annotation gives "
                      "no pair (an empty or single-candidate ranking and no a0)")
    if args.json:
        print(json.dumps(summary, default=str))
        return
    val = summary.get("final_val_acc") is not None
    acc = summary["final_val_acc"] if val else summary["final_train_acc"]
    console.print(f"{summary['states_train']} training states, {summary['steps']} steps; final train loss "
                  f"{summary['final_train_loss']:.4f}, {'validation' if val else 'train'} pair accuracy {acc:.2f}; "
                  f"model_id {summary['model_id']}")
    console.print(files)


def train_dpo(args: argparse.Namespace) -> int:
    from policy.dpo import DPOConfig, train_dpo

    console = Console(stderr=args.json)
    data = _preference_data(args, console)
    kw = _given(args, epochs="epochs", lr="lr", batch_size="batch_size", beta="beta", save_every="save_every",
                t_fraction="t_fraction")
    cfg = DPOConfig(seed=args.seed, device=args.device, loss=LOSS_CHOICES[args.loss], resume=not args.no_resume,
                    train_encoder=not args.frozen_encoder, pairs=_pairs(args), progress=True, **kw)
    summary = train_dpo(args.sl, data, args.out, cfg)
    if summary.get("resumed_from_epoch") is not None:
        console.print(f"resumed from epoch {summary['resumed_from_epoch']} of the training state in {args.out}")
    _report(console, args, summary, f"checkpoint: {args.out}/policy.json   curves: {args.out}/dpo.png")
    return 0


def train_reward(args: argparse.Namespace) -> int:
    from policy.explicit import RewardConfig, train_reward

    console = Console(stderr=args.json)
    data = _preference_data(args, console)
    kw = _given(args, epochs="epochs", lr="lr", batch_size="batch_size", head_layers="head_layers")
    cfg = RewardConfig(seed=args.seed, device=args.device, train_encoder=args.train_encoder, pairs=_pairs(args),
                       progress=True, **kw)
    summary = train_reward(args.sl, data, args.out, cfg)
    _report(console, args, summary, f"checkpoint: {args.out}/reward.json   curves: {args.out}/reward.png")
    return 0
