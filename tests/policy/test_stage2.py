"""Stage 2 end to end on the knob-strip toy: SL (both ends) -> preferences for the knob end -> DPO and
an explicit head; the rewards must then rank knob-end candidates first on held-out strips."""

import json
import math
import shutil
import threading

import numpy as np
import pytest
import torch

from deformpam_toys import assign_modes, toy_preference_states, toy_sl_states
from policy.checkpoint import CheckpointError, load_policy
from policy.config import ModelConfig, from_dict, to_dict
from policy.data import AugmentConfig
from policy.dpo import (
    CPU_DEFAULT_EPOCHS,
    CPU_DEFAULT_LR,
    CPU_DEFAULT_T_FRACTION,
    DEFAULT_BETA,
    DPOConfig,
    dpo_loss,
    dpo_margin,
    dpo_reference_id,
    dpo_t_fraction,
    evaluate_dpo,
    frozen_copy,
    pair_errors,
    pair_noise,
    train_dpo,
)
from policy.explicit import ExplicitRewardModel, ExplicitScorer, RewardConfig, train_reward
from policy.methods import build_method
from policy.model import digest, weights_bytes
from policy.prefdata import collate_pairs, generator, prepare_preference_states
from policy.rewards import ImplicitScorer, ranking_auc
from policy.train_sl import TrainConfig, train


@pytest.fixture(scope="module")
def stage2(tmp_path_factory):
    root = tmp_path_factory.mktemp("stage2")
    sl_cfg = TrainConfig(epochs=100, batch_size=6, lr=3e-3, model=ModelConfig.tiny(), val_fraction=0.0,
                         progress=False, save_every=10_000, ema_decay=None, warmup_steps=10, device="cpu")
    train(toy_sl_states(n_states=12, n_points=400, seed=0), "rope", root / "sl", sl_cfg)
    pref = toy_preference_states(n_states=16, n_points=400, seed=1)
    held = toy_preference_states(n_states=16, n_points=400, seed=2, split="validation")
    dpo_summary = train_dpo(root / "sl", pref, root / "dpo",
                            DPOConfig(epochs=80, lr=1e-3, progress=False, device="cpu", val_fraction=0.0))
    rw_summary = train_reward(root / "sl", pref, root / "reward",
                              RewardConfig(epochs=40, lr=3e-3, progress=False, device="cpu", val_fraction=0.0))
    return {"root": root, "pref": pref, "held": held, "dpo": dpo_summary, "reward": rw_summary,
            "sl_policy": load_policy(root / "sl", device="cpu"), "dpo_policy": load_policy(root / "dpo", device="cpu")}


def test_dpo_checkpoint_is_a_policy_that_records_its_reference(stage2):
    root, sl, dpo = stage2["root"], stage2["sl_policy"], stage2["dpo_policy"]
    assert (root / "dpo" / "policy.json").is_file() and (root / "dpo" / "model.safetensors").is_file()
    assert (root / "dpo" / "dpo.png").stat().st_size > 1000
    meta = json.loads((root / "dpo" / "policy.json").read_text())
    assert meta["training"]["stage"] == "dpo" and meta["training"]["reference_model_id"] == sl.model_id
    assert meta["training"]["reference_checkpoint"] == str(root / "sl")
    assert dpo_reference_id(dpo) == sl.model_id and dpo.model_id != sl.model_id
    assert dpo_reference_id(sl) is None
    # The frozen reference was bitwise the SL weights at the end of training.
    assert stage2["dpo"]["reference_digest"] == sl.model_id
    assert stage2["dpo"]["beta"] == DEFAULT_BETA and stage2["dpo"]["beta_t"] == 100 * DEFAULT_BETA
    assert stage2["dpo"]["pair_groups"]["a0"] == 16 * 8


def test_dpo_loss_falls(stage2):
    sl, dpo, pref = stage2["sl_policy"], stage2["dpo_policy"], stage2["pref"]
    start = evaluate_dpo(sl, sl, pref)  # policy = reference: every margin is exactly zero
    assert start["loss"] == pytest.approx(math.log(2), abs=1e-7) and start["acc"] == 0.0
    end = evaluate_dpo(dpo, sl, pref)  # on the timestep band the DPO model was trained on
    assert dpo_t_fraction(dpo) == CPU_DEFAULT_T_FRACTION and dpo_t_fraction(sl) is None
    assert end["loss"] < math.log(2) - 0.05 and end["acc"] > 0.6, end
    hist = stage2["dpo"]["history"]
    assert np.mean([h["train_loss"] for h in hist[-10:]]) < np.mean([h["train_loss"] for h in hist[:10]])
    assert stage2["dpo"]["first_step_loss"] == pytest.approx(math.log(2), abs=1e-6)


