"""``deformpam bench selection``: the statistics, and one real scored state on the simulated cell."""

import numpy as np
import pytest

from console.bench.selection import SelectionState, collect_states, summarise
from hardware.errors import UsageError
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
