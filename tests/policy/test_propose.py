import numpy as np
import pytest
import torch

from deformpam_toys import toy_states
from hardware.cloud import PointCloud
from hardware.errors import InvalidCloudError
from hardware.primitives import PrimitiveKind
from hardware.tasks import get_task
from policy.config import DiffusionConfig, ModelConfig
from policy.model import Candidates, DiffusionPolicy


@pytest.fixture(scope="module")
def policy():
    pol = DiffusionPolicy("rope", ModelConfig.tiny(), device="cpu", seed=1)
    with torch.no_grad():  # make the untrained denoiser predict something (it starts at zero)
        for p in pol.net.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    pol.refresh_id()
    return pol


@pytest.fixture(scope="module")
def cloud():
    return PointCloud(toy_states("rope", 1, seed=2)[0].points)


def test_propose_returns_world_frame_candidates(policy, cloud):
    c = policy.propose(cloud, 8, seed=0)
    assert isinstance(c, Candidates)
    assert c.points.shape == (8, 2, 3) and c.points.dtype == np.float32
    assert c.primitive is PrimitiveKind.PICK_PLACE and c.task == "rope"
    assert c.model_id == policy.model_id and len(c.model_id) == 16
    assert c.seed == 0 and c.steps == policy.diffusion_config.inference_steps
    task = get_task("rope")
    assert task.workspace.contains(c.points.reshape(-1, 3), tol=1e-6).all()
    acts = c.actions()
    assert len(acts) == 8 and all(a.primitive is task.primitive for a in acts)
    with pytest.raises(ValueError):
        c.points[0, 0, 0] = 1.0  # read-only


def test_propose_is_seeded(policy, cloud):
    a = policy.propose(cloud, 8, seed=11)
    b = policy.propose(cloud, 8, seed=11)
    c = policy.propose(cloud, 8, seed=12)
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points, c.points)
    d = policy.propose(cloud, 8)  # no seed: one is drawn and recorded, so it can be repeated
    np.testing.assert_array_equal(policy.propose(cloud, 8, seed=d.seed).points, d.points)


def test_candidates_are_clipped_to_the_workspace(cloud):
    # A policy whose samples land far outside: the clip range lets x0 reach 2 units (0.8 m) off the centre.
    pol = DiffusionPolicy("rope", ModelConfig.tiny(), DiffusionConfig(clip_sample_range=5.0), device="cpu")
    with torch.no_grad():
        pol.net.denoiser.out.bias.fill_(-3.0)
    c = pol.propose(cloud, 16, seed=0, steps=5)
    ws = get_task("rope").workspace
    assert ws.contains(c.points.reshape(-1, 3), tol=1e-6).all()
    assert np.isclose(c.points.reshape(-1, 3), ws.hi, atol=1e-6).any() or np.isclose(
        c.points.reshape(-1, 3), ws.lo, atol=1e-6).any()


def test_steps_and_eta_are_configurable(policy, cloud):
    a = policy.propose(cloud, 4, seed=3, steps=5)
    b = policy.propose(cloud, 4, seed=3, steps=20)
    c = policy.propose(cloud, 4, seed=3, steps=5, eta=1.0)
    assert a.steps == 5 and b.steps == 20 and c.eta == 1.0
    assert not np.array_equal(a.points, b.points)
    assert not np.array_equal(a.points, c.points)
    with pytest.raises(ValueError, match="DDIM steps"):
        policy.propose(cloud, 4, seed=3, steps=0)


def test_bad_inputs_are_refused(policy):
    with pytest.raises(InvalidCloudError):
        policy.propose(PointCloud(np.zeros((0, 3), np.float32)), 4, seed=0)
    with pytest.raises(ValueError, match="n must be"):
        policy.propose(np.zeros((10, 3), np.float32), 0, seed=0)


def test_task_defaults_follow_the_task():
    fling = DiffusionPolicy("tshirt", ModelConfig.tiny(), device="cpu")
    c = fling.propose(np.random.default_rng(0).normal(0, 0.1, (800, 3)).astype(np.float32), 3, seed=0)
    assert c.primitive is PrimitiveKind.FLING and c.task == "tshirt"
    assert ModelConfig.for_task(get_task("granular")).condition_on_centre  # the T is fixed on the table
    assert not ModelConfig.for_task(get_task("rope")).condition_on_centre
    pile = DiffusionPolicy("granular", ModelConfig.for_task(get_task("granular"), **_TINY), device="cpu")
    assert pile.propose(np.random.default_rng(0).normal(0, 0.05, (800, 3)).astype(np.float32), 2, seed=0).task == "granular"


_TINY = dict(n_points=256, grid=(8, 8, 2), unet_channels=(8, 16), point_dim=16, n_tokens=32, d_model=32, n_heads=2,
             enc_layers=1, dec_layers=2, fourier_bands=4)
