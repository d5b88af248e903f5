"""``make demo``: the console's loop on the fake robot with the shipped SL + DPO checkpoints."""

import numpy as np

from console.cli import main
from policy import shipped
from sessions import open_store


def test_demo_runs_the_deformpam_method_on_the_shipped_checkpoints(tmp_path, capsys):
    assert main(["demo", "--headless", "--steps", "3", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "method deformpam" in out and "Recorded in" in out
    assert out.startswith("demo: task tshirt: ") and "demo: trial 0 starts from seed 0: IoU " in out  # said first
    assert "demo: review it with: deformpam sessions" in out
    store = open_store(tmp_path / "sessions", create=False)
    try:
        (info,) = store.list_sessions()
        assert info.task == "tshirt" and info.mode.value == "autonomous"
        assert info.policy["method"] == "deformpam" and {"sl", "dpo"} <= set(info.policy)
        steps = [s.record for s in store.steps(info.id)]
        assert 1 <= len(steps) <= 3  # --steps 3 cuts the trial short (unless it succeeds first)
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


def test_each_picture_is_titled_with_the_metrics_of_the_state_it_shows(tmp_path):
    """The picture draws the observation a step decided on; its title must score that state, not the
    one after the step (issue 17: a thin strip at coverage 0.32 was titled 0.65)."""
    from console.cli.demo import step_pictures
    from console.runtime.headless import run_headless
    from console.runtime.loop import Choice
    from hardware.metrics import evaluate
    from hardware.sim.registry import make_expert
    from hardware.tasks import get_task
    from sessions import Decision

    def fling(setup, observed, proposal, rng):  # the raw expert's fling: cheap, and a big change of coverage
        a0 = make_expert("tshirt", vetted=False).annotate(setup.sim, k=0, rng=rng).a0
        return Choice(Decision.overridden(a0), a0)

    task = get_task("tshirt")
    with open_store(tmp_path / "sessions") as store:
        report = run_headless("tshirt", "guided", store, steps=2, seed=0, choose=fling, stop_on_success=False)
        pictures = step_pictures(store, report.session, task, "expert", tmp_path / "pics")
        (trial,) = store.trials(report.session)
        records = [s.record for s in store.steps(report.session)]
    assert [p.step for p in pictures] == [0, 1]
    assert pictures[0].metrics == trial.initial_metrics and pictures[0].after == records[0].metrics_after
    assert pictures[1].metrics == records[0].metrics_after  # the state step 1 started from
    first = pictures[0]
    shown = evaluate(first.points, task, with_emd=False).coverage  # what the picture itself shows
    assert abs(first.after.coverage - first.metrics.coverage) > 0.2  # the fling changed the state a lot ...
    assert abs(shown - first.metrics.coverage) < 0.06  # ... and the title describes the pictured one
    assert f"{first.after.coverage:.3f} after it" in first.title


def test_the_demo_says_the_task_its_starting_metrics_checkpoints_and_what_to_do_next(tmp_path):
    from pathlib import Path

    from console.cli.demo import initial_metrics, preamble
    from hardware.sim.registry import make_cell
    from hardware.tasks import get_task

    task = get_task("tshirt")
    m = initial_metrics("tshirt", 3)
    assert m == make_cell("tshirt", 3).metrics()
    ck = {"sl": "sl-1", "dpo": "dpo-2"}
    app = preamble(task, ck, m, 3, headless=False, out=Path("runs/demo"), store_root=Path("runs/demo/sessions"))
    assert app[0].startswith("demo: task tshirt: unfold a crumpled T-shirt flat (") and "at most 10 steps" in app[0]
    assert app[1] == (f"demo: trial 0 starts from seed 3: IoU {m.iou:.3f}  coverage {m.coverage:.3f}  "
                      f"EMD {m.emd * 100:.2f} cm")
    assert app[2] == "demo: checkpoints: sl sl-1, dpo dpo-2"
    assert all(k in app[3] for k in ("a approve", "r rank", "g start", "space E-STOP", "? every key"))
    assert "viewer" in app[4]
    headless = preamble(task, ck, m, 3, headless=True, out=tmp_path, store_root=tmp_path / "sessions")
    assert headless[:3] == app[:3]
    assert f"pictures go to {tmp_path / 'tshirt'}/trial*_step_NNN.png" in headless[3]
    assert f"deformpam sessions --sessions {tmp_path / 'sessions'} list" in headless[4]


def test_demo_runs_the_heatmap_heads_methods_where_they_are_shipped(tmp_path, monkeypatch, capsys):
    from deformpam_toys import toy_states
    from hardware.annotation import RankingAnnotation
    from policy.config import ModelConfig
    from policy.data import Trial
    from policy.heatmap import HeatmapTrainConfig, train_heatmap
    from policy.heatmap_dpo import HeatmapDPOConfig, train_heatmap_dpo
    from policy.pairs import PreferenceSample

    root = tmp_path / "shipped"
    monkeypatch.setattr(shipped, "ROOT", root)
    states = toy_states("rope", 3, n_points=300, seed=0)
    train_heatmap(states, "rope", root / "rope" / "heatmap",
                  HeatmapTrainConfig(epochs=1, batch_size=3, model=ModelConfig.tiny(), progress=False, device="cpu"))
    prefs = [PreferenceSample(s.points, s.actions[:2], RankingAnnotation(2, (0, 1), ()), Trial("toy", i),
                              split="train") for i, s in enumerate(states)]
    train_heatmap_dpo(root / "rope" / "heatmap", prefs, root / "rope" / "heatmap-dpo",
                      HeatmapDPOConfig(epochs=1, progress=False, device="cpu"))
    assert shipped.shipped_methods("rope") == ["heatmap", "heatmap-pam"]
    assert main(["demo", "--headless", "--task", "rope", "--method", "heatmap-pam", "--steps", "1",
                 "--out", str(tmp_path / "demo")]) == 0
    assert "method heatmap-pam" in capsys.readouterr().out
    store = open_store(tmp_path / "demo" / "sessions", create=False)
    try:
        (info,) = store.list_sessions()
        assert info.policy["method"] == "heatmap-pam"
        assert all(s.record.scorer.startswith("heatmap-implicit(") for s in store.steps(info.id))
    finally:
        store.close()
    assert main(["demo", "--headless", "--task", "tshirt", "--method", "heatmap", "--out", str(tmp_path / "d2")]) == 2
    assert "no shipped heatmap checkpoints for task 'tshirt'" in capsys.readouterr().err