def test_implicit_reward_ranks_the_preferred_mode_first_on_held_out_states(stage2):
    scorer = ImplicitScorer(stage2["dpo_policy"], stage2["sl_policy"])
    aucs = [ranking_auc(scorer.score(s.points, s.candidates, seed=0), s.preferred) for s in stage2["held"]]
    assert np.mean(aucs) >= 0.9, aucs
    # RAS end to end: the SL model proposes 8 (both ends), deformpam picks; the pick is the knob end far more
    # often than the SL model's own first sample.
    method = build_method("deformpam", {"sl": stage2["root"] / "sl", "dpo": stage2["root"] / "dpo"}, device="cpu")
    plain = build_method("sl", {"sl": stage2["sl_policy"]})
    ras, first = [], []
    for i, s in enumerate(stage2["held"]):
        for pick, m in ((ras, method), (first, plain)):
            d = m.propose_and_select(s.points, 8, seed=i)
            pick.append(assign_modes(d.candidates.points[d.index:d.index + 1], s.modes)[0][0] == 0)
    assert np.mean(ras) >= 0.8 and np.mean(ras) > np.mean(first), (np.mean(ras), np.mean(first))
    assert method.identities == {"sl": stage2["sl_policy"].model_id, "dpo": stage2["dpo_policy"].model_id}


def test_explicit_head_learns_the_same_preference(stage2, tmp_path):
    root, sl = stage2["root"], stage2["sl_policy"]
    assert stage2["reward"]["sl_model_id"] == sl.model_id and (root / "reward" / "reward.png").is_file()
    scorer = ExplicitScorer.from_checkpoint(root / "reward", device="cpu")
    aucs = [ranking_auc(scorer.score(s.points, s.candidates, seed=0), s.preferred) for s in stage2["held"]]
    assert np.mean(aucs) >= 0.9, aucs
    # The frozen encoder is the SL encoder, bit for bit.
    enc = scorer.model.net.encoder.state_dict()
    for k, v in sl.net.encoder.state_dict().items():
        assert torch.equal(enc[k], v), k
    copy = tmp_path / "reward"
    shutil.copytree(root / "reward", copy)
    (copy / "reward.safetensors").write_bytes(b"broken")
    with pytest.raises(CheckpointError, match="truncated or corrupt.*reward.json"):
        ExplicitRewardModel.load(copy)
    with pytest.raises(CheckpointError, match="not a reward checkpoint folder"):
        ExplicitRewardModel.load(root / "sl")


def test_rewards_are_reproducible_with_a_seed_and_batching_changes_nothing(stage2):
    sl, dpo = stage2["sl_policy"], stage2["dpo_policy"]
    s = stage2["held"][0]
    scorer = ImplicitScorer(dpo, sl, draws=4)
    a, b = scorer.score(s.points, s.candidates, seed=3), scorer.score(s.points, s.candidates, seed=3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, scorer.score(s.points, s.candidates, seed=4))
    # One batched pass equals one forward per candidate, draw and model (no leakage between candidates).
    np.testing.assert_allclose(scorer.score_unbatched(s.points, s.candidates, seed=3), a, rtol=1e-4, atol=1e-4)
    # A Candidates object supplies its own seed.
    c = sl.propose(s.points, 8, seed=11)
    np.testing.assert_array_equal(scorer.score(s.points, c), scorer.score(s.points, c.points, seed=11))
    # Reusing the proposer's encoding (as Method does) changes no reward.
    state = sl.encode(s.points, 11)
    np.testing.assert_array_equal(scorer.score(s.points, c, encoded={sl.model_id: state}), scorer.score(s.points, c))
    assert not scorer.shared_encoder
    indep = ImplicitScorer(dpo, sl, draws=4, common_noise=False).score(s.points, s.candidates, seed=3)
    assert indep.shape == (8,) and not np.array_equal(indep, a)
    with pytest.raises(CheckpointError, match="finetuned from SL model"):
        ImplicitScorer(dpo, dpo)


