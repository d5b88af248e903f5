"""The heatmap head (policy.heatmap): a second stage-1 head beside the diffusion head.

Sized by counts (2 real rope states, 400 optimiser steps of the tiny network): a change that costs the
head its precision fails here in seconds; the 10-state figure is in docs/BENCHMARKS.md."""

import json

import numpy as np
import pytest

from hardware.errors import ConfigError
from hardware.tasks import get_task
from policy.bench_fit import collect_fit_states, sample_fidelity
from policy.bench_fit import heatmap_oracle_fidelity as oracle_fidelity
from policy.checkpoint import CheckpointError, load_policy
from policy.config import ModelConfig
from policy.heatmap import HeatmapConfig, HeatmapPolicy, HeatmapTrainConfig, train_heatmap
from policy.methods import build_method


@pytest.fixture(scope="module")
def states():
    return collect_fit_states("rope", 2, seed=0, per_trial=2)


@pytest.fixture(scope="module")
def trained(states, tmp_path_factory):
    out = tmp_path_factory.mktemp("heatmap")
    cfg = HeatmapTrainConfig(epochs=400, lr=3e-3, warmup_steps=10, device="cpu", progress=False,
                             model=ModelConfig.preset("tiny", get_task("rope")))
    return train_heatmap(states, "rope", out, cfg), out


def test_tiny_head_learns_to_put_both_points_on_its_labels(states, trained):
    summary, out = trained
    untrained = sample_fidelity(HeatmapPolicy("rope", ModelConfig.preset("tiny", get_task("rope")), device="cpu"),
                                states, n=32, seed=1000)
    fit = sample_fidelity(load_policy(out, device="cpu"), states, n=32, seed=1000)
    assert untrained.median_cm > 8
    assert fit.median_cm < 2.5 and fit.within > 0.4, fit  # measured 1.5 cm, 0.73
    assert summary["steps"] == 400 and summary["history"][-1]["train_loss"] < summary["history"][0]["train_loss"]
    assert (out / "heatmap.png").stat().st_size > 0


def test_first_points_lie_at_the_observed_cloud_and_proposals_repeat_from_their_seed(states, trained):
    policy = load_policy(trained[1], device="cpu")
    cloud = states[0].points
    a = policy.propose(cloud, n=16, seed=7)
    b = policy.propose(cloud, n=16, seed=7)
    assert np.array_equal(a.points, b.points) and a.seed == 7 and a.model_id == policy.model_id
    gap = np.linalg.norm(a.points[:, 0, None, :] - cloud[None], axis=-1).min(axis=1)
    reach = policy.heatmap_config.max_refine_m + 1.8 * get_task("rope").voxel_size
    assert gap.max() <= reach  # a cloud point (de-duplicated to its voxel), moved by its bounded offset
    assert not np.array_equal(a.points, policy.propose(cloud, n=16, seed=8).points)


def test_the_heads_form_allows_exact_actions_where_a_label_is_near_the_cloud(states, trained):
    policy = load_policy(trained[1], device="cpu")
    assert oracle_fidelity(policy, states).median_cm < 0.01
    unrefined = HeatmapPolicy("rope", ModelConfig.preset("tiny", get_task("rope")), HeatmapConfig(max_refine_m=0),
                              device="cpu")
    assert 0.3 < oracle_fidelity(unrefined, states).median_cm < 3  # the cloud's spacing at 256 points


def test_loads_through_load_policy_and_proposes_through_method_sl(states, trained):
    m = build_method("sl", {"sl": trained[1]}, device="cpu")
    d = m.propose_and_select(states[0].points, n=8, seed=3, check=lambda action: (True, "safe"))
    assert d.ok and d.index == 0 and len(d.candidates) == 8
    with pytest.raises(ConfigError, match="heatmap head"):
        build_method("deformpam", {"sl": trained[1], "dpo": trained[1]}, device="cpu")


def test_where_nothing_else_chooses_the_head_offers_the_most_likely_of_its_best_of_draws(states, trained):
    """Decision 0097: method ``heatmap`` (rule "first") executes the most likely of 32 draws at temperature 1
    on the rope; a scored use (heatmap-pam, a ranking) keeps its N draws at the head's own temperature."""
    policy = load_policy(trained[1], device="cpu")
    cfg = policy.heatmap_config
    assert (cfg.best_of, cfg.best_of_temperature, cfg.temperature) == (32, 1.0, 0.1)  # HeatmapConfig.for_task
    cloud = states[0].points
    method = build_method("heatmap", {"heatmap": trained[1]}, device="cpu")
    chosen = method.propose_and_score(cloud, 8, seed=5)
    wide = load_policy(trained[1], device="cpu")
    wide.temperature = 1.0
    pool = wide.propose(cloud, n=32, seed=5)
    assert np.array_equal(chosen.candidates.points, pool.points[:8]) and chosen.order[0] == 0
    assert method.proposal_note(8) == "the 8 most likely of 32 draws at temperature 1"
    assert policy.describe_proposal(8) == "8 draws at temperature 0.1"
    scored = build_method("heatmap-pam", {"heatmap": trained[1], "heatmap-dpo": trained[1]}, device="cpu",
                          check_reference=False).propose_and_score(cloud, 8, seed=5)
    assert np.array_equal(scored.candidates.points, policy.propose(cloud, n=8, seed=5).points)
    assert not np.array_equal(scored.candidates.points, chosen.candidates.points)
    plain = HeatmapPolicy("rope", ModelConfig.preset("tiny", get_task("rope")), HeatmapConfig(best_of=0), device="cpu")
    state = plain.encode(cloud, 5)
    assert np.array_equal(plain.propose_state(state, 8, 5, best_of=True).points, plain.propose_state(state, 8, 5).points)
    with pytest.raises(ConfigError, match="best_of"):
        HeatmapConfig(best_of=-1)


