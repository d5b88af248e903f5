"""Rewards of candidate actions: the ``Scorer`` protocol, the implicit DPO reward, and null/random scorers.

Implicit reward of the method (DESIGN §3), estimated with M noise draws:

    r(a, P) = −βT · mean_m [‖ε_m − ε_DPO(a_t_m, P, t_m)‖² − ‖ε_m − ε_SL(a_t_m, P, t_m)‖²],  t_m in the lowest 10 %

All N candidates × M draws go through each network in one batched pass after one encoder call per
network (both see the same normalised cloud). Two variance reductions, both unbiased: every
candidate shares the same M (ε, t) draws (common random numbers: RAS compares candidates, and
shared draws cancel most of the noise in their differences), and the M timesteps are stratified
over the low-noise band. Scores are a deterministic function of weights, cloud, candidates and seed.

On a CPU with two or more cores the DPO model's half of the work (its encoder pass, its batched
forward) runs on one worker thread beside the SL model's half: each half is a chain of small
operations that one core runs at its per-operation overhead, so two chains on two cores take the
time of one (measured ×1.3 on propose + score, docs/decisions/0085-reward-models-side-by-side.md).
The rewards are bit for bit the serial ones; with a core taken by other work the two halves share
the free one and cost what the serial path does, without the collapse of torch's own threads.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from hardware.cloud import PointCloud
from hardware.errors import ConfigError
from hardware.host import usable_cores
from policy.checkpoint import CheckpointError, describe, load_policy
from policy.diffusion import LOW_NOISE_FRACTION
from policy.dpo import DEFAULT_BETA, dpo_beta, dpo_reference_id
from policy.model import Candidates, DiffusionPolicy, EncodedState
from policy.network import Context
from policy.prefdata import generator

#: Noise draws per candidate by default (chosen by a measured variance/latency trade-off, docs/decisions/0052-sixteen-reward-draws.md).
DEFAULT_DRAWS = 16


@runtime_checkable
class Scorer(Protocol):
    """Scores the N candidates of one state; higher is better. ``identity`` names the scorer and its
    weights, so a session can record which scorer produced the rewards it stores."""

    @property
    def identity(self) -> str: ...

    def score(self, cloud, candidates, *, seed: int | None = None, encoded: dict | None = None) -> np.ndarray:
        """float32 (n,) rewards for candidates (``Candidates`` or (n, 2, 3) world-frame points).

        seed: None = the proposal's own (``Candidates.seed``), else 0. encoded: optional encodings of
        this cloud with this seed, by model_id (``DiffusionPolicy.encode(cloud, seed)``), which a
        scorer may reuse instead of encoding again; it must not change the rewards."""
        ...


@runtime_checkable
class Prefetching(Protocol):
    """A scorer that can start encoding a state before the candidates exist (while they are proposed)."""

    def prefetch(self, cloud, seed: int, *, have: str | None = None) -> Future[dict]:
        """Encodings of ``cloud`` with ``seed`` by model_id, for ``score(encoded=...)``, computed in the
        background; ``have``: the model_id the caller encodes itself (skipped)."""
        ...


def candidate_points(candidates) -> np.ndarray:
    """(n, 2, 3) float32 world-frame points from ``Candidates`` or an array, validated."""
    pts = np.asarray(getattr(candidates, "points", candidates), dtype=np.float32)
    if pts.ndim != 3 or pts.shape[1:] != (2, 3) or len(pts) == 0:
        raise ValueError(f"candidates must have shape (n, 2, 3) with n >= 1, got {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError("candidates contain NaN/inf")
    return pts


def default_seed(candidates, seed: int | None) -> int:
    """An explicit seed wins; else the proposal's own seed (``Candidates.seed``); else 0."""
    if seed is not None:
        return int(seed)
    return int(getattr(candidates, "seed", 0)) if isinstance(candidates, Candidates) else 0


def cloud_points(cloud) -> np.ndarray:
    if isinstance(cloud, PointCloud):
        return cloud.require_points("scorer input cloud").points
    return np.asarray(cloud, dtype=np.float32)


