"""The performance summary (``deformpam bench perf``): one run that gathers what the other benches measure.

Each figure comes from the bench that owns it (``hardware.sim.rollout.time_primitives``,
``policy.bench_score.bench_score``, ``hardware.bench.bench_safety``, ``sessions.bench.bench_record``,
``console.viewer.bench.bench_update``), so the summary and the detailed benches cannot drift apart. On top,
the decision latency of whole steps on the simulated cell, wired as a real cell is
(``console.runtime.wiring.build_cell_loop``): capture → segmentation → propose + score → safety check until a
candidate passes, i.e. from the camera to a checked plan, one median over ``steps`` steps.
"""

from __future__ import annotations

import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from hardware.errors import UsageError

SIZES = ("default", "tiny")
#: Methods whose decision ``bench perf`` times on the cell: the paper's, and the heatmap head's two.
PERF_METHODS = ("deformpam", "heatmap", "heatmap-pam")


@dataclass(frozen=True)
class Figure:
    """One measured figure: the median of ``n`` samples in ``unit``, what it times and which bench measured it."""

    median: float
    unit: str
    n: int
    what: str
    source: str

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class PerfConfig:
    """What ``gather`` measures.

    steps: whole decisions timed on the simulated cell (after one warm-up step).
    repeats: samples of each component figure (the benches' own repeats).
    n: candidates per decision. size: the untrained models' size when no checkpoint is given
        ("default" = the task's real network; "tiny" = a smoke-test network, not representative).
    policy / dpo: SL and DPO checkpoint folders (optional; without --dpo a perturbed copy of the SL model
        stands in for it, which times the same computation but ranks nothing).
    paper: also time propose + score at the paper code's settings (100 DDIM steps, 100 reward draws),
        interleaved with the defaults in the same repeats, and report their ratio (issue 16).
    method: whose decision the cell's steps time: "deformpam" (the diffusion models above), or the
        heatmap head's "heatmap" / "heatmap-pam" (``heatmap`` / ``heatmap_dpo`` checkpoints; their propose +
        score is also timed beside the diffusion figures, and its ratio to the paper's settings reported).
    """

    task: str = "rope"
    steps: int = 20
    repeats: int = 10
    n: int = 8
    size: str = "default"
    policy: Path | None = None
    dpo: Path | None = None
    seed: int = 0
    device: str = "auto"
    paper: bool = True
    method: str = "deformpam"
    heatmap: Path | None = None
    heatmap_dpo: Path | None = None

    def __post_init__(self) -> None:
        if self.steps < 1 or self.repeats < 1 or self.n < 1:
            raise UsageError("--steps, --repeats and the candidate count must be at least 1")
        if self.size not in SIZES:
            raise UsageError(f"size must be one of {SIZES}, got {self.size!r}")
        if self.dpo is not None and self.policy is None:
            raise UsageError("--dpo needs --policy: the SL model it was finetuned from proposes and is the reference")
        if self.method not in PERF_METHODS:
            raise UsageError(f"--method must be one of {PERF_METHODS}, got {self.method!r}")
        if self.method == "deformpam" and (self.heatmap or self.heatmap_dpo):
            raise UsageError("--heatmap / --heatmap-dpo time the heatmap head's methods: add --method heatmap or "
                             "--method heatmap-pam")
        if self.method != "deformpam" and self.heatmap is None:
            raise UsageError(f"--method {self.method} needs --heatmap CKPT (a trained heatmap head)")
        if self.method == "heatmap-pam" and self.heatmap_dpo is None:
            raise UsageError("--method heatmap-pam needs --heatmap-dpo CKPT (the head's DPO finetune) as well")


