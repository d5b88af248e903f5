from types import SimpleNamespace

import numpy as np
import pytest
import torch

from deformpam_toys import toy_preference_states
from policy.checkpoint import CheckpointError
from policy.config import ModelConfig
from policy.explicit import ExplicitRewardModel, ExplicitScorer
from policy.methods import METHODS, Decision, build_method, method_spec
from policy.model import DiffusionPolicy
from policy.rewards import ImplicitScorer, NullScorer, RandomScorer, Scorer
from policy.selection import select, selection_order, softmax_probabilities

CANDS = np.array([[[x, 0.0, 0.005], [x + 0.05, 0.0, 0.005]] for x in (-0.2, -0.1, 0.0, 0.1, 0.2)], np.float32)
REWARDS = np.array([0.1, 0.9, 0.5, 0.7, -0.3])


def refuse(indices, reason="arm-arm distance 3 cm < 6 cm"):
    """A check refusing the candidates whose first x is in ``indices`` (and counting its calls)."""
    calls = []

    def check(action):
        i = int(np.argmin(np.abs(CANDS[:, 0, 0] - action.points[0, 0])))
        calls.append(i)
        return (i not in indices, reason if i in indices else "safe")

    check.calls = calls
    return check


def test_argmax_takes_the_best_candidate_that_passes_and_says_why():
    sel = select(CANDS, REWARDS, "argmax", task="rope", check=refuse({1}))
    assert sel.order == (1, 3, 2, 0, 4)
    assert sel.index == 3 and sel.ok and sel.fallback
    assert [(a.index, a.rank, a.ok) for a in sel.attempts] == [(1, 0, False), (3, 1, True)]
    assert sel.attempts[0].reason == "arm-arm distance 3 cm < 6 cm"
    assert "candidate 3" in sel.reason and "choice 2" in sel.reason
    assert "candidate 1 (choice 1) failed: arm-arm distance" in sel.reason
    rec = sel.to_dict()
    assert rec["index"] == 3 and rec["attempts"][0] == {"index": 1, "rank": 0, "ok": False,
                                                          "reason": "arm-arm distance 3 cm < 6 cm"}
    ok = select(CANDS, REWARDS, "argmax", task="rope", check=refuse(set()))
    assert ok.index == 1 and not ok.fallback and len(ok.attempts) == 1


def test_when_every_candidate_fails_none_is_chosen():
    check = refuse({0, 1, 2, 3, 4}, "IK failed")
    sel = select(CANDS, REWARDS, "argmax", task="rope", check=check)
    assert sel.index is None and not sel.ok and check.calls == [1, 3, 2, 0, 4]
    assert sel.reason.startswith("no candidate passed (all 5 tried by highest reward)")
    capped = select(CANDS, REWARDS, "argmax", task="rope", check=refuse({0, 1, 2, 3, 4}), max_tries=2)
    assert len(capped.attempts) == 2 and "the first 2 of 5" in capped.reason


def test_verdict_like_results_and_invalid_actions():
    verdict = SimpleNamespace(ok=False, reasons=[SimpleNamespace(message="arm link 2 cm above the table")])
    good = SimpleNamespace(ok=True, reasons=(), plan="PLAN", summary=lambda: "SAFE pick_place by left")
    answers = iter([verdict, good])
    sel = select(CANDS, REWARDS, "argmax", task="rope", check=lambda a: next(answers))
    assert sel.index == 3 and sel.attempts[0].reason == "arm link 2 cm above the table"
    assert sel.check_result is good and sel.attempts[1].reason == "SAFE pick_place by left"
    outside = CANDS.copy()
    outside[1, 0, 0] = 5.0  # far outside the rope workspace: refused before the check runs
    check = refuse(set())
    sel = select(outside, REWARDS, "argmax", task="rope", check=check)
    assert sel.index == 3 and "not a valid action for task rope" in sel.attempts[0].reason and 1 not in check.calls
    with pytest.raises(ValueError, match="needs the task"):
        select(CANDS, REWARDS, "argmax")
    with pytest.raises(TypeError, match="the safety check returned str"):
        select(CANDS, REWARDS, "argmax", task="rope", check=lambda a: "yes")


def test_softmax_sampling_follows_its_temperature_and_random_is_uniform():
    probs = softmax_probabilities(REWARDS, 0.5)
    firsts = np.array([selection_order(REWARDS, 5, "softmax", temperature=0.5, rng=np.random.default_rng(s))[0]
                       for s in range(4000)])
    np.testing.assert_allclose(np.bincount(firsts, minlength=5) / 4000, probs, atol=0.03)
    cold = {select(CANDS, REWARDS, "softmax", task="rope", temperature=1e-3, seed=s).index for s in range(20)}
    assert cold == {1}
    a = select(CANDS, REWARDS, "softmax", task="rope", temperature=1.0, seed=7)
    assert a.order == select(CANDS, REWARDS, "softmax", task="rope", temperature=1.0, seed=7).order
    assert a.temperature == 1.0
    rand = np.array([select(CANDS, None, "random", task="rope", seed=s).index for s in range(2000)])
    assert np.bincount(rand, minlength=5).min() > 330  # ~400 each
    assert select(CANDS, None, "first", task="rope").order == (0, 1, 2, 3, 4)
    with pytest.raises(ValueError, match="needs rewards"):
        select(CANDS, None, "argmax", task="rope")
    with pytest.raises(ValueError, match="temperature must be positive"):
        select(CANDS, REWARDS, "softmax", task="rope", temperature=0.0)


