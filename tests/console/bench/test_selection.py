"""``deformpam bench selection``: the statistics, and one real scored state on the simulated cell."""

import numpy as np
import pytest
import torch

from console.bench.selection import (
    SelectionState,
    collect_states,
    oracle_selector,
    selection_ceiling,
    summarise,
)
from console.runtime.loop import Proposal
from hardware.errors import UsageError
from hardware.sim.registry import make_cell, make_expert
from hardware.sim.vetted import lookahead_gain
from policy.config import ModelConfig
from policy.model import DiffusionPolicy


def _state(gains, **rewards):
    return SelectionState(0, 0, np.asarray(gains, dtype=float), 0.01, {k: np.asarray(v, float) for k, v in rewards.items()})


def test_summary_figures_follow_their_definitions():
    states = [
        _state([0.0, 0.1, 0.2, 0.3], right=[0, 1, 2, 3], wrong=[3, 2, 1, 0]),
        _state([0.4, 0.0, 0.2, np.nan], right=[9, 0, 5, 100], wrong=[0, 1, 2, 3]),  # a refused candidate is skipped
    ]
    s = summarise(states)
    assert s["first"]["pick_gain"]["mean"] == pytest.approx(0.2)
    assert s["mean"]["pick_gain"]["mean"] == pytest.approx((0.15 + 0.2) / 2)
    assert s["best"]["pick_gain"]["mean"] == pytest.approx(0.35)
    assert s["right"]["pick_gain"]["mean"] == pytest.approx(0.35)
    assert s["right"]["spearman"]["mean"] == pytest.approx(1.0)
    assert s["right"]["top1"]["mean"] == 1.0 and s["right"]["recovered"]["mean"] == pytest.approx(1.0)
    assert s["wrong"]["pick_gain"]["mean"] == pytest.approx((0.0 + 0.2) / 2)
    assert s["wrong"]["spearman"]["mean"] == pytest.approx(-0.75)  # -1 on the first state, -0.5 on the second
    assert s["wrong"]["top1"]["mean"] == 0.0
    assert s["wrong"]["recovered"]["mean"] == pytest.approx(((0.0 - 0.15) / 0.15 + 0.0) / 2)
    with pytest.raises(UsageError, match="no state"):
        summarise([])
    with pytest.raises(UsageError, match="baseline"):
        summarise([_state([0.0, 0.1], best=[0, 1])])


def test_a_scorer_that_ranks_the_first_candidate_first_picks_what_sl_executes():
    """One seed, two steps on the real simulated rope with a tiny untrained policy: the true gains come from
    the cell's lookahead, and each scorer sees the same candidates."""
    sl = DiffusionPolicy("rope", ModelConfig.tiny(), seed=0)
    scorers = {"ranks-first": lambda cloud, cands, seed: -np.arange(len(cands.points)),
               "ranks-last": lambda cloud, cands, seed: np.arange(len(cands.points))}
    states = collect_states("rope", sl, scorers, [100000], steps=2, n=4)
    assert len(states) == 2 and [s.step for s in states] == [0, 1]
    assert all(s.gains.shape == (4,) and np.isfinite(s.gains).all() for s in states)
    s = summarise(states)
    first_gains = [st.gains[0] for st in states]
    last_gains = [st.gains[-1] for st in states]
    assert s["ranks-first"]["pick_gain"]["mean"] == pytest.approx(np.mean(first_gains))
    assert s["first"]["pick_gain"]["mean"] == pytest.approx(np.mean(first_gains))
    assert s["ranks-last"]["pick_gain"]["mean"] == pytest.approx(np.mean(last_gains))
    assert s["best"]["pick_gain"]["mean"] >= max(np.mean(first_gains), np.mean(last_gains))