def test_a_tampered_weights_file_is_refused_before_use(trained, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(trained[1], bad)
    w = bad / "heatmap.safetensors"
    w.write_bytes(w.read_bytes()[:-8] + b"\0" * 8)
    with pytest.raises(CheckpointError, match="sha256|size"):
        load_policy(bad, device="cpu")
    meta = json.loads((bad / "heatmap.json").read_text())
    assert meta["head"] == "heatmap" and meta["task"] == "rope"
    with pytest.raises(CheckpointError, match="tshirt|rope"):
        HeatmapPolicy.load(trained[1], task="tshirt", device="cpu")


def test_config_refuses_what_cannot_train():
    with pytest.raises(ConfigError, match="temperature"):
        HeatmapConfig(temperature=0)
    with pytest.raises(ConfigError, match="local_k"):
        HeatmapPolicy("rope", ModelConfig.preset("tiny", get_task("rope"), local_k=0), device="cpu")


def test_a_flings_second_grasp_is_a_second_heatmap_on_the_cloth(tmp_path):
    """Both grasps of a fling lie on the cloth: the second is chosen among the cloud's points, given the first."""
    tshirt = collect_fit_states("tshirt", 2, seed=0, per_trial=1)
    cfg = HeatmapTrainConfig(epochs=200, lr=3e-3, warmup_steps=10, device="cpu", progress=False,
                             model=ModelConfig.preset("tiny", get_task("tshirt")))
    summary = train_heatmap(tshirt, "tshirt", tmp_path, cfg)
    policy = load_policy(tmp_path, device="cpu")
    assert policy.heatmap_config.second == "points" and summary["config"]["head"]["second"] == "points"
    assert HeatmapConfig.for_task(get_task("rope")).second == "mixture"
    # the fling draws from the learned distribution itself, so its N pairs differ (decision 0093)
    assert policy.heatmap_config.temperature == 1.0 and HeatmapConfig.for_task(get_task("rope")).temperature == 0.1
    cloud = tshirt[0].points
    c = policy.propose(cloud, n=16, seed=2)
    gap = np.linalg.norm(c.points[:, :, None, :] - cloud[None, None], axis=-1).min(axis=-1)
    assert gap.max() <= policy.heatmap_config.max_refine_m + 2 * get_task("tshirt").voxel_size
    assert oracle_fidelity(policy, tshirt).median_cm < 0.01
    fit = sample_fidelity(policy, tshirt, n=32, seed=5)
    untrained = sample_fidelity(HeatmapPolicy("tshirt", policy.model_config, device="cpu"), tshirt, n=32, seed=5)
    assert fit.median_cm < 0.5 * untrained.median_cm, (fit, untrained)


def test_dpo_on_the_heads_likelihood_moves_the_implicit_reward_towards_the_preferred_action(states, trained,
                                                                                          tmp_path):
    """Stage 2 for the heatmap head: pairs that prefer one labelled action over another raise its implicit
    reward against the SL reference, on the training states."""
    from hardware.annotation import RankingAnnotation
    from policy.data import Trial
    from policy.heatmap_dpo import HeatmapDPOConfig, HeatmapImplicitScorer, train_heatmap_dpo
    from policy.pairs import PreferenceSample

    sl = load_policy(trained[1], device="cpu")
    # three labelled alternatives of each state: the first ranked above the other two
    prefs = [PreferenceSample(st.points, st.actions[1:4], RankingAnnotation(3, (0, 1, 2), ()), Trial("toy", i),
                              split="train") for i, st in enumerate(states)]
    summary = train_heatmap_dpo(sl, prefs, tmp_path, HeatmapDPOConfig(epochs=30, lr=1e-3, warmup_steps=2, device="cpu",
                                                                      progress=False))
    dpo = load_policy(tmp_path, device="cpu")
    assert summary["sl_model_id"] == sl.model_id and summary["final_train_acc"] > 0.9
    scorer = HeatmapImplicitScorer(dpo, sl)
    for st in states:
        r = scorer.score(st.points, st.actions[1:4], seed=0)
        assert r[0] > r[1] and r[0] > r[2], r
    m = build_method("heatmap-pam", {"heatmap": trained[1], "heatmap-dpo": tmp_path}, device="cpu")
    d = m.propose_and_select(states[0].points, n=8, seed=1, check=lambda action: (True, "safe"))
    assert d.ok and d.rewards is not None and d.index == int(np.argmax(d.rewards))
    other = load_policy(trained[1], device="cpu")
    other.net.logit.bias.data += 1.0
    other.refresh_id()
    with pytest.raises(CheckpointError, match="finetuned from SL model"):
        HeatmapImplicitScorer(dpo, other)

    # Side by side (the DPO head encodes beside the proposal and scores on a worker thread, the SL head's
    # per-point features are reused from its proposal): the same rewards as the serial scorer, bit for bit.
    import threading

    ran: set[str] = set()
    hook = m.scorer.dpo.net.encoder.register_forward_hook(lambda *_: ran.add(threading.current_thread().name))
    try:
        serial = HeatmapImplicitScorer(dpo, sl, parallel=False)
        for parallel in (False, True):
            ran.clear()
            m.scorer.parallel = parallel
            scored = m.propose_and_score(states[1].points, 8, seed=3)
            np.testing.assert_array_equal(scored.rewards, serial.score(states[1].points, scored.candidates, seed=3))
            assert all(("implicit-reward" in n) == parallel for n in ran) and ran, ran
    finally:
        hook.remove()
        m.scorer.close()


def test_where_the_target_is_fixed_on_the_table_each_point_sees_its_table_frame_position():
    """The pile's T stays where it is on the table, so a point's score needs its own table-frame position;
    the rope's and the T-shirt's targets move with the object, so their heads stay in the cloud's frame."""
    import torch

    from policy.config import from_dict

    pile = get_task("granular")
    assert HeatmapConfig.for_task(pile).world_xy
    assert not HeatmapConfig.for_task(get_task("rope")).world_xy and not HeatmapConfig.for_task(get_task("tshirt")).world_xy
    assert from_dict(HeatmapConfig, {"hidden": 128}).world_xy is False  # checkpoints written before the field
    model = ModelConfig.preset("tiny", pile)
    policy = HeatmapPolicy(pile, model, device="cpu", seed=0)
    rng = np.random.default_rng(0)
    v = pile.voxel_size  # points at voxel centres, moved by whole voxels: de-duplication keeps the same points
    cells = rng.choice(30 * 30, 400, replace=False)
    cloud = np.column_stack([(cells % 30 - 15 + 0.5) * v, (cells // 30 - 15 + 0.5) * v, rng.uniform(0, 0.02, 400)])
    step = np.array([25 * v, -8 * v, 0.0])
    moved = cloud + step
    # the same shape at another place on the table: the same normalised input, another table position
    a, b = policy.encode(cloud, seed=1), policy.encode(moved, seed=1)
    assert torch.allclose(a.xyz, b.xyz, atol=1e-5)
    seen = []
    policy.net.point_in.register_forward_hook(lambda mod, args, out: seen.append(args[0]))
    policy.propose(cloud, n=2, seed=1), policy.propose(moved, n=2, seed=1)
    bands = model.fourier_bands
    rel = slice(model.local_dim, model.local_dim + 3)
    world = slice(model.local_dim + 3 + 6 * bands, model.local_dim + 6 + 6 * bands)
    assert seen[0].shape[-1] == model.local_dim + 2 * (3 + 6 * bands)  # offset and table position, Fourier both
    assert torch.allclose(seen[0][..., rel], seen[1][..., rel], atol=1e-5)
    shift = (seen[1][..., world] - seen[0][..., world])[0] * pile.xy_scale
    assert torch.allclose(shift, torch.tensor(step, dtype=shift.dtype).expand_as(shift), atol=1e-4)
    with pytest.raises(ConfigError, match="world_xy"):
        HeatmapPolicy(pile, ModelConfig.preset("tiny", pile, canonical_yaw=True), device="cpu")
    with pytest.raises(ConfigError, match="HeatmapConfig.world_xy"):  # the denoiser's switch, not this head's
        HeatmapPolicy(pile, ModelConfig.preset("tiny", pile, world_xy=True), device="cpu")


def test_label_weights_move_weight_onto_a0_and_keep_each_states_total():
    import torch

    from policy.heatmap import HeatmapTrainConfig, label_weights

    mask = torch.tensor([[1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    assert label_weights(mask, None) is mask
    w = label_weights(mask, 0.5)
    torch.testing.assert_close(w.sum(1), mask.sum(1))  # each state keeps its weight
    torch.testing.assert_close(w[0], torch.tensor([2.0, 2 / 3, 2 / 3, 2 / 3]))
    torch.testing.assert_close(w[1], torch.tensor([1.0, 1.0, 0.0, 0.0]))  # half and half of 2
    torch.testing.assert_close(w[2], mask[2])  # a0 only: unchanged
    torch.testing.assert_close(label_weights(mask, 0.25)[0], torch.ones(4))  # 1/k: every label the same
    only = label_weights(mask, 1.0)
    assert float(only[0, 1:].abs().sum()) == 0.0 and float(only[0, 0]) == 4.0
    with pytest.raises(ConfigError, match="a0_weight"):
        HeatmapTrainConfig(a0_weight=0.0)
