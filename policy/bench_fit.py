"""Can the network place an action on the cloud? Sample fidelity on the states it was trained on.

ε-MSE falling is no proof that samples land where the annotations are (measured: validation
loss halved while samples stayed worse than a cloud-blind sampler). This module measures what
matters for the robot: the share of samples whose two points both lie within 2 cm of one
annotated action of the same state, and the median distance to the nearest one. The sampler
driven by the exact denoiser of those actions (``exact_denoiser``) gives the floor that the
schedule alone allows, so a schedule change that costs precision shows up without training.

States come from the simulated cell through the real observation path (fake camera, open3d
segmentation), annotated by the vetted expert, as guided collection records them.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hardware.tasks import TaskSpec, get_task
from policy.config import ModelConfig
from policy.data import SLSample, state_actions
from policy.diffusion import exact_denoiser
from policy.model import DiffusionPolicy

WITHIN_M = 0.02


def collect_fit_states(task: TaskSpec | str, n_states: int, seed: int = 0, per_trial: int = 2, k: int = 9,
                       progress: Callable[[int], None] | None = None, cells: list | None = None) -> list[SLSample]:
    """``n_states`` annotated states: the expert's trajectories from seeds ``seed, seed + 1, …``, the first
    ``per_trial`` steps of each, observed by the fake camera and segmented by open3d. With ``cells`` (a
    list), a clone of each state's simulated cell is appended to it, for lookahead gains of samples."""
    from hardware.cell import load_cell
    from hardware.segmentation import Open3DSegmenter
    from hardware.sim.camera import FakeCamera
    from hardware.sim.registry import make_cell, make_expert

    task = get_task(task) if isinstance(task, str) else task
    expert = make_expert(task.name)
    segmenter = Open3DSegmenter(task, load_cell())
    out: list[SLSample] = []
    s = seed
    while len(out) < n_states:
        cell = make_cell(task.name, s)
        camera = FakeCamera(cell, seed=s)
        camera.connect()
        rng = np.random.default_rng([s, 17])
        for _ in range(per_trial):
            if len(out) == n_states or cell.is_success():
                break
            cloud = segmenter.segment(camera.capture()).cloud.points
            ann = expert.annotate(cell, k=k, rng=rng)
            out.append(SLSample.from_actions(cloud, [ann.a0.points, *(a.points for a in ann.auxiliary)],
                                             trial=s, session="fit", split="train"))
            if cells is not None:
                cells.append(cell.clone())
            if progress:
                progress(len(out))
            cell.step(ann.a0, with_emd=False)
        camera.disconnect()
        s += 1
    return out


def nearest_label_distance(samples: np.ndarray, labels: np.ndarray, ordered: bool) -> np.ndarray:
    """For samples (n, 2, 3) and labels (L, 2, 3): each sample's distance (m) to its nearest label, where
    the distance of two actions is the larger of their two point distances (both points must be close);
    for unordered primitives either order of the label counts."""
    return nearest_label(samples, labels, ordered)[0]


def nearest_label(samples: np.ndarray, labels: np.ndarray, ordered: bool) -> tuple[np.ndarray, np.ndarray]:
    """(distance (n,), per-point distances (n, 2)) of each sample to its nearest label, as above."""
    per = np.linalg.norm(samples[:, None] - labels[None], axis=-1)  # (n, L, 2)
    if not ordered:
        swapped = np.linalg.norm(samples[:, None] - labels[None, :, ::-1], axis=-1)
        per = np.where(swapped.max(-1, keepdims=True) < per.max(-1, keepdims=True), swapped, per)
    d = per.max(-1)
    best = d.argmin(axis=1)
    rows = np.arange(len(samples))
    return d[rows, best], per[rows, best]


@dataclass(frozen=True)
class Fidelity:
    """How close samples land to the annotations. within: share within ``WITHIN_M`` of one label;
    median_cm: median distance to the nearest label; n: samples measured."""

    within: float
    median_cm: float
    n: int
    point_median_cm: tuple[float, float] = (float("nan"), float("nan"))

    def to_dict(self) -> dict[str, float]:
        return {"within_2cm": self.within, "median_cm": self.median_cm, "n": self.n,
                "point_median_cm": list(self.point_median_cm)}


def _summarise(found: list[tuple[np.ndarray, np.ndarray]]) -> Fidelity:
    if not found:
        return Fidelity(float("nan"), float("nan"), 0)
    d = np.concatenate([f[0] for f in found])
    per = np.concatenate([f[1] for f in found])
    return Fidelity(float(np.mean(d <= WITHIN_M)), float(np.median(d) * 100), int(len(d)),
                    (float(np.median(per[:, 0]) * 100), float(np.median(per[:, 1]) * 100)))


