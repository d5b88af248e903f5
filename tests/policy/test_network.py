import numpy as np
import pytest
import torch

from deformpam_toys import toy_states
from policy.config import ModelConfig
from policy.model import DiffusionPolicy, build_net
from policy.network import farthest_point_indices


@pytest.fixture(scope="module")
def policy():
    # Non-zero output layers so that a leak would show (AdaLN-zero starts as an identity map).
    pol = DiffusionPolicy("rope", ModelConfig.tiny(condition_on_centre=True), device="cpu", seed=3)
    with torch.no_grad():
        for p in pol.net.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return pol


@pytest.fixture(scope="module")
def cloud():
    return toy_states("rope", 1, seed=0)[0].points


def test_candidate_noise_does_not_leak_into_other_candidates(policy, cloud):
    state = policy.encode(cloud, seed=0)
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(8, 2, 3, generator=g)
    base = policy.sample(state, noise, steps=10, eta=0.0)
    changed = noise.clone()
    changed[3] = torch.randn(2, 3, generator=g) * 3
    out = policy.sample(state, changed, steps=10, eta=0.0)
    others = [i for i in range(8) if i != 3]
    assert torch.max(torch.abs(out[others] - base[others])) <= 1e-6
    assert torch.max(torch.abs(out[3] - base[3])) > 1e-3  # the changed candidate itself did change


def test_stochastic_sampling_does_not_leak_either(policy, cloud):
    state = policy.encode(cloud, seed=0)
    noise = torch.randn(6, 2, 3, generator=torch.Generator().manual_seed(1))
    base = policy.sample(state, noise, steps=5, eta=1.0, generator=torch.Generator().manual_seed(9))
    changed = noise.clone()
    changed[0] += 2.0
    out = policy.sample(state, changed, steps=5, eta=1.0, generator=torch.Generator().manual_seed(9))
    assert torch.max(torch.abs(out[1:] - base[1:])) <= 1e-6


def test_training_actions_are_independent_in_one_pass(policy):
    """K + 1 labels of a state with their own timesteps: changing one label's input or t changes only it."""
    net = policy.net.eval()
    g = torch.Generator().manual_seed(2)
    xyz = torch.randn(3, policy.model_config.n_points, 3, generator=g) * 0.3
    x = torch.randn(3, 10, 2, 3, generator=g)
    t = torch.randint(0, 100, (3, 10), generator=g)
    centre = torch.randn(3, 2, generator=g)
    with torch.no_grad():
        base = net(xyz, x, t, centre)
        x2, t2 = x.clone(), t.clone()
        x2[1, 4] += 1.0
        t2[1, 4] = (t2[1, 4] + 37) % 100
        out = net(xyz, x2, t2, centre)
        single = net(xyz[1:2], x[1:2, 7:8], t[1:2, 7:8], centre[1:2])
    mask = torch.ones(3, 10, dtype=torch.bool)
    mask[1, 4] = False
    assert torch.max(torch.abs(out[mask] - base[mask])) <= 1e-6
    assert torch.max(torch.abs(out[1, 4] - base[1, 4])) > 1e-4
    # An action alone gives what it gives among the others (nothing is shared between actions but the cloud).
    assert torch.max(torch.abs(single[0, 0] - base[1, 7])) <= 1e-5


def test_the_cloud_conditions_the_output(policy):
    net = policy.net.eval()
    g = torch.Generator().manual_seed(4)
    x = torch.randn(1, 2, 2, 3, generator=g)
    t = torch.full((1, 2), 50)
    c = torch.zeros(1, 2)
    with torch.no_grad():
        a = net(torch.randn(1, policy.model_config.n_points, 3, generator=g) * 0.3, x, t, c)
        b = net(torch.randn(1, policy.model_config.n_points, 3, generator=g) * 0.3, x, t, c)
    assert torch.max(torch.abs(a - b)) > 1e-4


def test_output_shape_and_initial_zero_prediction():
    xyz, x, t = torch.randn(2, 256, 3), torch.randn(2, 5, 2, 3), torch.randint(0, 100, (2, 5))
    out = build_net(ModelConfig.tiny(prediction="epsilon"))(xyz, x, t)
    assert out.shape == (2, 5, 2, 3)
    assert torch.count_nonzero(out) == 0  # AdaLN-zero: an untrained ε-model predicts no noise
    eps, x0 = build_net(ModelConfig.tiny())(xyz, x, t), build_net(ModelConfig.tiny()).predict(xyz, x, t)[1]
    assert torch.count_nonzero(x0) == 0 and torch.count_nonzero(eps) > 0  # an x0-model predicts x0 = 0 ...
    assert torch.allclose(build_net(ModelConfig.tiny()).denoiser.error_weight(t) > 0, torch.ones_like(t, dtype=bool))


def test_farthest_point_sampling_spreads_tokens():
    rng = np.random.default_rng(0)
    # A dense blob and four far corners: FPS must pick the corners early.
    blob = rng.normal(0, 0.01, size=(500, 3))
    corners = np.array([[1, 1, 0], [-1, 1, 0], [1, -1, 0], [-1, -1, 0]], float)
    pts = torch.tensor(np.concatenate([blob, corners]), dtype=torch.float32)[None]
    idx = farthest_point_indices(pts, 6)[0].tolist()
    assert len(set(idx)) == 6
    assert set(range(500, 504)) <= set(idx[:5])


def test_config_rejects_bad_shapes():
    with pytest.raises(ValueError, match="grid x=30 must divide by 4"):
        ModelConfig(grid=(30, 32, 4))
    with pytest.raises(ValueError, match="n_tokens"):
        ModelConfig(n_points=100, n_tokens=256)


def test_public_api_is_complete_and_lazy():
    import policy

    assert sorted(policy.__all__) == sorted(policy._EXPORTS)
    for name in policy.__all__:
        assert getattr(policy, name) is not None


def test_fps_paths_agree():
    """The torch loop (used on CUDA) and the numpy loop (CPU) pick identical tokens."""
    from policy.network import _fps_numpy, _fps_torch

    x = torch.randn(3, 700, 3, generator=torch.Generator().manual_seed(0))
    assert torch.equal(_fps_torch(x, 64), torch.from_numpy(_fps_numpy(x.numpy(), 64)))


def test_a_table_frame_model_embeds_each_actions_table_position():
    """With world_xy the same noisy action in the same normalised cloud means another thing at another place
    on the table; without it, once the centre's global projection is silenced, it means the same."""
    from hardware.errors import ConfigError

    cfg = ModelConfig.tiny(condition_on_centre=True)
    outs = {}
    for world in (False, True):
        net = build_net(ModelConfig.tiny(condition_on_centre=True, world_xy=world), seed=1)
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p) * 0.05)
            net.denoiser.centre_proj.weight.zero_(), net.denoiser.centre_proj.bias.zero_()
        xyz = torch.randn(1, cfg.n_points, 3) * 0.3
        x, t = torch.randn(1, 2, 2, 3) * 0.3, torch.tensor([[5, 5]])
        outs[world] = [net(xyz, x, t, torch.tensor([c])) for c in ([0.0, 0.0], [0.5, -0.3])]
    assert torch.allclose(*outs[False], atol=1e-6)
    assert not torch.allclose(*outs[True], atol=1e-3)
    with pytest.raises(ConfigError, match="world_xy"):
        ModelConfig.tiny(world_xy=True)  # no centre to place it with
