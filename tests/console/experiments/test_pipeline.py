"""The end-to-end experiment (``deformpam experiment --quick``): every stage runs through the product's
own path and the report has its structure. Numbers are not checked here (they are the benchmark's)."""

import json
from pathlib import Path

import numpy as np
import pytest

from console.cli import main
from console.experiments.pipeline import ALL_METHODS, Pipeline, PipelineConfig, curves_of
from console.experiments.report import check_claims, mean_ci, summary_table
from hardware.errors import UsageError
from sessions import open_store


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline") / "rope"
    code = main(["experiment", "--task", "rope", "--quick", "--out", str(out), "--json"])
    assert code == 0
    return out


def test_bench_pipeline_is_the_experiment_under_its_first_name():
    from console.cli import build_parser

    argv = ["--task", "tshirt", "--scale", "0.5", "--methods", "sl", "--no-sweep", "--out", "runs/x", "--json"]
    ours = vars(build_parser().parse_args(["experiment", *argv]))
    alias = vars(build_parser().parse_args(["bench", "pipeline", *argv]))
    assert (ours.pop("command"), alias.pop("command"), alias.pop("bench")) == ("experiment", "bench", "pipeline")
    assert ours == alias  # the same options and defaults, and the same function runs them


def test_quick_pipeline_writes_the_report_and_records_sessions(quick_run, capsys):
    report = json.loads((quick_run / "report.json").read_text())
    assert report["task"] == "rope" and set(report["methods"]) == set(ALL_METHODS)
    for name, m in report["methods"].items():
        assert set(m["final"]) == {"iou", "coverage", "emd"}, name
        assert all(np.isfinite(v) for v in m["final"].values())
        assert len(m["steps"]) == 2 and all(1 <= s <= 2 for s in m["steps"])
    assert set(report["figures"]) == {"curves", "heatmaps", "reward_order", "coverage_vs_n"}
    for png in report["figures"].values():
        assert Path(png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (quick_run / "report.md").read_text()
    assert "## Final metrics" in md and "## The paper's claims" in md and "| deformpam |" in md
    assert {c["claim"] for c in report["claims"]} == {1, 2, 3, 4, 5}
    assert set(report["sweep"]) == {"deformpam", "random"} and set(report["sweep"]["random"]) == {"1", "4"}
    # everything is in the store: collection, ranking, and one autonomous session per evaluation
    store = open_store(quick_run / "sessions", create=False)
    try:
        modes = sorted(s.mode.value for s in store.list_sessions())
        assert modes.count("guided") == 1 and modes.count("ranking") == 1
        assert modes.count("autonomous") == len(ALL_METHODS) + 4  # six methods + 2 x 2 sweep points
        stages = json.loads((quick_run / "stages.json").read_text())
        deformpam = store.get_session(stages["eval:deformpam"]["session"])
        assert deformpam.policy["method"] == "deformpam" and {"sl", "dpo"} <= set(deformpam.policy)
        ranked = list(store.steps(stages["stage2_collect"]["session"]))
        assert len(ranked) == 6 and all(s.record.ranking is not None for s in ranked)
    finally:
        store.close()


def test_a_rerun_skips_finished_stages_and_other_settings_are_refused(quick_run):
    before = json.loads((quick_run / "stages.json").read_text())
    cfg = PipelineConfig.for_task("rope", quick=True)
    logs: list[str] = []
    pipe = Pipeline(cfg, quick_run, log=logs.append)
    try:
        result = pipe.run()
    finally:
        pipe.close()
    assert all("skipped" in line for line in logs if not line.startswith("reward_orders"))
    assert result.methods["sl"].curves == before["eval:sl"]["curves"]
    with pytest.raises(ValueError, match="other settings"):
        Pipeline(PipelineConfig.for_task("rope", quick=True, trials=3), quick_run)


def test_a_moved_run_folder_continues_from_its_own_files(quick_run, tmp_path):
    """stages.json records paths as the run wrote them; a run folder copied elsewhere (the original gone)
    still finds its models and evaluations in itself, and reruns only what was removed."""
    import shutil

    moved = tmp_path / "moved"
    shutil.copytree(quick_run, moved)
    stages = json.loads((moved / "stages.json").read_text())
    assert str(quick_run) in stages["eval:sl"]["final_points"]  # recorded where it was written
    del stages["eval:deformpam"]
    (moved / "stages.json").write_text(json.dumps(stages))
    hidden = quick_run.with_name("rope-hidden")
    quick_run.rename(hidden)  # nothing at the recorded paths any more
    try:
        logs: list[str] = []
        pipe = Pipeline(PipelineConfig.for_task("rope", quick=True), moved, log=logs.append)
        try:
            result = pipe.run()
        finally:
            pipe.close()
    finally:
        hidden.rename(quick_run)
    rerun = [line for line in logs if "skipped" not in line]
    assert any(r.startswith("eval:deformpam:") for r in rerun), logs
    assert not any(r.startswith(("train_", "stage")) for r in rerun), logs
    after = json.loads((moved / "stages.json").read_text())
    assert str(moved) in after["eval:deformpam"]["final_points"]
    assert result.methods["sl"].curves == stages["eval:sl"]["curves"]


def test_curves_hold_the_last_value_when_a_step_executes_nothing(tmp_path):
    from console.runtime.headless import run_headless

    store = open_store(tmp_path / "s")
    try:
        rep = run_headless("rope", "guided", store, steps=2, seed=1)
        object.__setattr__(rep.trials[0][1], "metrics", None)
        curves = curves_of(rep, store)
        assert len(curves[0]) == 3 and curves[0][2] == curves[0][1]
    finally:
        store.close()


def test_summary_statistics_and_claims_from_known_numbers():
    m, h = mean_ci([1.0, 2.0, 3.0])
    assert m == pytest.approx(2.0) and h == pytest.approx(1.96 * 1.0 / np.sqrt(3))
    assert mean_ci([5.0]) == (5.0, 0.0)

    from console.experiments.pipeline import MethodResult, PipelineResult

    def res(name, finals, steps):
        curves = [[{"iou": 0.1, "coverage": 0.1, "emd": 0.1}, {"iou": f, "coverage": f, "emd": 0.1}] for f in finals]
        return MethodResult(name, "s", curves, ["x"] * len(finals), steps, [np.zeros((1, 3))] * len(finals))

    cfg = PipelineConfig.for_task("rope", quick=True)
    methods = {"sl": res("sl", [0.2, 0.6], [None, 2]), "deformpam": res("deformpam", [0.7, 0.75], [1, 2]),
               "sl+sl": res("sl+sl", [0.3, 0.5], [None, None]),
               "dpo+implicit-ras": res("dpo+implicit-ras", [0.8, 0.8], [1, 1])}
    result = PipelineResult(cfg, None, {}, methods, {"deformpam": {1: [0.2], 4: [0.5]}, "random": {1: [0.3], 4: [0.3]}})
    table = summary_table(result)
    assert table["sl"]["success_rate"] == 0.5 and table["deformpam"]["steps_to_success"][0] == 1.5
    claims = {c["claim"]: c["agrees"] for c in check_claims(result, table)}
    assert claims == {1: True, 2: True, 3: False, 5: True}
    # claim 1 states the paired difference: trial i of both methods started from the same seed
    # differences 0.5 and 0.15: mean 0.325, t(0.975, 1) = 12.706 times std/√2 = 0.175
    assert "paired by seed (2 trials) deformpam − sl +0.325 ± 2.224, an interval that includes zero" in \
        check_claims(result, table)[0]["measured"]
    # claim 2 states both paired differences: SL+SL over SL (0.1, -0.1) and DeformPAM over SL+SL (0.4, 0.25)
    measured2 = check_claims(result, table)[1]["measured"]
    assert "sl+sl − sl +0.000 ± 1.271, an interval that includes zero" in measured2
    assert "deformpam − sl+sl +0.325 ± 0.953, an interval that includes zero" in measured2
    methods["deformpam"] = res("deformpam", [0.4, 1.0], [1, 2])  # better mean, larger spread
    assert check_claims(result, summary_table(result))[0]["agrees"] == "partly"


def test_paired_interval_of_two_evaluations():
    from console.experiments.stats import paired_ci

    d, half, n = paired_ci([0.5, 0.6, 0.7, 0.8], [0.4, 0.45, 0.6, 0.65])  # differences .1 .15 .1 .15
    assert (d, n) == (pytest.approx(0.125), 4)
    assert half == pytest.approx(3.182446 * np.std([0.1, 0.15, 0.1, 0.15], ddof=1) / 2, rel=1e-5)
    assert paired_ci([0.5, float("nan"), 0.7], [0.4, 0.2, 0.6])[2] == 2  # a pair with a missing value is left out
    assert np.isnan(paired_ci([0.5], [0.4])[1])


def test_settings_match_ignores_fields_a_stored_run_predates_only_at_their_defaults():
    from console.experiments.pipeline import same_settings

    cfg = PipelineConfig.for_task("rope", quick=True)
    stored = cfg.to_dict()
    assert same_settings(stored, cfg)
    del stored["sl_sl_epochs"]  # a run recorded before the field existed
    assert same_settings(stored, cfg)
    assert not same_settings(stored, PipelineConfig.for_task("rope", quick=True, sl_sl_epochs=3))
    assert not same_settings(cfg.to_dict() | {"trials": 3}, cfg)
    assert not same_settings(cfg.to_dict() | {"unknown": 1}, cfg)
    # how many lookahead workers stage 1 used changes no record: a rerun may use another count
    assert same_settings(stored | {"stage1_workers": 2}, cfg)
    # evaluating more methods or N values extends a run
    assert same_settings(PipelineConfig.for_task("rope", quick=True, methods=("sl",), sweep_ns=()).to_dict(), cfg)


def test_report_only_reports_finished_stages_and_runs_nothing(quick_run, tmp_path, capsys):
    import shutil

    part = tmp_path / "part"
    shutil.copytree(quick_run, part)
    stages = json.loads((part / "stages.json").read_text())
    for key in [k for k in stages if k.startswith(("eval:sl+sl", "train_sl_sl", "sweep:random"))]:
        del stages[key]
    (part / "stages.json").write_text(json.dumps(stages))
    assert main(["bench", "pipeline", "--task", "rope", "--quick", "--out", str(part), "--report-only", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert "sl+sl" not in report["methods"] and "deformpam" in report["methods"]
    assert json.loads((part / "stages.json").read_text()) == stages  # nothing run, nothing recorded
    assert main(["bench", "pipeline", "--task", "rope", "--quick", "--out", str(tmp_path / "empty"),
                 "--report-only"]) == 2
    assert "nothing to report" in capsys.readouterr().err


def test_the_report_names_the_command_that_makes_the_configuration():
    assert PipelineConfig.for_task("rope", quick=True).command() == "deformpam experiment --task rope --quick"
    cfg = PipelineConfig.for_task("granular", scale=0.5, methods=("sl",), trials=5, device="cpu")
    assert cfg.command("runs/x") == ("deformpam experiment --task granular --scale 0.5 --trials 5 --methods sl "
                                     "--out runs/x")
    assert PipelineConfig.for_task("tshirt", sweep_ns=(), device="cpu").command() == \
        "deformpam experiment --task tshirt --no-sweep"
    more = PipelineConfig.for_task("rope", stage2_states=300, device="cpu")
    assert more.command() == "deformpam experiment --task rope --stage2-states 300"
    assert (more.stage1_states, more.stage2_states) == (200, 300)


def test_the_stage_sizes_can_be_given_and_the_command_remakes_them():
    import shlex

    from console.cli import build_parser
    from console.experiments.command import config_from_args

    args = build_parser().parse_args(["experiment", "--task", "rope", "--device", "cpu", "--stage1-states", "150",
                                      "--stage2-states", "300"])
    cfg = config_from_args(args)
    assert (cfg.stage1_states, cfg.stage2_states) == (150, 300)
    again = config_from_args(build_parser().parse_args(shlex.split(cfg.command())[1:] + ["--device", "cpu"]))
    assert (again.stage1_states, again.stage2_states) == (150, 300)
    mix = config_from_args(build_parser().parse_args(["experiment", "--task", "rope", "--device", "cpu",
                                                      "--stage1-execute", "mixture"]))
    assert mix.stage1_execute == "mixture" and cfg.stage1_execute == "a0"
    assert mix.command() == "deformpam experiment --task rope --stage1-execute mixture"
    one = config_from_args(build_parser().parse_args(["experiment", "--task", "rope", "--device", "cpu",
                                                      "--stage1-workers", "1"]))
    assert one.stage1_workers == 1 and cfg.stage1_workers is None
    assert one.command() == "deformpam experiment --task rope --stage1-workers 1"
    scratch = config_from_args(build_parser().parse_args(["experiment", "--task", "granular", "--device", "cpu",
                                                          "--sl-sl-from-scratch"]))
    assert not scratch.sl_sl_warm_start and cfg.sl_sl_warm_start
    assert scratch.command() == "deformpam experiment --task granular --sl-sl-from-scratch"
    with pytest.raises(UsageError, match="stage1_workers must be at least 1"):
        PipelineConfig.for_task("rope", device="cpu", stage1_workers=0)


def test_an_sl_only_study_collects_no_stage_2(tmp_path, capsys):
    out = tmp_path / "sl-only"
    assert main(["bench", "pipeline", "--task", "tshirt", "--quick", "--methods", "sl", "--no-sweep", "--out", str(out),
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert list(report["methods"]) == ["sl"] and report["claims"] == []
    stages = json.loads((out / "stages.json").read_text())
    assert set(stages) == {"stage1_collect", "train_sl", "eval:sl"}


def test_the_heatmap_head_and_its_stage_2_run_beside_sl(tmp_path, capsys):
    """Extra methods, asked for by name: the head trained on the same stage-1 session, its own stage 2
    ranked on its own proposals (the diffusion SL's stage 2 is not needed), evaluated on the same seeds."""
    out = tmp_path / "rope"
    assert main(["experiment", "--task", "rope", "--quick", "--methods", "sl,heatmap,heatmap-pam", "--no-sweep",
                 "--out", str(out), "--json"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert list(report["methods"]) == ["sl", "heatmap", "heatmap-pam"]
    stages = json.loads((out / "stages.json").read_text())
    assert {"train_heatmap", "eval:heatmap", "stage2_collect_heatmap", "train_heatmap_dpo",
            "eval:heatmap-pam"} <= set(stages) and "stage2_collect" not in stages
    assert (out / "heatmap" / "heatmap.json").is_file() and (out / "heatmap_dpo" / "heatmap.json").is_file()
    store = open_store(out / "sessions", create=False)
    try:
        info = store.get_session(stages["eval:heatmap"]["session"])
        assert info.policy["method"] == "heatmap" and set(info.policy) >= {"heatmap"}
        pam = store.get_session(stages["eval:heatmap-pam"]["session"])
        assert pam.policy["method"] == "heatmap-pam" and {"heatmap", "heatmap-dpo"} <= set(pam.policy)
        ranked = list(store.steps(stages["stage2_collect_heatmap"]["session"]))
        assert ranked and all(s.record.ranking is not None for s in ranked)
        assert all(s.record.rewards is not None for s in store.steps(pam.id))
    finally:
        store.close()
