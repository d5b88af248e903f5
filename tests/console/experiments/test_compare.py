"""``deformpam sessions compare``: two evaluations paired by trial seed, with the paired interval."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from console.cli import main
from console.experiments.compare import compare_sessions
from hardware.errors import UsageError
from hardware.metrics import Metrics
from sessions import SQLiteSessionStore
from sessions.synthetic import synthetic_step


def _evaluation(store, sid, task, finals: dict[int, float], successes=()):
    """One autonomous session: a one-step trial per seed ending at IoU = the given final value."""
    store.create_session(task, "autonomous", "ci", session_id=sid)
    for t, (seed, f) in enumerate(finals.items()):
        store.start_trial(sid, seed=seed, initial_metrics=Metrics(0.05, 0.1, 0.09))
        store.record_step(sid, synthetic_step(task, t, 0, n_points=60, metrics=Metrics(f, f, 0.1 - f / 10)))
        store.end_trial(sid, t, "success" if seed in successes else "max_steps")


@pytest.fixture
def root(tmp_path):
    r = tmp_path / "store"
    with SQLiteSessionStore(r) as s:
        _evaluation(s, "sl-run", "rope", {10: 0.20, 11: 0.30, 12: 0.25, 13: 0.40, 99: 0.9})
        # B is the same trials (B's seed 14 has no partner), better by 0.05-0.15
        _evaluation(s, "pam-run", "rope", {10: 0.30, 11: 0.35, 12: 0.40, 13: 0.45, 14: 0.8}, successes=(14,))
        _evaluation(s, "other-seeds", "rope", {500: 0.3, 501: 0.3})
        _evaluation(s, "pile-run", "granular", {10: 0.3, 11: 0.3})
    return r


def test_trials_are_paired_by_seed_and_the_interval_is_students(root):
    with SQLiteSessionStore(root) as s:
        c = compare_sessions(s, "sl", "pam")
    d = np.array([0.10, 0.05, 0.15, 0.05])
    assert c.seeds == (10, 11, 12, 13) and c.metric == "iou" and not c.lower_is_better
    assert c.diff == pytest.approx(d.mean())
    assert c.half == pytest.approx(stats.t.ppf(0.975, 3) * d.std(ddof=1) / 2)
    assert (c.b_better, c.a_better, c.unpaired_a, c.unpaired_b) == (4, 0, 1, 1)
    assert c.success_b == 0  # the only success (seed 14) has no partner
    assert c.verdict == "B is better (the interval excludes zero)"
    with SQLiteSessionStore(root) as s:
        emd = compare_sessions(s, "pam", "sl", metric="emd")  # lower is better: A (pam) wins
    assert emd.lower_is_better and emd.diff > 0 and emd.verdict.startswith("A is better")
    with SQLiteSessionStore(root) as s, pytest.raises(UsageError, match="'rope' and .* is 'granular'"):
        compare_sessions(s, "sl-run", "pile-run")


def test_the_cli_prints_the_comparison_and_refuses_what_cannot_be_paired(root, capsys):
    base = ["sessions", "--sessions", str(root), "compare"]
    assert main([*base, "sl-run", "pam-run", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["pairs"] == 4 and got["b_better"] == 4 and got["unpaired"] == {"a": 1, "b": 1}
    assert main([*base, "sl-run", "pam-run"]) == 0
    out = capsys.readouterr().out
    assert f"B − A: {0.0875:+.3f} ±" in out and "interval excludes zero" in out and "left out: 1 trial(s) of A" in out
    assert main([*base, "sl-run", "pile-run"]) == 2
    assert "compare one task" in capsys.readouterr().err
    assert main([*base, "sl-run", "other-seeds"]) == 2
    assert "share no trial seed" in capsys.readouterr().err