def test_following_the_expert_scores_the_states_the_policy_does_not_choose():
    """--follow expert: the cell moves by the expert's a0, so two different SL models see the same states
    (the same a0 gains), while on their own trajectories (the default) they part after the first step."""
    models = [DiffusionPolicy("rope", ModelConfig.tiny(), seed=s) for s in (0, 1)]
    with torch.no_grad():  # an untrained denoiser's output layer is zero: make the two models differ
        for p in models[1].net.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    expert = [collect_states("rope", m, {}, [100001], steps=3, n=3, follow="expert") for m in models]
    own = [collect_states("rope", m, {}, [100001], steps=3, n=3) for m in models]
    assert [s.a0_gain for s in expert[0]] == [s.a0_gain for s in expert[1]]
    assert expert[0][0].a0_gain == own[0][0].a0_gain == own[1][0].a0_gain  # the same first state
    assert [s.a0_gain for s in own[0]][1:] != [s.a0_gain for s in own[1]][1:]
    with pytest.raises(ValueError, match="follow"):
        collect_states("rope", models[0], {}, [100001], steps=1, n=2, follow="operator")


def test_the_oracle_selector_executes_the_candidate_with_the_best_lookahead_gain():
    cell = make_cell("rope", 100001)
    ann = make_expert("rope", vetted=False).annotate(cell, k=3, rng=np.random.default_rng(0))
    cands = (*ann.auxiliary, ann.a0)
    gains = [lookahead_gain(cell, a) for a in cands]
    setup = type("Setup", (), {"sim": cell})()
    choice = oracle_selector(setup, None, Proposal(cands, None, None, tuple(range(len(cands))), {}), None)
    best = int(np.argmax(gains))
    assert choice.action is cands[best] and choice.decision.candidate == best
    assert [gains[i] for i in choice.fallbacks] == sorted(np.delete(gains, best), reverse=True)


def test_selection_ceiling_runs_whole_trials_under_the_oracle(tmp_path):
    DiffusionPolicy("rope", ModelConfig.tiny(), seed=0).save(tmp_path / "sl")
    got = selection_ceiling("rope", tmp_path / "sl", trials=2, n=3, first_seed=100000, steps=2)
    assert got["trials"] == 2 and len(got["finals"]) == 2 and all(np.isfinite(got["finals"]))
    assert got["outcomes"] == ["cut_short", "cut_short"] and got["success"] == 0.0


def test_an_explicit_reward_head_is_scored_beside_the_implicit_reward(tmp_path, capsys):
    """`--reward` puts the sl+explicit-ras baseline's head into the same table, and each `--draws` gives the
    implicit reward one scorer on the same states; a head of another SL model is refused before any state
    is simulated."""
    import json

    from console.cli import main
    from policy.bench_score import perturbed_copy
    from policy.explicit import ExplicitRewardModel

    sl = DiffusionPolicy("rope", ModelConfig.tiny(), seed=0)
    sl.save(tmp_path / "sl")
    ExplicitRewardModel.from_sl(sl, head_layers=1).save(tmp_path / "head")
    other = DiffusionPolicy("rope", ModelConfig.tiny(), seed=1)
    perturbed_copy(sl, scale=0.05).save(tmp_path / "dpo")  # scores as a DPO model of sl would
    ExplicitRewardModel.from_sl(other, head_layers=1).save(tmp_path / "foreign")
    base = ["bench", "selection", "--task", "rope", "--sl", str(tmp_path / "sl"), "--seeds", "2", "--steps", "1",
            "-n", "3", "--first-seed", "100000", "--json"]
    assert main([*base, "--reward", str(tmp_path / "foreign")]) == 2
    assert "foreign" in capsys.readouterr().err
    assert main([*base, "--draws", "0"]) == 2
    assert "--draws" in capsys.readouterr().err
    assert main([*base, "--reward", str(tmp_path / "head"), "--dpo", str(tmp_path / "dpo"), "--draws", "2",
                 "--draws", "3", "--out", str(tmp_path / "sel.json")]) == 0
    got = json.loads(capsys.readouterr().out)
    m2, m3 = f"{tmp_path.name}/dpo M=2", f"{tmp_path.name}/dpo M=3"  # a folder named dpo is labelled by its parent
    assert got["states"] == 2 and {"head (explicit)", m2, m3} <= set(got["scorers"])
    per_state = json.loads((tmp_path / "sel.json").read_text())["per_state"]
    assert all(len(s["rewards"][k]) == 3 for s in per_state for k in ("head (explicit)", m2, m3))
    # the two M differ only in their draws: different rewards for the same candidates
    assert any(s["rewards"][m2] != s["rewards"][m3] for s in per_state)
