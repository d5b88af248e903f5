"""``make demo``: the console's loop on the fake robot with the shipped SL + DPO checkpoints."""

import numpy as np

from console.cli import main
from policy import shipped
from sessions import open_store


def test_demo_runs_the_deformpam_method_on_the_shipped_checkpoints(tmp_path, capsys):
    assert main(["demo", "--headless", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "method deformpam" in out and "Recorded in" in out
    store = open_store(tmp_path / "sessions", create=False)
    try:
        (info,) = store.list_sessions()
        assert info.task == "tshirt" and info.mode.value == "autonomous"
        assert info.policy["method"] == "deformpam" and {"sl", "dpo"} <= set(info.policy)
        steps = [s.record for s in store.steps(info.id)]
        assert steps
        for st in steps:
            assert len(st.candidates) == 8 and st.rewards is not None and np.isfinite(st.rewards).all()
            assert st.scorer.startswith("implicit(")
            if st.execution is not None:  # executed only after a passing check, recorded with it
                assert st.safety and st.safety[-1].ok
    finally:
        store.close()
    assert sorted((tmp_path / "tshirt").glob("trial0_step_*.png"))


def test_demo_names_the_missing_checkpoint(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(shipped, "ROOT", tmp_path / "none")
    assert main(["demo", "--headless", "--task", "granular", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no shipped checkpoint for task 'granular'" in err and "bench pipeline --task granular" in err