def sample_fidelity(policy: DiffusionPolicy, states, n: int = 32, seed: int = 0, steps: int | None = None) -> Fidelity:
    """The policy's ``n`` proposals per state against that state's labels (world frame, after clipping)."""
    ordered = policy.task.primitive.ordered
    dists = []
    for i, st in enumerate(states):
        cands = policy.propose(st.points, n=n, seed=seed + i, steps=steps)
        dists.append(nearest_label(cands.points, state_actions(st), ordered))
    return _summarise(dists)


def oracle_fidelity(policy: DiffusionPolicy, states, n: int = 32, seed: int = 0, steps: int | None = None) -> Fidelity:
    """The same measure for the policy's sampler driven by the exact denoiser of each state's labels:
    the precision the schedule allows a perfect network."""
    ordered = policy.task.primitive.ordered
    dists = []
    for i, st in enumerate(states):
        labels = state_actions(st)
        frame = policy.normalizer.frame(np.asarray(st.points, dtype=np.float32))
        modes = torch.from_numpy(frame.to_norm(labels).astype(np.float32))[None]
        gen = torch.Generator().manual_seed(seed + i)
        noise = torch.randn((1, n, 2, 3), generator=gen)
        x = policy.diffusion.sample(exact_denoiser(policy.diffusion, modes), noise, steps=steps, generator=gen)[0]
        world = policy.task.clip_to_workspace(frame.to_world(x.numpy()))
        dists.append(nearest_label(world, labels, ordered))
    return _summarise(dists)


def _reach_from_cloud(target: np.ndarray, xyz: np.ndarray, reach: float) -> np.ndarray:
    """The nearest cloud point to each target (n, 3), moved towards it by a perfect offset of at most ``reach``."""
    near = xyz[np.linalg.norm(target[:, None] - xyz[None], axis=-1).argmin(axis=1)]
    gap = target - near
    size = np.linalg.norm(gap, axis=-1, keepdims=True)
    return near + gap * np.minimum(1.0, reach / np.maximum(size, 1e-12))


def heatmap_oracle_fidelity(policy, states, seed: int = 0) -> Fidelity:
    """The precision the head's form allows a perfect network: every label with its first point (and, with
    ``second="points"``, its second) moved to the nearest point of the policy's own input cloud (the only
    places a heatmap can choose) and from there by the refinement offset (up to its bound), a mixture's
    second point exact; measured like ``policy.bench_fit.sample_fidelity``."""
    d, per = [], []
    for i, st in enumerate(states):
        labels = state_actions(st)
        xyz, frame = policy.normalizer.prepare(np.asarray(st.points, np.float32), np.random.default_rng(seed + i))
        norm = frame.to_norm(labels)
        reach = policy.net.max_refine if policy.net.refine is not None else 0.0

        first = _reach_from_cloud(norm[:, 0], xyz, reach)
        second = _reach_from_cloud(norm[:, 1], xyz, reach) if policy.net.points_second else first + norm[:, 1] - norm[:, 0]
        snapped = np.stack([first, second], axis=1)
        got = nearest_label(policy.task.clip_to_workspace(frame.to_world(snapped)), labels, policy.task.primitive.ordered)
        d.append(got[0])
        per.append(got[1])
    dd, pp = np.concatenate(d), np.concatenate(per)
    return Fidelity(float(np.mean(dd <= WITHIN_M)), float(np.median(dd) * 100), len(dd),
                    (float(np.median(pp[:, 0]) * 100), float(np.median(pp[:, 1]) * 100)))


def sample_gains(policy: DiffusionPolicy, states, cells, n: int = 8, seed: int = 0) -> dict[str, float]:
    """Mean one-step lookahead gain (the task's success metric) of the policy's samples and of the labelled
    a0 on the same simulated states: what the fidelity figures mean for the task."""
    from hardware.sim.vetted import lookahead_gain

    got, ref, failed = [], [], 0
    for i, (st, cell) in enumerate(zip(states, cells, strict=True)):
        cands = policy.propose(st.points, n=n, seed=seed + i)
        for a in cands.actions():
            try:
                got.append(lookahead_gain(cell, a))
            except ValueError:
                failed += 1
        ref.append(lookahead_gain(cell, policy.task.make_action(state_actions(st)[0])))
    return {"sample_gain": float(np.mean(got)) if got else float("nan"), "a0_gain": float(np.mean(ref)),
            "samples_refused_by_task": failed}