def ranking_auc(rewards: np.ndarray, preferred: np.ndarray) -> float:
    """Share of (preferred, other) candidate pairs the rewards order correctly (ties count ½); NaN
    when either side is empty."""
    r = np.asarray(rewards, dtype=np.float64)
    p = np.asarray(preferred, dtype=bool)
    a, b = r[p], r[~p]
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    d = a[:, None] - b[None, :]
    return float(((d > 0).sum() + 0.5 * (d == 0).sum()) / d.size)


class SideWorker:
    """One worker thread for the DPO model's half of an implicit reward, beside the SL model's half here.

    ``parallel``: run on the worker, else here and now; either way the result
    is the same, only when each half runs differs (docs/decisions/0085-reward-models-side-by-side.md)."""

    def __init__(self, device: torch.device, parallel: bool | None = None):
        """``parallel`` None: side by side on a CPU with at least two usable cores."""
        self.parallel = bool(device.type == "cpu" and usable_cores() > 1) if parallel is None else bool(parallel)
        self._pool: ThreadPoolExecutor | None = None

    def _worker(self) -> ThreadPoolExecutor:
        """The one worker thread (started on first use)."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="implicit-reward")
        return self._pool

    def _run(self, fn, *args) -> Future:
        """``fn(*args)`` on the worker when parallel, else here and now (a finished future either way)."""
        if self.parallel:
            return self._worker().submit(fn, *args)
        fut: Future = Future()
        try:
            fut.set_result(fn(*args))
        except BaseException as exc:  # re-raised by result(), as a worker's would be
            fut.set_exception(exc)
        return fut

    def close(self) -> None:
        """Stop the worker thread (idempotent; a later score starts a new one)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