def perf_models(cfg: PerfConfig):
    """(SL policy, DPO policy, description): the given checkpoints, or untrained models said to be so."""
    from policy.bench_score import default_pair, perturbed_copy
    from policy.checkpoint import load_policy
    from policy.config import ModelConfig

    if cfg.policy is None:
        sl, dpo = default_pair(cfg.task, device=cfg.device, seed=cfg.seed,
                               model=ModelConfig.tiny() if cfg.size == "tiny" else None)
        note = (f"untrained {cfg.size}-size models (an SL model and a perturbed copy as its DPO model): latency "
                "only; pass --policy/--dpo for trained checkpoints")
        source = "untrained"
    else:
        sl = load_policy(cfg.policy, task=cfg.task, device=cfg.device)
        dpo = load_policy(cfg.dpo, task=cfg.task, device=cfg.device) if cfg.dpo else perturbed_copy(sl, seed=cfg.seed + 1)
        source = "checkpoints" if cfg.dpo else "sl checkpoint + perturbed copy"
        note = (f"SL {cfg.policy}" + (f", DPO {cfg.dpo}" if cfg.dpo else ", a perturbed copy as the DPO model "
                                      "(latency only)"))
    info = {"source": source, "note": note, "sl": sl.model_id, "dpo": dpo.model_id,
            "n_params": sum(p.numel() for p in sl.net.parameters()), "size": cfg.size if cfg.policy is None else None}
    return sl, dpo, info


def heatmap_method(cfg: PerfConfig):
    """The heatmap head's method of ``cfg`` (None for deformpam), from its checkpoints."""
    from policy.methods import build_method

    if cfg.method == "deformpam":
        return None
    ckpts = {"heatmap": cfg.heatmap} | ({"heatmap-dpo": cfg.heatmap_dpo} if cfg.method == "heatmap-pam" else {})
    return build_method(cfg.method, ckpts, device=cfg.device)


def _method(sl, dpo, cfg: PerfConfig):
    from policy.methods import METHODS, Method
    from policy.rewards import ImplicitScorer

    scorer = ImplicitScorer(dpo, sl, check_reference=cfg.dpo is not None)
    return Method(METHODS["deformpam"], sl, scorer, identities={"sl": sl.model_id, "dpo": dpo.model_id})


def _ms(values: list[float]) -> float:
    return statistics.median(values) * 1e3


def decision_latency(cfg: PerfConfig, method, after_step: Callable[[Any, Any], None] | None = None,
                     ) -> tuple[Figure, dict[str, Figure], dict[str, int]]:
    """Whole steps on the simulated cell: capture, segment, propose + score, check (RAS with fallback).

    Each chosen plan is executed (untimed) so the next step sees a new state; a step where no candidate
    passes the check still counts (the decision ended, without a plan) and is counted in ``no_plan``.
    ``after_step(cloud, decision)`` runs untimed after each decision (e.g. a viewer update, whose
    sending then competes with the next decision as in the console)."""
    from console.runtime.wiring import build_cell_loop
    from hardware.errors import SegmentationError
    from sessions import SQLiteSessionStore

    phases: dict[str, list[float]] = {k: [] for k in ("capture", "segment", "propose", "score", "check")}
    total: list[float] = []
    counts = {"steps": 0, "plans": 0, "no_plan": 0, "resets": 0}

    with tempfile.TemporaryDirectory(prefix="deformpam-perf-") as tmp:
        store = SQLiteSessionStore(Path(tmp))
        setup = build_cell_loop(cfg.task, store, "autonomous", seed=cfg.seed, method=method, n_candidates=cfg.n)
        loop = setup.loop

        def check(action):
            try:
                return loop.check(action)
            except ValueError as exc:  # off the table or the wrong primitive: refused before planning
                return False, str(exc)

        try:
            attempt = 0
            while counts["steps"] < cfg.steps and attempt < 3 * (cfg.steps + 1):
                attempt += 1
                t0 = time.perf_counter()
                frame = loop.camera.capture()
                t1 = time.perf_counter()
                try:
                    cloud = loop.segmenter.segment(frame).cloud
                except SegmentationError:  # the object left the view: a new initial state
                    setup.sim.reset(cfg.seed + attempt)
                    counts["resets"] += 1
                    continue
                t2 = time.perf_counter()
                dec = method.propose_and_select(cloud, cfg.n, seed=cfg.seed + attempt, check=check)
                t3 = time.perf_counter()
                if attempt > 1:  # the first step warms open3d, the ray cache and the networks
                    counts["steps"] += 1
                    total.append(t3 - t0)
                    for k, v in (("capture", t1 - t0), ("segment", t2 - t1), ("propose", dec.timings_ms["propose"] / 1e3),
                                 ("score", dec.timings_ms["score"] / 1e3), ("check", dec.timings_ms["select"] / 1e3)):
                        phases[k].append(v)
                    counts["plans" if dec.selection.ok else "no_plan"] += 1
                if after_step is not None:
                    after_step(cloud, dec)
                if dec.selection.ok:
                    loop.robot.execute(dec.selection.check_result.plan)
        finally:
            setup.close()
            store.close()
    if not total:
        raise RuntimeError(f"no step of '{cfg.task}' could be segmented in {attempt} attempts")
    what = {"capture": "FakeCamera.capture (640 x 480 RGB-D render)",
            "segment": "Open3DSegmenter.segment of that frame",
            "propose": f"propose N = {cfg.n} from the segmented cloud",
            "score": f"implicit reward of the {cfg.n} candidates (encoding reused)",
            "check": "SafetyChecker.check of candidates in reward order until one passes"}
    parts = {k: Figure(_ms(v), "ms", len(v), what[k], "console.bench.perf.decision_latency") for k, v in phases.items()}
    fig = Figure(_ms(total), "ms", len(total),
                 "one step from capture to a checked plan: capture + segment + propose + score + check",
                 f"console.bench.perf.decision_latency (console.runtime.wiring.build_cell_loop, method {method.name})")
    return fig, parts, counts