def test_the_dpo_half_runs_beside_the_sl_half_and_changes_no_reward(stage2):
    sl, dpo = stage2["sl_policy"], stage2["dpo_policy"]
    s = stage2["held"][2]
    ran: dict[str, set[str]] = {"sl": set(), "dpo": set()}
    hooks = [pol.net.denoiser.register_forward_hook(lambda *_, k=k: ran[k].add(threading.current_thread().name))
             for k, pol in (("sl", sl), ("dpo", dpo))]
    enc_hook = dpo.net.encoder.register_forward_hook(lambda *_: ran["dpo"].add("encoder:" + threading.current_thread().name))
    try:
        serial = ImplicitScorer(dpo, sl, draws=4, parallel=False)
        beside = ImplicitScorer(dpo, sl, draws=4, parallel=True)
        a = serial.score(s.points, s.candidates, seed=7)
        assert ran["dpo"] == {"MainThread", "encoder:MainThread"}
        ran["dpo"].clear()
        np.testing.assert_array_equal(beside.score(s.points, s.candidates, seed=7), a)
        assert ran["sl"] == {"MainThread"} and all("implicit-reward" in n for n in ran["dpo"])
        # The method starts the DPO encoder pass before proposing; the rewards are those of the serial scorer.
        ran["dpo"].clear()
        method = build_method("deformpam", {"sl": sl, "dpo": dpo}, draws=4)
        method.scorer.parallel = True
        scored = method.propose_and_score(s.points, 8, seed=9)
        assert any(n.startswith("encoder:implicit-reward") for n in ran["dpo"])
        np.testing.assert_array_equal(scored.rewards, serial.score(s.points, scored.candidates))
        # An error on the worker reaches the caller as itself.
        def boom(*_):
            raise RuntimeError("boom on " + threading.current_thread().name)

        hooks.append(dpo.net.denoiser.register_forward_hook(boom))
        with pytest.raises(RuntimeError, match="boom on implicit-reward"):
            beside.score(s.points, s.candidates, seed=7)
    finally:
        for h in (*hooks, enc_hook):
            h.remove()
        beside.close()
        method.scorer.close()


def test_same_noise_and_timestep_for_winner_loser_policy_and_reference(stage2):
    sl, dpo, pref = stage2["sl_policy"], stage2["dpo_policy"], stage2["pref"]
    prepared, _ = prepare_preference_states(pref[:3], sl.normalizer)
    batch = collate_pairs(prepared, sl.model_config.n_points, np.random.default_rng(0), None, 0.4, True)
    noise, t = pair_noise(batch, 100, generator(0))
    # A copy of the reference as the policy: every margin is exactly zero (same x_t, ε and t for both).
    # (With autograd on for one of them, kernels may differ in the last bits: ~1e-8 of the loss.)
    with torch.no_grad():
        pe, re = pair_errors([frozen_copy(sl.net), sl.net], sl.diffusion, batch, noise, t)
        assert torch.count_nonzero(dpo_margin(pe, re, 100.0)) == 0
        # Winner = loser: exactly zero for any policy (winner and loser share ε and t).
        batch.lose = batch.win.clone()
        pe, re = pair_errors([dpo.net, sl.net], sl.diffusion, batch, noise, t)
        assert torch.count_nonzero(dpo_margin(pe, re, 100.0)) == 0
    m = torch.tensor([[-1.0, 0.0, 2.0]])
    mask = torch.ones_like(m)
    assert float(dpo_loss(m, mask, "sigmoid")) == pytest.approx(-float(torch.sigmoid(m).mean()))
    assert float(dpo_loss(m, mask)) == pytest.approx(float(-torch.nn.functional.logsigmoid(m).mean()))


