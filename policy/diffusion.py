"""The diffusion process over action points, on diffusers' maintained schedulers.

Training noises with ``DDPMScheduler.add_noise``; sampling runs ``DDIMScheduler.step``
with a fresh scheduler per call (construction is ~0.2 ms and keeps concurrent calls
independent). All random draws come from a CPU ``torch.Generator`` and are then moved
to the model's device, so a seed gives the same noise on CPU and CUDA.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from diffusers import DDIMScheduler, DDPMScheduler

from policy.config import DiffusionConfig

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

    def sampler(self, steps: int) -> DDIMScheduler:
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

        With eta > 0 the per-step noise is drawn from ``generator`` (CPU) in one block, so it
        does not depend on the values of the samples.
        """
        steps = self.cfg.inference_steps if steps is None else int(steps)
        eta = self.cfg.eta if eta is None else float(eta)
        if not 1 <= steps <= self.cfg.train_steps:
            raise ValueError(f"DDIM steps must be in 1..{self.cfg.train_steps}, got {steps}")
        if eta < 0:
            raise ValueError(f"eta must be >= 0, got {eta}")
        sched = self.sampler(steps)
        x = noise
        tt = torch.empty((noise.shape[0], 1), dtype=torch.long, device=noise.device)
        for t in sched.timesteps.tolist():
            eps = denoise(x, tt.fill_(t))
            var_noise = None
            if eta > 0:
                var_noise = torch.randn(noise.shape, generator=generator, dtype=noise.dtype).to(noise.device)
            x = sched.step(eps, t, x, eta=eta, variance_noise=var_noise).prev_sample
        return x.clamp(-self.cfg.clip_sample_range, self.cfg.clip_sample_range)