def gather(cfg: PerfConfig, status: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every figure of the summary, as a JSON-ready dict (``figures``: name -> Figure fields)."""
    import torch

    from hardware.bench import bench_safety
    from hardware.sim.rollout import time_primitives
    from policy.bench_score import bench_score

    say = status or (lambda _msg: None)
    load0 = os.getloadavg()
    t_start = time.perf_counter()
    figures: dict[str, Figure] = {}
    left_out: dict[str, str] = {}
    say("models")
    sl, dpo, models = perf_models(cfg)
    hm = heatmap_method(cfg)
    if hm is not None:
        models["heatmap"] = dict(hm.identities)

    say("simulated cell: physics of one primitive")
    sim = time_primitives(cfg.task, n_steps=cfg.repeats, seed=cfg.seed)
    figures["sim_step"] = Figure(_ms(sim), "ms", len(sim), f"physics of one scripted-expert {cfg.task} primitive",
                                 "hardware.sim.rollout.time_primitives")

    say("policy: propose and score")
    sc = bench_score(sl, dpo, n=cfg.n, repeats=cfg.repeats, warmup=1, unbatched_repeats=0, paper=cfg.paper,
                     seed=cfg.seed, extra={cfg.method: hm} if hm is not None else None)
    src = "policy.bench_score.bench_score"
    figures["propose"] = Figure(sc["propose_ms"], "ms", cfg.repeats, f"propose N = {cfg.n} ({sc['ddim_steps']} DDIM "
                                f"steps, {sc['n_points']}-point cloud)", src)
    figures["score"] = Figure(sc["score_ms"], "ms", cfg.repeats, f"implicit reward of N = {cfg.n} candidates x M = "
                              f"{sc['draws']} draws, batched", src)
    figures["propose_score"] = Figure(sc["decision_ms"], "ms", cfg.repeats,
                                      "propose + score + argmax (deformpam, proposal's encoding reused)", src)
    if hm is not None:
        figures["method_propose_score"] = Figure(sc["extra_decision_ms"][cfg.method], "ms", cfg.repeats,
                                                 f"propose + score + argmax of {cfg.method} (the heatmap head), "
                                                 "in the same repeats", src)

    say("safety check and segmentation")
    sf = bench_safety(repeats=cfg.repeats, seed=cfg.seed, tasks=(cfg.task,))
    src = "hardware.bench.bench_safety"
    for key, count, name, what in (
            ("check_ms", "n_check", "safety_check", "SafetyChecker.check of a reachable action, straight moves"),
            ("check_planned_ms", "n_planned", "safety_check_planned", "the same from a start that needs OMPL planning"),
            ("segment_ms", "n_segment", "segment", "Open3DSegmenter.segment of one FakeCamera frame")):
        n = int(sf[count])
        if n:
            figures[name] = Figure(float(sf[key]), "ms", n, what, src)
        else:
            left_out[name] = "no sample in this run (no start needing a plan was found)"

    say("session store: record one step")
    from sessions.bench import bench_record

    with tempfile.TemporaryDirectory(prefix="deformpam-perf-store-") as tmp:
        rec = bench_record(Path(tmp), cfg.repeats, cfg.repeats, 3000, cfg.n, 20)
    figures["session_record"] = Figure(rec["record_step_ms"], "ms", cfg.repeats,
                                       f"SessionStore.record_step, 3000 points + {cfg.n} candidates, durable",
                                       "sessions.bench.bench_record")

    say("viewer: scene update")
    from console.viewer.bench import bench_update

    vw = bench_update(cfg.repeats, 3000, cfg.n)
    figures["viewer_update"] = Figure(vw["update_ms"]["median"], "ms", cfg.repeats,
                                      f"Viewer.update with a new 3000-point cloud and {cfg.n} candidates (server side)",
                                      "console.viewer.bench.bench_update")
    if vw["delivered_ms"]["median"] is not None:
        figures["viewer_delivered"] = Figure(vw["delivered_ms"]["median"], "ms", vw["delivered_ms"]["received"],
                                             "the same until a connected client received it",
                                             "console.viewer.bench.bench_update")

    settings: dict[str, Any] = {}
    if cfg.paper:  # the same repeats timed both, interleaved: a ratio the machine's noise cannot fake
        settings = {
            "default_settings": {"median": sc["decision_ms"], "unit": "ms", "n": cfg.repeats,
                                 "ddim_steps": sc["ddim_steps"], "draws": sc["draws"],
                                 "what": "propose + score + argmax at the product's defaults"},
            "paper_settings": {"median": sc["paper_decision_ms"], "unit": "ms", "n": cfg.repeats,
                               "ddim_steps": sc["paper_ddim_steps"], "draws": sc["paper_draws"],
                               "what": "the same at the paper code's settings"},
            "paper_settings_ratio": sc["paper_decision_ms"] / sc["decision_ms"],
        }
        if hm is not None:
            settings["method_settings"] = {"median": sc["extra_decision_ms"][cfg.method], "unit": "ms",
                                           "n": cfg.repeats, "method": cfg.method,
                                           "what": f"propose + score + argmax of {cfg.method} at its defaults"}
            settings["method_paper_ratio"] = sc["paper_decision_ms"] / sc["extra_decision_ms"][cfg.method]

    say(f"decision latency over {cfg.steps} steps on the simulated cell")
    fig, parts, counts = decision_latency(cfg, hm if hm is not None else _method(sl, dpo, cfg))
    figures["decision_latency"] = fig
    return {
        **settings,
        "benchmark": "perf",
        "task": cfg.task,
        "method": cfg.method,
        "figures": {k: v.to_json() for k, v in figures.items()},
        "decision_phases": {k: v.to_json() for k, v in parts.items()},
        "decision_counts": counts,
        "left_out": left_out,
        "models": models,
        "n": cfg.n,
        "steps": cfg.steps,
        "repeats": cfg.repeats,
        "device": str(sl.device),
        "threads": torch.get_num_threads(),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "cpus": os.cpu_count(),
        "load_average": {"start": round(load0[0], 2), "end": round(os.getloadavg()[0], 2)},
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