@pytest.fixture(scope="module")
def tiny_models():
    sl = DiffusionPolicy("rope", ModelConfig.tiny(), device="cpu", seed=1)
    with torch.no_grad():
        for p in sl.net.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    sl.refresh_id()
    dpo = DiffusionPolicy("rope", ModelConfig.tiny(), device="cpu", seed=2)
    dpo.net.load_state_dict(sl.net.state_dict())
    with torch.no_grad():
        for p in dpo.net.parameters():
            p.add_(torch.randn_like(p) * 0.01)
    dpo.refresh_id()
    return sl, dpo


def test_the_paper_methods_are_selectable_by_name(tiny_models):
    sl, dpo = tiny_models
    assert sorted(METHODS) == sorted(["sl", "sl+sl", "dpo+implicit-ras", "sl+explicit-ras", "deformpam", "random",
                                      "heatmap", "heatmap-pam"])  # the paper's six, and the heatmap head's two
    assert method_spec("deformpam").requires == ("sl", "dpo")
    assert method_spec("sl+explicit-ras").requires == ("sl", "reward")
    assert method_spec("sl+sl").requires == ("sl+sl",)
    with pytest.raises(ValueError, match="unknown method 'dpo'"):
        build_method("dpo", {})
    with pytest.raises(ValueError, match=r"needs checkpoints for roles \['sl', 'dpo'\]; missing: \['dpo'\]"):
        build_method("deformpam", {"sl": sl})
    cloud = toy_preference_states(n_states=1, n_points=300, seed=3)[0].points
    check = refuse(set())
    m = build_method("deformpam", {"sl": sl, "dpo": dpo}, draws=4)
    d = m.propose_and_select(cloud, 8, seed=5, check=lambda a: (True, "ok"))
    assert isinstance(d, Decision) and d.rewards.shape == (8,) and d.scorer.startswith("implicit(")
    assert d.index == int(np.argmax(d.rewards)) and d.action is not None
    assert d.identities == {"sl": sl.model_id, "dpo": dpo.model_id} and d.candidates.model_id == sl.model_id
    assert set(d.timings_ms) == {"propose", "score", "select", "total"}
    np.testing.assert_array_equal(d.candidates.points, sl.propose(cloud, 8, seed=5).points)  # = propose()
    again = m.propose_and_select(cloud, 8, seed=5)
    np.testing.assert_array_equal(again.rewards, d.rewards)
    assert d.to_dict()["selection"]["index"] == d.index
    dpo_ras = build_method("dpo+implicit-ras", {"sl": sl, "dpo": dpo}, draws=4).propose_and_select(cloud, 4, seed=1)
    assert dpo_ras.candidates.model_id == dpo.model_id
    plain = build_method("sl", {"sl": sl}).propose_and_select(cloud, 4, seed=1, check=check)
    assert plain.rewards is None and plain.index == 0 and plain.scorer is None
    assert build_method("sl+sl", {"sl+sl": sl}).propose_and_select(cloud, 4, seed=1).index == 0
    rnd = build_method("random", {"sl": sl}).propose_and_select(cloud, 8, seed=1)
    assert rnd.selection.rule == "random" and rnd.rewards is None
    soft = build_method("deformpam", {"sl": sl, "dpo": dpo}, draws=4, rule="softmax", temperature=0.1)
    assert soft.propose_and_select(cloud, 8, seed=2).selection.rule == "softmax"
    with pytest.raises(ValueError, match="needs a scorer"):
        build_method("sl", {"sl": sl}, rule="argmax")


def test_explicit_method_and_scorer_protocol(tiny_models):
    sl, dpo = tiny_models
    reward = ExplicitRewardModel.from_sl(sl, head_layers=1)
    cloud = toy_preference_states(n_states=1, n_points=300, seed=3)[0].points
    d = build_method("sl+explicit-ras", {"sl": sl, "reward": reward}).propose_and_select(cloud, 6, seed=0)
    assert d.rewards.shape == (6,) and d.scorer == f"explicit(reward={reward.model_id},sl={sl.model_id})"
    with pytest.raises(CheckpointError, match="trained on SL model"):
        build_method("sl+explicit-ras", {"sl": dpo, "reward": reward})
    for scorer in (ImplicitScorer(dpo, sl, draws=2), ExplicitScorer(reward), NullScorer(), RandomScorer(3)):
        assert isinstance(scorer, Scorer)
        r = scorer.score(cloud, np.zeros((5, 2, 3), np.float32), seed=1)
        assert r.shape == (5,) and r.dtype == np.float32 and np.isfinite(r).all()
    np.testing.assert_array_equal(NullScorer().score(cloud, np.zeros((3, 2, 3))), np.zeros(3))
    a = RandomScorer(3).score(cloud, np.zeros((5, 2, 3)), seed=1)
    np.testing.assert_array_equal(a, RandomScorer(3).score(cloud, np.zeros((5, 2, 3)), seed=1))
    assert not np.array_equal(a, RandomScorer(3).score(cloud, np.zeros((5, 2, 3)), seed=2))