def bench_fit(task: TaskSpec | str, n_states: int = 10, *, epochs: int = 300, model: str = "small",
              out_dir: str | Path | None = None, seed: int = 0, n_samples: int = 32, eval_every: int = 0,
              train_overrides: dict[str, Any] | None = None, model_overrides: dict[str, Any] | None = None,
              progress: bool = True, states=None, head: str = "diffusion") -> dict[str, Any]:
    """Train on ``n_states`` states and measure sample fidelity on those same states (``deformpam bench fit``).
    ``head``: "diffusion" (the paper's) or "heatmap" (``policy.heatmap``, the other stage-1 head)."""
    import tempfile

    from policy.train_sl import TrainConfig, train

    task = get_task(task) if isinstance(task, str) else task
    t0 = time.perf_counter()
    cells: list | None = [] if states is None else None
    states = states if states is not None else collect_fit_states(task, n_states, seed=seed, cells=cells)
    collect_s = time.perf_counter() - t0
    mcfg = ModelConfig.preset(model, task, **(model_overrides or {}))
    tmp = None
    if out_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="deformpam-fit-")
        out_dir = tmp.name
    curve: list[dict[str, float]] = []

    def on_epoch(epoch: int, pol: DiffusionPolicy) -> dict[str, float] | None:
        if eval_every and (epoch % eval_every == 0):
            f = sample_fidelity(pol, states, n=n_samples, seed=seed + 1000)
            curve.append({"epoch": epoch, **f.to_dict()})
            return {"within_2cm": f.within, "median_cm": f.median_cm}
        return None

    if head == "heatmap":
        return _bench_fit_heatmap(task, states, cells, mcfg, epochs, model, out_dir, tmp, seed, n_samples, on_epoch,
                                  train_overrides, progress, collect_s, curve)
    if head != "diffusion":
        raise ValueError(f"head must be 'diffusion' or 'heatmap', got {head!r}")
    cfg = TrainConfig(epochs=epochs, batch_size=len(states), model=mcfg, seed=seed, progress=progress,
                      resume=False, save_every=max(epochs, 1), val_fraction=0.0)
    if train_overrides:
        cfg = replace(cfg, **train_overrides)
    t1 = time.perf_counter()
    summary = train(states, task, out_dir, cfg, on_epoch=on_epoch if eval_every else None)
    train_s = time.perf_counter() - t1
    policy = DiffusionPolicy.load(out_dir, task=task, device="cpu")
    fid = sample_fidelity(policy, states, n=n_samples, seed=seed + 1000)
    oracle = oracle_fidelity(policy, states, n=n_samples, seed=seed + 1000)
    gains = sample_gains(policy, states, cells, seed=seed + 2000) if cells else {}
    if tmp is not None:
        tmp.cleanup()
    return {
        "task": task.name, "head": "diffusion", "states": len(states), "epochs": epochs, "steps": summary["steps"],
        "model": model,
        "within_2cm": fid.within, "median_cm": fid.median_cm, "point_median_cm": list(fid.point_median_cm),
        "roles": list(task.primitive.roles),
        "oracle_median_cm": oracle.median_cm, "oracle_within_2cm": oracle.within,
        "labels_per_state": float(np.mean([len(state_actions(s)) for s in states])),
        "ddim_steps": policy.diffusion_config.inference_steps,
        "timestep_spacing": policy.diffusion_config.timestep_spacing,
        "final_train_loss": summary["final_train_loss"], "collect_s": collect_s, "train_s": train_s,
        "curve": curve, **gains,
    }


def _bench_fit_heatmap(task, states, cells, mcfg, epochs, model, out_dir, tmp, seed, n_samples, on_epoch,
                       train_overrides, progress, collect_s, curve) -> dict[str, Any]:
    """``bench_fit`` for the heatmap head: the same states, budget (one step per epoch) and measures."""
    from policy.heatmap import HeatmapPolicy, HeatmapTrainConfig, train_heatmap

    cfg = HeatmapTrainConfig(epochs=epochs, batch_size=len(states), model=mcfg, seed=seed, progress=progress,
                             val_fraction=0.0, **(train_overrides or {}))
    t1 = time.perf_counter()
    summary = train_heatmap(states, task, out_dir, cfg, on_epoch=on_epoch)
    train_s = time.perf_counter() - t1
    policy = HeatmapPolicy.load(out_dir, task=task, device="cpu")
    fid = sample_fidelity(policy, states, n=n_samples, seed=seed + 1000)
    oracle = heatmap_oracle_fidelity(policy, states, seed=seed + 1000)
    gains = sample_gains(policy, states, cells, seed=seed + 2000) if cells else {}
    if tmp is not None:
        tmp.cleanup()
    return {
        "task": task.name, "head": "heatmap", "states": len(states), "epochs": epochs, "steps": summary["steps"],
        "model": model, "within_2cm": fid.within, "median_cm": fid.median_cm,
        "point_median_cm": list(fid.point_median_cm), "roles": list(task.primitive.roles),
        "oracle_median_cm": oracle.median_cm, "oracle_within_2cm": oracle.within,
        "labels_per_state": float(np.mean([len(state_actions(s)) for s in states])),
        "temperature": policy.temperature, "final_train_loss": summary["final_train_loss"],
        "collect_s": collect_s, "train_s": train_s, "curve": curve, **gains,
    }
