"""``bench busy``: one decision run in a fresh interpreter beside a spinning process."""

from console.bench.busy import BusyConfig, child_env, run_condition
from console.bench.perf import PerfConfig
from console.runtime.threads import usable_cores


def test_the_product_policy_leaves_the_busy_core_alone_and_the_viewer_serves():
    cfg = BusyConfig(PerfConfig(task="rope", steps=1, size="tiny", paper=False), busy=1, rounds=1, viewer=True)
    out = run_condition(cfg, product_policy=True, busy=1)
    assert out["steps"] == 1 and out["decision_latency_ms"] > 0
    assert out["omp_wait_policy"] == "PASSIVE"
    assert out["threads"] <= max(1, usable_cores() - 1)  # the spinner's core is not counted as free


def test_torch_default_runs_get_no_product_settings(monkeypatch):
    monkeypatch.setenv("OMP_WAIT_POLICY", "PASSIVE")
    monkeypatch.setenv("DEFORMPAM_THREADS", "1")
    env = child_env(product_policy=False)
    assert "OMP_WAIT_POLICY" not in env and "DEFORMPAM_THREADS" not in env
    assert child_env(product_policy=True)["OMP_WAIT_POLICY"] == "PASSIVE"