def test_dpo_timesteps_can_be_drawn_from_the_low_noise_band_the_reward_reads(stage2):
    sl, pref = stage2["sl_policy"], stage2["pref"]
    prepared, _ = prepare_preference_states(pref[:4], sl.normalizer)
    batch = collate_pairs(prepared, sl.model_config.n_points, np.random.default_rng(0), None, 0.4, True)
    _, t_all = pair_noise(batch, 100, generator(0))
    _, t_low = pair_noise(batch, 100, generator(0), t_fraction=0.1)
    assert int(t_low.max()) < 10 <= int(t_all.max())
    assert int(pair_noise(batch, 100, generator(0), t_fraction=0.001)[1].max()) == 0  # at least one timestep
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="t_fraction"):
            DPOConfig(t_fraction=bad)
    old = {k: v for k, v in to_dict(DPOConfig()).items() if k != "t_fraction"}  # a checkpoint from before the field
    assert from_dict(DPOConfig, old).t_fraction == 1.0


def test_reference_is_frozen_and_the_callers_policy_untouched(stage2, tmp_path):
    sl = stage2["sl_policy"]
    before = digest(weights_bytes(sl.net))
    ref = frozen_copy(sl.net)
    assert not ref.training and not any(p.requires_grad for p in ref.parameters())
    summary = train_dpo(sl, stage2["pref"][:6], tmp_path, DPOConfig(epochs=2, lr=1e-3, loss="sigmoid", progress=False,
                                                                     device="cpu", val_fraction=0.0, batch_size=3,
                                                                     augment=AugmentConfig.none()))
    assert digest(weights_bytes(sl.net)) == before and all(p.grad is None for p in sl.net.parameters())
    assert summary["reference_digest"] == before[:16] == summary["reference_model_id"]
    assert summary["reference_checkpoint"] is None and summary["loss_form"] == "sigmoid"
    assert load_policy(tmp_path, device="cpu").model_id != sl.model_id


def test_frozen_encoder_dpo_shares_one_encoder_pass(stage2, tmp_path):
    sl, s = stage2["sl_policy"], stage2["held"][1]
    train_dpo(sl, stage2["pref"][:6], tmp_path, DPOConfig(epochs=2, lr=1e-3, progress=False, device="cpu",
                                                           val_fraction=0.0, train_encoder=False))
    dpo = load_policy(tmp_path, device="cpu")
    scorer = ImplicitScorer(dpo, sl, draws=4)
    assert scorer.shared_encoder and dpo.model_id != sl.model_id
    for pol in (sl, dpo):  # an SL proposal (deformpam) or a DPO one (dpo+implicit-ras)
        c = pol.propose(s.points, 8, seed=5)
        np.testing.assert_array_equal(scorer.score(s.points, c, encoded={pol.model_id: pol.encode(s.points, 5)}),
                                      scorer.score(s.points, c))
    np.testing.assert_allclose(scorer.score_unbatched(s.points, c), scorer.score(s.points, c), rtol=1e-4, atol=1e-4)
    # The explicit head on the frozen SL encoder reuses the proposer's encoding too.
    reward = ExplicitScorer.from_checkpoint(stage2["root"] / "reward", device="cpu")
    assert reward.model.encoder_of == sl.model_id
    c = sl.propose(s.points, 8, seed=6)
    np.testing.assert_array_equal(reward.score(s.points, c, encoded={sl.model_id: sl.encode(s.points, 6)}),
                                  reward.score(s.points, c))


def test_dpo_defaults_and_config_round_trip(stage2):
    sl = stage2["sl_policy"]
    cpu = DPOConfig().resolved(sl, torch.device("cpu"))
    assert cpu.lr == CPU_DEFAULT_LR and cpu.epochs == CPU_DEFAULT_EPOCHS and cpu.beta == DEFAULT_BETA
    assert cpu.t_fraction == CPU_DEFAULT_T_FRACTION == 0.1  # the implicit reward's band (decision 0083)
    gpu = DPOConfig().resolved(sl, torch.device("cuda"))
    assert gpu.lr == 1e-5 and gpu.epochs == 200 and gpu.t_fraction == 1.0  # the paper's schedule
    assert DPOConfig(t_fraction=1.0).resolved(sl, torch.device("cpu")).t_fraction == 1.0
    assert DPOConfig(lr=3e-5).resolved(sl, torch.device("cpu")).lr == 3e-5
    assert from_dict(DPOConfig, json.loads(json.dumps(to_dict(cpu)))) == cpu
    with pytest.raises(ValueError, match="loss must be one of"):
        DPOConfig(loss="hinge")
