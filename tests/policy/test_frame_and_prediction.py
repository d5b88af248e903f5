"""Canonical-yaw frames, x0-prediction and the first checkpoints' meaning under the new defaults."""

import numpy as np
import torch

from hardware.tasks import get_task
from policy.config import ModelConfig, from_dict, to_dict
from policy.model import DiffusionPolicy
from policy.normalize import Normalizer, canonical_yaw


def strip(angle: float, n: int = 4000, seed: int = 0) -> np.ndarray:
    """An L-shaped strip (no symmetry), turned by ``angle`` about z."""
    rng = np.random.default_rng(seed)
    a = rng.uniform([-0.25, -0.02, 0], [0.25, 0.02, 0.02], size=(n // 2, 3))
    b = rng.uniform([0.15, 0.0, 0], [0.25, 0.15, 0.02], size=(n // 2, 3))
    pts = np.concatenate([a, b])
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return (pts @ rot.T + np.array([0.05, -0.03, 0])).astype(np.float32)


def test_canonical_frame_undoes_a_turn_of_the_object():
    norm = Normalizer.for_task(get_task("rope"), canonical_yaw=True)
    base = norm.frame(strip(0.0)).to_norm(strip(0.0))
    for angle in (0.7, -2.0, 3.0):
        turned = strip(angle)
        frame = norm.frame(turned)
        assert abs(np.angle(np.exp(1j * (frame.yaw - canonical_yaw(strip(0.0)[:, :2]) - angle)))) < 1e-6
        # The same object in any orientation looks the same to the network (up to the bbox centre's shift).
        got = frame.to_norm(turned)
        assert np.abs((got - got.mean(0)) - (base - base.mean(0))).max() < 1e-5
        acts = turned[:6].reshape(3, 2, 3)
        np.testing.assert_allclose(frame.to_world(frame.to_norm(acts)), acts, atol=1e-6)


def test_x0_model_returns_the_noise_its_x0_implies():
    pol = DiffusionPolicy("rope", ModelConfig.preset("tiny", get_task("rope")), device="cpu", seed=1)
    assert pol.model_config.prediction == "sample" and pol.model_config.canonical_yaw
    with torch.no_grad():
        for p in pol.net.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    gen = torch.Generator().manual_seed(0)  # its own draws: the global RNG's state depends on test order
    xyz = torch.randn(2, pol.model_config.n_points, 3, generator=gen) * 0.3
    x = torch.randn(2, 5, 2, 3, generator=gen)
    t = torch.randint(0, 100, (2, 5), generator=gen)
    with torch.no_grad():
        eps, x0 = pol.net.predict(xyz, x, t)
        a = pol.diffusion.alphas_cumprod("cpu")[t][..., None, None]
        # In the direction the model computes it: from x0 back to ε (dividing by √ᾱ near t = T would
        # amplify float32 rounding a hundredfold).
        assert torch.allclose((x - a.sqrt() * x0) / (1 - a).sqrt(), eps, atol=1e-4)
        assert torch.allclose(pol.net(xyz, x, t), eps)


def test_first_checkpoints_keep_their_meaning(tmp_path):
    legacy = {k: v for k, v in to_dict(ModelConfig.tiny()).items()
              if k not in ("local_k", "prediction", "canonical_yaw")}
    cfg = from_dict(ModelConfig, legacy)
    assert (cfg.local_k, cfg.prediction, cfg.canonical_yaw) == (0, "epsilon", False)
    from pathlib import Path


    # the T-shirt SL checkpoint shipped until session 6: written before local geometry, x0 and canonical yaw
    legacy = Path(__file__).parent / "fixtures" / "legacy-tshirt-sl"
    pol = DiffusionPolicy.load(legacy, device="cpu")
    assert pol.model_config.local_k == 0 and pol.model_config.prediction == "epsilon"
    assert pol.diffusion_config.timestep_spacing == "trailing" and not pol.normalizer.canonical_yaw


def test_self_conditioning_model_samples_without_leaks():
    from deformpam_toys import toy_states

    cfg = ModelConfig.preset("tiny", get_task("rope"), self_condition=True)
    pol = DiffusionPolicy("rope", cfg, device="cpu", seed=2)
    with torch.no_grad():
        for p in pol.net.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    cloud = toy_states("rope", 1, seed=0)[0].points
    state = pol.encode(cloud, seed=0)
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(6, 2, 3, generator=g)
    base = pol.sample(state, noise)
    changed = noise.clone()
    changed[2] = torch.randn(2, 3, generator=g) * 3
    out = pol.sample(state, changed)
    others = [i for i in range(6) if i != 2]
    assert torch.max(torch.abs(out[others] - base[others])) <= 1e-5  # the estimates fed back stay per action
    # The estimate fed back matters: conditioning on another x0 changes the prediction.
    x, t = torch.randn(1, 3, 2, 3), torch.full((1, 1), 40)
    a = pol.net.denoiser(state.ctx, x, t, None, torch.zeros(1, 3, 2, 3))
    b = pol.net.denoiser(state.ctx, x, t, None, torch.ones(1, 3, 2, 3) * 0.3)
    assert torch.max(torch.abs(a - b)) > 1e-4


def test_self_conditioning_training_runs_and_is_deterministic(tmp_path):
    from deformpam_toys import toy_states
    from policy.train_sl import TrainConfig, train

    cfg = TrainConfig(epochs=3, batch_size=2, model=ModelConfig.preset("tiny", get_task("rope"), self_condition=True),
                      progress=False, val_fraction=0.0, device="cpu")
    states = toy_states("rope", 4, n_points=300, seed=0)
    s1 = train(states, "rope", tmp_path / "a", cfg)
    s2 = train(states, "rope", tmp_path / "b", cfg)
    assert s1["net_digest"] == s2["net_digest"] and np.isfinite(s1["final_train_loss"])
