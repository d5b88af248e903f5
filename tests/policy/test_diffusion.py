"""The DDIM sampler: diffusers' update on our own timestep list, and its precision with the exact denoiser."""

import numpy as np
import pytest
import torch

from policy.config import DiffusionConfig
from policy.diffusion import Diffusion, exact_denoiser


def close_modes(seed: int = 0) -> torch.Tensor:
    """Four actions a few centimetres apart (normalised units of 0.4 m): the hard case for a sampler."""
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(1, 1, 2, 3, generator=g) * 0.3
    return base + torch.randn(1, 4, 2, 3, generator=g) * 0.08


@pytest.mark.parametrize("eta", [0.0, 0.5])
def test_trailing_spacing_reproduces_diffusers_ddim(eta):
    d = Diffusion(DiffusionConfig(timestep_spacing="trailing"))
    den = exact_denoiser(d, close_modes())
    g = torch.Generator().manual_seed(1)
    noise = torch.randn(1, 32, 2, 3, generator=g)
    ours = d.sample(den, noise, steps=10, eta=eta, generator=torch.Generator().manual_seed(2))
    sched, x = d.sampler(10), noise
    assert d.timesteps(10) == sched.timesteps.tolist()
    gen = torch.Generator().manual_seed(2)
    tt = torch.empty((1, 1), dtype=torch.long)
    for t in sched.timesteps.tolist():
        z = torch.randn(noise.shape, generator=gen) if eta > 0 else None
        x = sched.step(den(x, tt.fill_(t)), t, x, eta=eta, variance_noise=z).prev_sample
    assert torch.max(torch.abs(ours - x.clamp(-2, 2))) < 1e-5


def test_to_zero_spacing_lands_on_close_modes_where_trailing_blurs_them():
    modes = close_modes()
    errors = {}
    for spacing in ("trailing", "to-zero"):
        d = Diffusion(DiffusionConfig(timestep_spacing=spacing))
        noise = torch.randn(1, 256, 2, 3, generator=torch.Generator().manual_seed(3))
        x = d.sample(exact_denoiser(d, modes), noise, steps=10)
        err = (x[:, :, None] - modes[:, None]).norm(dim=-1).amax(-1).amin(-1)  # nearest mode, worse point
        errors[spacing] = float(err.median()) * 0.4 * 100  # cm at the rope's scale
    assert Diffusion(DiffusionConfig()).timesteps(10)[-1] == 0
    assert errors["to-zero"] <= 0.05
    assert errors["trailing"] > 10 * errors["to-zero"]


def test_timestep_lists_and_bad_spacing():
    d = Diffusion(DiffusionConfig())
    ts = d.timesteps(10)
    assert ts[0] == 99 and ts[-1] == 0 and len(ts) == 10 and all(a > b for a, b in zip(ts, ts[1:], strict=False))
    assert d.timesteps(1) == [99]
    with pytest.raises(ValueError, match="timestep_spacing"):
        DiffusionConfig(timestep_spacing="linear")


def test_exact_denoiser_recovers_the_mode_at_low_noise():
    d = Diffusion(DiffusionConfig())
    modes = close_modes(4)
    ac = d.alphas_cumprod("cpu")
    t = torch.tensor([[2]])
    x0 = modes[:, 1:2]
    eps = torch.randn(x0.shape, generator=torch.Generator().manual_seed(5))
    x_t = ac[2].sqrt() * x0 + (1 - ac[2]).sqrt() * eps
    pred = exact_denoiser(d, modes)(x_t, t)
    np.testing.assert_allclose(pred.numpy(), eps.numpy(), atol=1e-3)
