"""The paper's experiment end to end on the simulated cell: SL → preferences → DPO → every method evaluated.

Every stage goes through the product's own path: ``run_headless`` (the console's step loop with a
scripted operator) records sessions in the store, the trainers read them back through
``sessions.build_*_dataset``, and the methods are built by name with ``policy.methods.build_method``.
Each finished stage is written to ``OUT/stages.json`` with its outputs and wall time, so a rerun with
the same settings continues where an interrupted one stopped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hardware.errors import UsageError
from hardware.tasks import get_task
from sessions import Selection, build_preference_dataset, build_sl_dataset, open_store

if TYPE_CHECKING:  # the step loop (PyBullet, torch) is imported by the stages that run it, not by --help
    from console.runtime.headless import RunReport

#: (stage-1 states, stage-2 preference states) of the paper (Sec. IV); K = 9 auxiliary actions.
PAPER_SIZES = {"granular": (400, 200), "rope": (200, 100), "tshirt": (200, 146)}
ALL_METHODS = ("sl", "sl+sl", "dpo+implicit-ras", "sl+explicit-ras", "deformpam", "random")
#: Methods beside the paper's, run only when asked for (--methods): the heatmap head (policy/heatmap.py).
EXTRA_METHODS = ("heatmap", "heatmap-pam")
KNOWN_METHODS = ALL_METHODS + EXTRA_METHODS
SWEEP_NS = (1, 2, 4, 8, 16)
SWEEP_METHODS = ("deformpam", "random")
SELECTION_FIELDS = ("methods", "sweep_ns")
#: Fields that change how fast a run goes, never what it records: a rerun may differ in them.
SPEED_FIELDS = ("stage1_workers",)
EVAL_ORDER = ("sl", "deformpam", "heatmap", "heatmap-pam", "random", "dpo+implicit-ras", "sl+explicit-ras", "sl+sl")
EVAL_SEED = 100_000  # evaluation trials start here; collection seeds count up from 0 and 50_000
STAGE2_SEED = 50_000

Progress = Callable[[str, int, int], None]  # (stage description, done, total)


@dataclass(frozen=True)
class PipelineConfig:
    """Sizes and settings of one run (recorded in ``OUT/config.json``).

    stage1_states / stage2_states: states collected by the expert (guided) and ranked by the oracle.
    trials / max_steps: evaluation trials per method and their step limit (None = the task's).
    sweep_ns / sweep_trials: candidates per step for the RAS-vs-random sweep (empty = no sweep).
    model: "small" (the CPU preset), "default" (the paper-sized network) or "tiny" (--quick).
    sl_epochs / dpo_epochs / reward_epochs: None = each trainer's default for the device.
    sl_sl_warm_start: SL+SL starts from the SL weights and trains ``sl_sl_epochs`` (None = a third of the
        SL run's) on stage-1 + stage-2 a0s: the CPU budget's choice; off (GPU default), it trains from
        scratch with the SL schedule, as the paper did.
    low_noise_weight: the SL trainers' x0-MSE weight clamp(SNR, 1, W) (``TrainConfig.low_noise_weight``).
    stage1_execute: what the stage-1 expert executes after annotating a state: "a0" (the paper's
        protocol) or "mixture" (a uniformly random one of its vetted labels, a0 included: trajectories of
        the same quality, ``bench ceiling``, that visit more kinds of state). The labels recorded are the same.
    stage1_workers: processes for the stage-1 vetting's lookaheads (``LookaheadPool``; the labels are the
        same); None = 2 where the machine has two or more cores, else 1. The quick preset uses 1.
    """

    task: str
    stage1_states: int
    stage2_states: int
    k_aux: int = 9
    n_candidates: int = 8
    trials: int = 20
    max_steps: int | None = None
    methods: tuple[str, ...] = ALL_METHODS
    sweep_ns: tuple[int, ...] = SWEEP_NS
    sweep_trials: int = 10
    model: str = "small"
    sl_epochs: int | None = None
    dpo_epochs: int | None = None
    reward_epochs: int | None = None
    sl_sl_warm_start: bool = True
    sl_sl_epochs: int | None = None
    low_noise_weight: float = 1.0
    stage1_execute: str = "a0"
    stage1_workers: int | None = None
    seed: int = 0
    device: str = "auto"

    @classmethod
    def for_task(cls, task: str, *, scale: float = 1.0, quick: bool = False, device: str = "auto",
                 **overrides) -> PipelineConfig:
        """The paper's sizes times ``scale``; ``quick``: a structural smoke run of a few minutes."""
        spec = get_task(task)
        if not scale > 0:
            raise UsageError(f"--scale must be positive, got {scale}")
        s1, s2 = PAPER_SIZES[spec.name]
        if quick:
            base = dict(stage1_states=12, stage2_states=6, k_aux=3, n_candidates=4, trials=2, max_steps=2,
                        stage1_workers=1, sweep_ns=(1, 4), sweep_trials=1, model="tiny", sl_epochs=4,
                        dpo_epochs=2, reward_epochs=2)
        else:
            from policy.model import resolve_device

            gpu = resolve_device(device).type == "cuda"
            base = dict(stage1_states=max(2, round(s1 * scale)), stage2_states=max(2, round(s2 * scale)),
                        model="default" if gpu else "small", sl_sl_warm_start=not gpu,
                        sweep_ns=SWEEP_NS if spec.name == "tshirt" else ())
        base.update(overrides)
        return cls(task=spec.name, device=device, **base)

    def __post_init__(self) -> None:
        unknown = sorted(set(self.methods) - set(KNOWN_METHODS))
        if unknown:
            raise UsageError(f"unknown method(s) {unknown}; choose from {list(KNOWN_METHODS)}")
        if self.model not in ("small", "default", "tiny"):
            raise UsageError(f"model must be small, default or tiny, got {self.model!r}")
        for name in ("stage1_states", "stage2_states", "trials", "n_candidates"):
            if getattr(self, name) < 1:
                raise UsageError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.stage1_workers is not None and self.stage1_workers < 1:
            raise UsageError(f"stage1_workers must be at least 1, got {self.stage1_workers}")

    @property
    def steps(self) -> int:
        return self.max_steps or get_task(self.task).max_steps

    def model_config(self):
        from policy.config import ModelConfig

        return ModelConfig.preset(self.model, get_task(self.task))

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    def command(self, out: Path | None = None) -> str:
        """The ``deformpam experiment`` command that makes this configuration (on this device kind)."""
        base = PipelineConfig.for_task(self.task, device=self.device)
        quick = PipelineConfig.for_task(self.task, quick=True, device=self.device)
        ref, args = (quick, ["--quick"]) if self.model == "tiny" and quick.stage1_states == self.stage1_states \
            else (base, [])
        if not args and base.stage1_states != self.stage1_states:
            args.append(f"--scale {self.stage1_states / base.stage1_states:g}")
            ref = PipelineConfig.for_task(self.task, scale=self.stage1_states / base.stage1_states, device=self.device)
        if ref.stage1_states != self.stage1_states:  # a scale cannot say it: the count itself
            args.append(f"--stage1-states {self.stage1_states}")
        if ref.stage2_states != self.stage2_states:
            args.append(f"--stage2-states {self.stage2_states}")
        flags = {"trials": "--trials", "sweep_trials": "--sweep-trials", "model": "--model",
                 "sl_epochs": "--sl-epochs", "dpo_epochs": "--dpo-epochs", "reward_epochs": "--reward-epochs",
                 "low_noise_weight": "--low-noise-weight", "stage1_execute": "--stage1-execute",
                 "stage1_workers": "--stage1-workers", "seed": "--seed",
                 "device": "--device"}
        for field_name, flag in flags.items():
            if getattr(self, field_name) != getattr(ref, field_name):
                args.append(f"{flag} {getattr(self, field_name)}")
        if tuple(self.methods) != tuple(ref.methods):
            args.append("--methods " + ",".join(self.methods))
        if not self.sweep_ns and ref.sweep_ns:
            args.append("--no-sweep")
        if ref.sl_sl_warm_start and not self.sl_sl_warm_start:
            args.append("--sl-sl-from-scratch")
        if out is not None:
            args.append(f"--out {out}")
        return " ".join(["deformpam experiment --task", self.task, *args])


def same_settings(stored: dict[str, Any], config: PipelineConfig) -> bool:
    """A stored ``config.json`` matches ``config``; a field it lacks (a run from before the field
    existed) matches when ``config`` has that field's default. Which methods and N values are evaluated
    only selects stages (each is keyed by its method and N), so those may differ: a run can be extended."""
    defaults = {f.name: f.default for f in dataclasses.fields(PipelineConfig)}
    current = config.to_dict()
    for key, value in current.items():
        if key in SELECTION_FIELDS or key in SPEED_FIELDS:
            continue
        if key in stored:
            if stored[key] != value:
                return False
        elif value != (list(defaults[key]) if isinstance(defaults[key], tuple) else defaults[key]):
            return False
    return not set(stored) - set(current)


@dataclass
class MethodResult:
    """One method's evaluation: per-trial metric curves (step 0 = initial), outcomes, final clouds."""

    name: str
    session: str
    curves: list[list[dict[str, float]]]
    outcomes: list[str]
    steps_to_success: list[int | None]
    final_points: list[np.ndarray] = field(repr=False)
    rewards: list[list[float]] = field(default_factory=list, repr=False)  # per step, when the method scores
    seconds: float = 0.0

    def final(self) -> dict[str, list[float]]:
        return {k: [c[-1][k] for c in self.curves] for k in ("iou", "coverage", "emd")}


@dataclass
class PipelineResult:
    """Everything the report needs, plus where each artefact lives."""

    config: PipelineConfig
    out: Path
    stages: dict[str, dict[str, Any]]
    methods: dict[str, MethodResult]
    sweep: dict[str, dict[int, list[float]]]  # method -> N -> final coverage per trial
    reward_orders: list[dict[str, list[float]]] = field(default_factory=list)  # Fig. 5a data per state
    report: Path | None = None


def curves_of(report: RunReport, store) -> list[list[dict[str, float]]]:
    """Per-trial metric curves from a run: the trial's initial metrics, then the metrics after each step
    (a step that executed nothing holds the previous value)."""
    initial = [t.initial_metrics.to_dict() for t in store.trials(report.session)]
    curves = []
    for first, trial in zip(initial, report.trials, strict=True):
        curve = [dict(first)]
        for st in trial:
            curve.append(st.metrics.to_dict() if st.metrics is not None else dict(curve[-1]))
        curves.append(curve)
    return curves


def steps_to_success(report: RunReport) -> list[int | None]:
    return [len(trial) if outcome == "success" else None for trial, outcome in zip(report.trials, report.outcomes,
                                                                                  strict=True)]


class Pipeline:
    """Runs the stages in order; each is skipped when ``stages.json`` says it finished with this config."""

    def __init__(self, config: PipelineConfig, out: Path, *, progress: Progress | None = None,
                 log: Callable[[str], None] | None = None, finished_only: bool = False):
        """``finished_only``: run nothing new (but the cheap reward-order analysis); report what has finished."""
        self.cfg, self.out = config, Path(out)
        self.finished_only = finished_only
        self.out.mkdir(parents=True, exist_ok=True)
        self.progress = progress or (lambda *_: None)
        self.log = log or (lambda _: None)
        self.stages_file = self.out / "stages.json"
        cfg_file = self.out / "config.json"
        self.stages: dict[str, dict[str, Any]] = {}
        if self.stages_file.exists() and cfg_file.exists():
            if same_settings(json.loads(cfg_file.read_text()), config):
                self.stages = json.loads(self.stages_file.read_text())
            else:
                raise UsageError(f"{self.out} holds a run with other settings (see {cfg_file}); choose another --out "
                                 "or delete it")
        if not finished_only:
            cfg_file.write_text(json.dumps(config.to_dict(), indent=2))
        elif not self.stages:
            raise UsageError(f"nothing to report in {self.out}: no finished stage with these settings")
        self.store = open_store(self.out / "sessions", create=not finished_only)

    def close(self) -> None:
        self.store.close()

    # -- bookkeeping -------------------------------------------------------------------------------
    def _stage(self, name: str, fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        if name in self.stages:
            self.log(f"{name}: done in an earlier run ({self.stages[name]['seconds']:.0f} s), skipped")
            return self.stages[name]
        if self.finished_only and name != "reward_orders":
            raise NotFinished(name)
        t0 = time.perf_counter()
        info = fn()
        info["seconds"] = time.perf_counter() - t0
        self.stages[name] = info
        if not self.finished_only:  # a report-only reader must not overwrite a running pipeline's record
            self.stages_file.write_text(json.dumps(self.stages, indent=2, default=str))
        self.log(f"{name}: {info['seconds']:.0f} s")
        return info

    def _here(self, recorded: str) -> Path:
        """A checkpoint folder a finished stage recorded, found in this run folder: stages write
        ``<run>/<name>``, so a run folder that was moved or copied keeps using its own models."""
        here = self.out / Path(recorded).name
        return here if (here / "policy.json").exists() or (here / "reward.json").exists() else Path(recorded)

    def _on_step(self, label: str, total: int) -> Callable:
        done = [0]

        def cb(trial: int, out) -> None:
            done[0] += 1
            self.progress(label, done[0], total)
        return cb

    def _train_cfg(self, epochs: int | None):
        from policy.config import DiffusionConfig
        from policy.train_sl import TrainConfig

        kw = {"epochs": epochs} if epochs is not None else {}
        return TrainConfig(model=self.cfg.model_config(), diffusion=DiffusionConfig(), seed=self.cfg.seed,
                           device=self.cfg.device, progress=False, low_noise_weight=self.cfg.low_noise_weight, **kw)

    # -- stages ------------------------------------------------------------------------------------
    def collect_stage1(self) -> dict[str, Any]:
        c = self.cfg
        from console.runtime.headless import run_headless
        from console.runtime.operators import expert_choice
        from hardware.host import usable_cores
        from hardware.sim.vetted import LookaheadPool

        workers = c.stage1_workers if c.stage1_workers is not None else (2 if usable_cores() > 1 else 1)
        with LookaheadPool(workers) if workers > 1 else contextlib.nullcontext() as pool:
            rep = run_headless(c.task, "guided", self.store, states=c.stage1_states, seed=c.seed,
                               choose=expert_choice(c.k_aux, execute=c.stage1_execute, pool=pool),
                               on_step=self._on_step("stage 1: expert collection", c.stage1_states))
        return {"session": rep.session, "states": c.stage1_states, "trials": len(rep.trials),
                "lookahead_workers": workers}

    def train_sl(self, name: str, sessions: tuple[str, ...], with_stage2_a0: bool,
                 warm_from: Path | None = None) -> dict[str, Any]:
        """Stage-1 training on the given sessions; ``warm_from``: start from that checkpoint's weights
        for a third of its epochs (unless ``sl_sl_epochs`` says otherwise)."""
        from dataclasses import replace

        from policy.checkpoint import read_meta
        from policy.train_sl import train

        data = build_sl_dataset(self.store, Selection(task=self.cfg.task, sessions=sessions),
                                use_ranking_a0=with_stage2_a0)
        cfg = self._train_cfg(self.cfg.sl_epochs)
        if warm_from is not None:
            done = int(read_meta(warm_from)["training"]["epochs"])
            cfg = replace(cfg, init_from=str(warm_from), epochs=self.cfg.sl_sl_epochs or max(1, done // 3))
        self.progress(f"training {name}", 0, 1)
        summary = train(data, self.cfg.task, self.out / name, cfg)
        self.progress(f"training {name}", 1, 1)
        return {"checkpoint": str(self.out / name), "states": len(data.states), "summary": summary}

    def train_heatmap(self, session: str) -> dict[str, Any]:
        """The heatmap head (not the paper's) on the same stage-1 states, network preset and seed as SL."""
        from policy.heatmap import HeatmapTrainConfig, train_heatmap

        data = build_sl_dataset(self.store, Selection(task=self.cfg.task, sessions=(session,)))
        kw = {"epochs": self.cfg.sl_epochs} if self.cfg.sl_epochs is not None else {}
        self.progress("training heatmap", 0, 1)
        summary = train_heatmap(data, self.cfg.task, self.out / "heatmap", HeatmapTrainConfig(
            model=self.cfg.model_config(), seed=self.cfg.seed, device=self.cfg.device, progress=False, **kw))
        self.progress("training heatmap", 1, 1)
        return {"checkpoint": str(self.out / "heatmap"), "states": len(data.states), "summary": summary}

    def collect_stage2(self, sl_dir: Path, proposer: str = "sl") -> dict[str, Any]:
        """Stage-2 ranking on the proposals of ``sl_dir`` (``proposer``: "sl", or "heatmap" for the
        heatmap head's own stage 2, on the same seeds)."""
        from console.runtime.headless import run_headless
        from console.runtime.operators import oracle_choice
        from policy.methods import build_method

        c = self.cfg
        method = build_method(proposer, {proposer: sl_dir}, device=c.device)
        rep = run_headless(c.task, "ranking", self.store, states=c.stage2_states, seed=c.seed + STAGE2_SEED,
                           method=method, n_candidates=c.n_candidates, choose=oracle_choice(c.k_aux),
                           on_step=self._on_step("stage 2: on-policy ranking", c.stage2_states))
        return {"session": rep.session, "states": c.stage2_states, "trials": len(rep.trials)}

    def train_heatmap_dpo(self, sl_dir: Path, session: str) -> dict[str, Any]:
        from policy.heatmap_dpo import HeatmapDPOConfig, train_heatmap_dpo

        return self._train_on_preferences("heatmap_dpo", "training heatmap DPO", train_heatmap_dpo,
                                          HeatmapDPOConfig, self.cfg.dpo_epochs, sl_dir, session)

    def train_dpo(self, sl_dir: Path, session: str) -> dict[str, Any]:
        from policy.dpo import DPOConfig, train_dpo

        return self._train_on_preferences("dpo", "training DPO", train_dpo, DPOConfig, self.cfg.dpo_epochs,
                                          sl_dir, session)

    def train_reward(self, sl_dir: Path, session: str) -> dict[str, Any]:
        from policy.explicit import RewardConfig, train_reward

        return self._train_on_preferences("reward", "training reward head", train_reward, RewardConfig,
                                          self.cfg.reward_epochs, sl_dir, session)

    def _train_on_preferences(self, name: str, label: str, trainer, config_cls, epochs: int | None, sl_dir: Path,
                              session: str) -> dict[str, Any]:
        """A stage-2 trainer (``train_dpo`` or ``train_reward``) on the ranking session's preference states."""
        data = build_preference_dataset(self.store, Selection(task=self.cfg.task, sessions=(session,)))
        kw = {"epochs": epochs} if epochs is not None else {}
        self.progress(label, 0, 1)
        summary = trainer(sl_dir, data, self.out / name,
                          config_cls(seed=self.cfg.seed, device=self.cfg.device, progress=False, **kw))
        self.progress(label, 1, 1)
        return {"checkpoint": str(self.out / name), "states": len(data.states), "summary": summary}

    def evaluate(self, name: str, checkpoints: dict[str, Path], *, n: int, trials: int,
                 label: str | None = None) -> MethodResult:
        from console.runtime.headless import run_headless
        from policy.methods import build_method

        c = self.cfg
        label = label or name
        method = build_method(name, checkpoints, device=c.device)
        t0 = time.perf_counter()
        rep = run_headless(c.task, "autonomous", self.store, trials=trials, steps=c.steps, seed=EVAL_SEED,
                           method=method, n_candidates=n,
                           on_step=self._on_step(f"evaluating {label}", trials * c.steps))
        self.progress(f"evaluating {label}", trials * c.steps, trials * c.steps)
        rewards = [list(s.rewards) for trial in rep.trials for s in trial if s.rewards is not None]
        return MethodResult(name, rep.session, curves_of(rep, self.store), rep.outcomes, steps_to_success(rep),
                            rep.final_points, rewards, time.perf_counter() - t0)

    def _eval_stage(self, key: str, name: str, ckpts: dict[str, Path], n: int, trials: int) -> MethodResult:
        """An evaluation as a stage: the result is re-read from the store and an ``.npz`` of final clouds."""
        npz = self.out / "eval" / f"{key.replace('+', '_')}.npz"

        def run() -> dict[str, Any]:
            res = self.evaluate(name, ckpts, n=n, trials=trials, label=key)
            npz.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(npz, *res.final_points)
            return {"session": res.session, "curves": res.curves, "outcomes": res.outcomes,
                    "steps_to_success": res.steps_to_success, "rewards": res.rewards, "eval_s": res.seconds,
                    "final_points": str(npz)}

        info = self._stage(key, run)
        with np.load(npz if npz.exists() else info["final_points"]) as z:
            finals = [z[k] for k in sorted(z.files, key=lambda s: int(s.split("_")[1]))]
        return MethodResult(name, info["session"], info["curves"], info["outcomes"], info["steps_to_success"],
                            finals, info["rewards"], info["eval_s"])

    def run(self) -> PipelineResult:
        """Stages in the order that gets the central comparison (SL against DeformPAM) first: an
        interrupted run has the most informative part done."""
        c = self.cfg
        try:
            s1 = self._stage("stage1_collect", self.collect_stage1)
            sl = self._here(self._stage("train_sl", lambda: self.train_sl("sl", (s1["session"],), False))["checkpoint"])
            need = {r for m in c.methods for r in _roles(m)} | ({"dpo"} if c.sweep_ns else set())
            # stage 2 only when a stage-2 model is evaluated (an SL-only study skips it)
            s2 = (self._stage("stage2_collect", lambda: self.collect_stage2(sl))
                  if need - {"sl", "heatmap", "heatmap-dpo"} else None)
        except NotFinished as exc:
            raise UsageError(f"nothing to report in {self.out} yet: stage {exc} has not finished") from None
        ckpts: dict[str, Path] = {"sl": sl}
        trainers = {
            "dpo": lambda: self._here(self._stage("train_dpo", lambda: self.train_dpo(sl, s2["session"]))["checkpoint"]),
            "reward": lambda: self._here(
                self._stage("train_reward", lambda: self.train_reward(sl, s2["session"]))["checkpoint"]),
            "heatmap": lambda: self._here(self._stage("train_heatmap", lambda: self.train_heatmap(s1["session"]))[
                "checkpoint"]),
            "heatmap-dpo": lambda: self._here(self._stage("train_heatmap_dpo", lambda: self.train_heatmap_dpo(
                ckpts["heatmap"], self._stage("stage2_collect_heatmap", lambda: self.collect_stage2(
                    ckpts["heatmap"], "heatmap"))["session"]))["checkpoint"]),
            "sl+sl": lambda: self._here(self._stage("train_sl_sl", lambda: self.train_sl(
                "sl_sl", (s1["session"], s2["session"]), True,
                warm_from=sl if c.sl_sl_warm_start else None))["checkpoint"]),
        }
        methods: dict[str, MethodResult] = {}
        order = sorted(c.methods, key=lambda m: EVAL_ORDER.index(m))
        for name in order:
            roles = _roles(name)
            try:
                for r in roles:
                    if r not in ckpts:
                        ckpts[r] = Path(trainers[r]())
                methods[name] = self._eval_stage(f"eval:{name}", name, {r: ckpts[r] for r in roles},
                                                 c.n_candidates, c.trials)
            except NotFinished as exc:
                self.log(f"eval:{name}: not reported ({exc} has not finished)")
        methods = {m: methods[m] for m in c.methods if m in methods}  # report in the configured order
        sweep: dict[str, dict[int, list[float]]] = {}
        for name in SWEEP_METHODS if c.sweep_ns else ():
            for n in c.sweep_ns:
                try:
                    for r in _roles(name):
                        if r not in ckpts:
                            ckpts[r] = Path(trainers[r]())
                    res = self._eval_stage(f"sweep:{name}:N={n}", name, {r: ckpts[r] for r in _roles(name)}, n,
                                           c.sweep_trials)
                except NotFinished:
                    continue
                sweep.setdefault(name, {})[n] = res.final()["coverage"]
        orders = []
        if "dpo" in ckpts and "deformpam" in methods:
            orders = self._stage("reward_orders", lambda: {"states": reward_by_sampling_order(
                self.store, methods.get("deformpam"), ckpts["sl"], ckpts["dpo"], c.device)})["states"]
        return PipelineResult(c, self.out, self.stages, methods, sweep, orders)


class NotFinished(Exception):
    """A stage a ``finished_only`` pipeline would have had to run (its name is the message)."""


def _roles(name: str) -> tuple[str, ...]:
    from policy.methods import method_spec

    return method_spec(name).requires


def reward_by_sampling_order(store, deformpam: MethodResult | None, sl_dir: Path, dpo_dir: Path, device: str,
                             max_states: int = 60) -> list[dict[str, list[float]]]:
    """Fig. 5a's data: for recorded decision states, the candidates' implicit rewards normalised to
    [0, 1] within the state, listed in the SL model's own likelihood order (lowest denoising error
    first, the ELBO proxy of "most probable sample"). Flat curves mean the sampler's preference says
    nothing about the reward, which is why re-scoring helps."""
    if deformpam is None:
        return []
    from policy.checkpoint import load_policy
    from policy.rewards import ImplicitScorer

    sl, dpo = load_policy(sl_dir, device=device), load_policy(dpo_dir, device=device)
    scorer = ImplicitScorer(dpo, sl)
    out = []
    for st in store.steps(deformpam.session, load_observation=True):
        rec = st.record
        if len(out) >= max_states:
            break
        if rec.observation is None or len(rec.candidates) < 2:
            continue
        pts = np.stack([a.points for a in rec.candidates]).astype(np.float32)
        cloud = rec.observation.cloud
        seed = 7 + len(out)
        err_dpo, err_sl = scorer.denoising_errors(cloud, pts, seed=seed)
        rewards = (-scorer.beta_t * (err_dpo - err_sl)).mean(axis=0)
        sl_err = err_sl.mean(axis=0)
        span = float(rewards.max() - rewards.min())
        norm = (rewards - rewards.min()) / span if span > 0 else np.full_like(rewards, 0.5)
        order = np.argsort(sl_err, kind="stable")
        out.append({"normalised_reward": [float(v) for v in norm[order]],
                    "sl_error": [float(v) for v in sl_err[order]]})
    return out
