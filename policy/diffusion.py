"""The diffusion process over action points, on diffusers' maintained schedulers.

Training noises with ``DDPMScheduler.add_noise``; sampling runs ``DDIMScheduler.step``
with a fresh scheduler per call (construction is ~0.2 ms and keeps concurrent calls
independent). All random draws come from a CPU ``torch.Generator`` and are then moved
to the model's device, so a seed gives the same noise on CPU and CUDA.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from diffusers import DDIMScheduler, DDPMScheduler

from hardware.errors import ConfigError
from policy.config import DiffusionConfig

#: The implicit reward reads the lowest-noise share of the T training steps (the paper: 10 %), and on the
#: CPU Diffusion-DPO trains on the same band (docs/decisions/0083-cpu-dpo-defaults.md).
LOW_NOISE_FRACTION = 0.1

DenoiseFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class Diffusion:
    """Forward noising for training and DDIM reverse sampling for inference."""

    def __init__(self, cfg: DiffusionConfig):
        self.cfg = cfg
        self.train_scheduler = DDPMScheduler(
            num_train_timesteps=cfg.train_steps, beta_schedule=cfg.beta_schedule, prediction_type="epsilon",
            clip_sample=True, clip_sample_range=cfg.clip_sample_range,
        )
        self._alphas_cumprod = self.train_scheduler.alphas_cumprod.clone()

    def alphas_cumprod(self, device: torch.device | str) -> torch.Tensor:
        return self._alphas_cumprod.to(device)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x_t for clean actions x0 (B, A, 2, 3), noise like x0 and integer timesteps t (B, A)."""
        shape = x0.shape
        flat = self.train_scheduler.add_noise(x0.reshape(-1, *shape[2:]), noise.reshape(-1, *shape[2:]), t.reshape(-1))
        return flat.reshape(shape)

    def timesteps(self, steps: int) -> list[int]:
        """The model calls of a ``steps``-step DDIM run, from t = T - 1 downwards.

        "trailing" (diffusers' spacing, the first checkpoints') ends at t = T/steps - 1: with 10 of 100
        steps the last call is at t = 9, where even an exact denoiser blurs nearby modes together
        (measured 1.7 cm median error). "to-zero" spaces the calls evenly from T - 1 to 0, so the last
        one sees an almost clean sample and lands on a mode.
        """
        tt = self.cfg.train_steps
        spacing = self.cfg.timestep_spacing
        if spacing == "trailing":
            ts = np.round(np.arange(tt, 0, -tt / steps)).astype(np.int64) - 1
        elif spacing == "leading":
            ts = (np.arange(0, steps) * (tt // steps)).round()[::-1].astype(np.int64)
        elif spacing == "to-zero":
            ts = np.round(np.linspace(tt - 1, 0, steps)).astype(np.int64) if steps > 1 else np.array([tt - 1])
        else:
            raise ConfigError(f"unknown timestep_spacing {spacing!r}; known: trailing, leading, to-zero")
        return [int(t) for t in ts]

    def sampler(self, steps: int) -> DDIMScheduler:
        """diffusers' DDIM scheduler with this configuration (a reference for tests; ``sample`` does the steps)."""
        sched = DDIMScheduler(
            num_train_timesteps=self.cfg.train_steps, beta_schedule=self.cfg.beta_schedule,
            prediction_type="epsilon", clip_sample=True, clip_sample_range=self.cfg.clip_sample_range,
            set_alpha_to_one=True, steps_offset=0, timestep_spacing=self.cfg.timestep_spacing,
        )
        sched.set_timesteps(steps)
        return sched

    @torch.no_grad()
    def sample(self, denoise: DenoiseFn, noise: torch.Tensor, *, steps: int | None = None, eta: float | None = None,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """Run DDIM from ``noise`` (B, A, 2, 3). ``denoise(x_t, t)`` gets t as a (B, 1) long tensor
        (one timestep shared by every action of a state, so conditioning is computed once per state).

        The DDIM update (Song et al.) with x0 clipped to the sample range and ε re-derived from the
        clipped x0, as diffusers' ``DDIMScheduler.step`` does, on this object's own timestep list (which
        may end at t = 0). With eta > 0 the per-step noise is drawn from ``generator`` (CPU) in one
        block, so it does not depend on the values of the samples.
        """
        steps = self.cfg.inference_steps if steps is None else int(steps)
        eta = self.cfg.eta if eta is None else float(eta)
        if not 1 <= steps <= self.cfg.train_steps:
            raise ConfigError(f"DDIM steps must be in 1..{self.cfg.train_steps}, got {steps}")
        if eta < 0:
            raise ConfigError(f"eta must be >= 0, got {eta}")
        ac = self._alphas_cumprod.double()
        clip = self.cfg.clip_sample_range
        ts = self.timesteps(steps)
        x = noise
        tt = torch.empty((noise.shape[0], 1), dtype=torch.long, device=noise.device)
        for i, t in enumerate(ts):
            eps = denoise(x, tt.fill_(t))
            a_t = float(ac[t])
            a_prev = float(ac[ts[i + 1]]) if i + 1 < len(ts) else 1.0
            x0 = ((x - (1.0 - a_t) ** 0.5 * eps) / a_t ** 0.5).clamp(-clip, clip)
            eps = (x - a_t ** 0.5 * x0) / (1.0 - a_t) ** 0.5
            sigma = eta * (((1.0 - a_prev) / (1.0 - a_t)) * (1.0 - a_t / a_prev)) ** 0.5
            x = a_prev ** 0.5 * x0 + max(1.0 - a_prev - sigma ** 2, 0.0) ** 0.5 * eps
            if eta > 0:
                z = torch.randn(noise.shape, generator=generator, dtype=noise.dtype).to(noise.device)
                x = x + sigma * z
        return x.clamp(-clip, clip)


def exact_denoiser(diffusion: Diffusion, modes: torch.Tensor) -> DenoiseFn:
    """The optimal ε-predictor when the data are exactly ``modes`` (B, M, 2, 3), equally likely, per state.

    E[x0 | x_t] is a softmax-weighted mean of the modes, so this is the best any trained network
    could do: sampling with it measures the sampler's own precision (``bench fit``'s oracle).
    """
    ac = diffusion.alphas_cumprod(modes.device).double()

    def denoise(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        a = ac[t[:, 0]].to(x.dtype)[:, None, None, None]  # (B, 1, 1, 1)
        sa, s1 = a.sqrt(), (1.0 - a).sqrt()
        diff = x[:, :, None] - sa[:, :, None] * modes[:, None]  # (B, A, M, 2, 3)
        logw = -diff.square().sum(dim=(-1, -2)) / (2.0 * (1.0 - a[:, :, :, 0]))  # (B, A, M)
        w = torch.softmax(logw, dim=-1)
        x0 = torch.einsum("bam,bmij->baij", w, modes)
        return (x - sa * x0) / s1

    return denoise