class ImplicitScorer(SideWorker):
    """The implicit reward of a DPO model against its SL reference (the method's scorer).

    draws: M noise draws per candidate (``DEFAULT_DRAWS``). beta: None = the β the DPO checkpoint
    was trained with (else ``DEFAULT_BETA``); it scales rewards, never their order. common_noise:
    share each draw's (ε, t) across the candidates (default; off = independent draws per candidate).
    parallel: run the DPO model's encoder and forward on a worker thread beside the SL model's (None:
    on a CPU with at least two usable cores); it changes no reward, only when each half runs.

    The cloud is subsampled exactly as ``propose(cloud, seed=s)`` does, so a caller that proposed
    with seed s can hand over that encoding (``encoded={model_id: EncodedState}``) and save an
    encoder pass without changing a single reward; when the DPO model's encoder is bitwise the SL
    model's (finetuned with ``train_encoder=False``), one encoder pass serves both.
    """

    def __init__(self, dpo: DiffusionPolicy, sl: DiffusionPolicy, *, draws: int = DEFAULT_DRAWS,
                 beta: float | None = None, t_fraction: float = LOW_NOISE_FRACTION, common_noise: bool = True,
                 check_reference: bool = True, parallel: bool | None = None):
        if draws < 1:
            raise ConfigError(f"draws must be at least 1, got {draws}")
        if not 0 < t_fraction <= 1:
            raise ConfigError(f"t_fraction must be in (0, 1], got {t_fraction}")
        a, b = describe(dpo), describe(sl)
        for key in a:
            if a[key] != b[key]:
                raise CheckpointError(f"the DPO and SL models differ in '{key}' ({a[key]!r} vs {b[key]!r}): the "
                                      "implicit reward needs a DPO model finetuned from this SL model")
        ref = dpo_reference_id(dpo)
        if check_reference and ref is not None and ref != sl.model_id:
            raise CheckpointError(f"the DPO model was finetuned from SL model {ref}, not {sl.model_id}: "
                                  "give its own reference (or check_reference=False)")
        self.dpo, self.sl = dpo, sl
        self.draws = int(draws)
        self.beta = float(beta if beta is not None else (dpo_beta(dpo) or DEFAULT_BETA))
        self.t_fraction = float(t_fraction)
        self.common_noise = bool(common_noise)
        self.device = sl.device
        da, sa = dpo.net.encoder.state_dict(), sl.net.encoder.state_dict()
        self.shared_encoder = all(torch.equal(da[k], sa[k]) for k in sa)
        super().__init__(self.device, parallel)

    def prefetch(self, cloud, seed: int, *, have: str | None = None) -> Future[dict]:
        """Start encoding ``cloud`` for the model the caller does not encode itself (``have``), so that
        the encoder pass overlaps the proposal. Nothing to do when both models share one encoder."""
        todo = [p for p in (self.dpo, self.sl) if p.model_id != have]
        if self.shared_encoder and have in (self.dpo.model_id, self.sl.model_id):
            todo = []

        def encode_all() -> dict:
            return {p.model_id: p.encode(cloud, int(seed)) for p in todo}

        return self._run(encode_all) if todo else self._run(dict)

    @classmethod
    def from_checkpoints(cls, dpo_dir, sl_dir, *, device="auto", **kw) -> ImplicitScorer:
        return cls(load_policy(dpo_dir, device=device), load_policy(sl_dir, device=device), **kw)

    @property
    def identity(self) -> str:
        return f"implicit(dpo={self.dpo.model_id},sl={self.sl.model_id},M={self.draws},beta={self.beta:g})"

    @property
    def beta_t(self) -> float:
        return self.beta * self.sl.diffusion_config.train_steps

    def _states(self, cloud, seed: int, encoded: dict | None) -> tuple[EncodedState, Callable[[], Context],
                                                                          Callable[[], Context]]:
        """The normalised cloud and, per model, how to get its context (SL, DPO): reusing what the caller
        already encoded, else encoding when called, so each model's half can run on its own thread."""
        enc = encoded or {}
        st_sl, st_dpo = enc.get(self.sl.model_id), enc.get(self.dpo.model_id)
        if st_sl is None and st_dpo is None:
            st_sl = self.sl.encode(cloud, seed)
        base = st_sl or st_dpo

        def ctx_for(pol: DiffusionPolicy, own: EncodedState | None, other: EncodedState | None) -> Callable[[], Context]:
            if own is not None:
                return lambda: own.ctx
            if self.shared_encoder and other is not None:  # same encoder weights: only the kv cache differs
                return lambda: pol.net.denoiser.prepare(other.ctx.without_kv())

            def encode() -> Context:
                pol.net.eval()
                with torch.no_grad():
                    return pol.net.encode(base.xyz)

            return encode

        return base, ctx_for(self.sl, st_sl, st_dpo), ctx_for(self.dpo, st_dpo, st_sl)

    def _draws(self, base: EncodedState, candidates, seed: int, draws: int):
        """x_t (1, M·n, 2, 3), t (1, M·n), ε (1, M·n, 2, 3): one set for both models."""
        cands = candidate_points(candidates)
        n = len(cands)
        x0 = torch.from_numpy(base.frame.to_norm(cands).astype(np.float32))
        gen = generator(seed, 12)
        k = max(1, round(self.t_fraction * self.sl.diffusion_config.train_steps))
        # Stratified over the low-noise band: draw m falls in the m-th of M equal slices of [0, k).
        u = (torch.arange(draws, dtype=torch.float64) + torch.rand(draws, generator=gen, dtype=torch.float64)) / draws
        t = (u * k).floor().long().clamp(max=k - 1)
        if self.common_noise:
            eps = torch.randn((draws, 1, 2, 3), generator=gen).expand(draws, n, 2, 3)
        else:
            eps = torch.randn((draws, n, 2, 3), generator=gen)
        tt = t[:, None].expand(draws, n).reshape(1, -1)
        eps = eps.reshape(1, -1, 2, 3)
        x_t = self.sl.diffusion.add_noise(x0[None].expand(draws, n, 2, 3).reshape(1, -1, 2, 3), eps, tt)
        dev = self.device
        return x_t.to(dev), tt.to(dev), eps.to(dev), n

    @torch.no_grad()
    def denoising_errors(self, cloud, candidates, *, seed: int | None = None, draws: int | None = None,
                         encoded: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Per-draw ε-MSE of the DPO and of the SL model, float64 (M, n) each, on the same (ε, t) draws.
        The SL error alone is the reference model's likelihood proxy (lower = more probable)."""
        m = self.draws if draws is None else int(draws)
        s = default_seed(candidates, seed)
        base, ctx_sl, ctx_dpo = self._states(cloud, s, encoded)
        x_t, t, eps, n = self._draws(base, candidates, s, m)

        @torch.no_grad()  # grad mode is per thread: the worker's forward must not record a graph either
        def errors(pol: DiffusionPolicy, context: Callable[[], Context]) -> np.ndarray:
            ctx = context()
            pol.net.eval()
            pred = pol.net.denoiser(ctx, x_t, t, base.centre)
            err = (pred - eps).square().mean(dim=(-1, -2)) * pol.net.denoiser.error_weight(t)
            return err[0].double().reshape(m, n).cpu().numpy()

        dpo_half = self._run(errors, self.dpo, ctx_dpo)
        sl_half = errors(self.sl, ctx_sl)  # here, while the worker runs the DPO half
        return dpo_half.result(), sl_half

    def score_draws(self, cloud, candidates, *, seed: int | None = None, draws: int | None = None,
                    encoded: dict | None = None) -> np.ndarray:
        """Per-draw rewards, float64 (M, n); ``score`` is their mean."""
        err_dpo, err_sl = self.denoising_errors(cloud, candidates, seed=seed, draws=draws, encoded=encoded)
        return -self.beta_t * (err_dpo - err_sl)

    def score(self, cloud, candidates, *, seed: int | None = None, encoded: dict | None = None) -> np.ndarray:
        return self.score_draws(cloud, candidates, seed=seed, encoded=encoded).mean(axis=0).astype(np.float32)

    @torch.no_grad()
    def score_unbatched(self, cloud, candidates, *, seed: int | None = None) -> np.ndarray:
        """The same rewards as ``score`` computed the naive way: one forward per candidate, per draw and
        per model, each re-encoding the cloud (the benchmark's baseline, and a check of the batching)."""
        s = default_seed(candidates, seed)
        base = self.sl.encode(cloud, s)
        x_t, t, eps, n = self._draws(base, candidates, s, self.draws)
        out = np.zeros((self.draws, n))
        for m in range(self.draws):
            for i in range(n):
                j = m * n + i
                mse = []
                for pol in (self.dpo, self.sl):
                    pol.net.eval()
                    tj = t[:, j:j + 1]
                    pred = pol.net.denoiser(pol.net.encode(base.xyz), x_t[:, j:j + 1], tj, base.centre)
                    w = float(pol.net.denoiser.error_weight(tj).reshape(-1)[0])
                    mse.append(float((pred - eps[:, j:j + 1]).square().mean()) * w)
                out[m, i] = -self.beta_t * (mse[0] - mse[1])
        return out.mean(axis=0).astype(np.float32)


class NullScorer:
    """No reward: every candidate scores 0 (the plain policy; selection then follows proposal order)."""

    identity = "none"

    def score(self, cloud, candidates, *, seed: int | None = None, encoded: dict | None = None) -> np.ndarray:
        return np.zeros(len(candidate_points(candidates)), dtype=np.float32)


class RandomScorer:
    """Seeded uniform rewards in [0, 1): argmax over them is the random-choice baseline."""

    def __init__(self, seed: int = 0):
        self.seed = int(seed)

    @property
    def identity(self) -> str:
        return f"random(seed={self.seed})"

    def score(self, cloud, candidates, *, seed: int | None = None, encoded: dict | None = None) -> np.ndarray:
        n = len(candidate_points(candidates))
        return np.random.default_rng([self.seed, default_seed(candidates, seed)]).random(n).astype(np.float32)
