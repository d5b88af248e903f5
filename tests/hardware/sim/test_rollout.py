import json

import numpy as np

from hardware.sim.rollout import run_expert, time_primitives


def test_expert_rollout_is_deterministic_and_writes_its_record(tmp_path):
    a = run_expert("rope", seed=2, steps=2, out_dir=tmp_path / "a")
    b = run_expert("rope", seed=2, steps=2)
    assert a.metrics == b.metrics and a.actions == b.actions
    data = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert data["task"] == "rope" and len(data["steps"]) == 3
    assert len(a.images) == 3 and all(p.exists() and p.stat().st_size > 1000 for p in a.images)


def test_time_primitives_measures_each_step():
    times = time_primitives("granular", n_steps=2)
    assert len(times) == 2 and all(np.isfinite(t) and t > 0 for t in times)
