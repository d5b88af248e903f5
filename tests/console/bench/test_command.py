"""``deformpam bench policy`` scoring keys and ``deformpam bench perf``: structure, not speed (no timed tests)."""

from __future__ import annotations

import contextlib
import io
import json
import math

import pytest

import console.bench.perf as perf
from console.cli import main
from policy.rewards import DEFAULT_DRAWS

#: Every figure of the performance summary (the one that needs a planning start may be left out, named).
PERF_FIGURES = {"sim_step", "propose", "score", "propose_score", "safety_check", "safety_check_planned", "segment",
                "session_record", "viewer_update", "viewer_delivered", "decision_latency"}
PHASES = {"capture", "segment", "propose", "score", "check"}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def positive(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def test_bench_policy_json_gains_the_scoring_keys(capsys):
    argv = ["bench", "policy", "--json", "--size", "tiny", "--task", "rope", "--skip-train", "--repeats", "1",
            "--unbatched-repeats", "1", "--threads", "1"]
    assert main(argv) == 0
    data = json.loads(capsys.readouterr().out)
    for key in ("propose_ms", "score_ms", "score_unbatched_ms", "decision_ms", "decision_shared_encoder_ms",
                "paper_propose_ms", "paper_score_ms", "paper_decision_ms"):
        assert positive(data[key]), key
    assert data["draws"] == DEFAULT_DRAWS and data["n"] == 8 and data["score_models"] == "untrained"
    assert data["paper_ddim_steps"] > data["ddim_steps"] and data["paper_draws"] > data["draws"]
    assert "train_states_per_s_parallel" not in data


def test_bench_policy_skips_what_it_is_told_to(capsys):
    assert main(["bench", "policy", "--json", "--size", "tiny", "--task", "rope", "--skip-train", "--skip-score",
                 "--repeats", "1", "--threads", "1"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert positive(data["propose_ms"]) and "score_ms" not in data and "paper_score_ms" not in data


@pytest.fixture(scope="module")
def perf_run():
    """One real ``bench perf --json`` at smoke sizes (tiny untrained models, 2 decisions, 1 sample a figure)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["bench", "perf", "--json", "--task", "rope", "--steps", "2", "--repeats", "1", "--size", "tiny",
                     "--threads", "1"]) == 0
    return json.loads(buf.getvalue())


def test_perf_json_structure_and_positive_medians(perf_run):
    data = perf_run
    assert data["benchmark"] == "perf" and data["task"] == "rope" and data["steps"] == 2
    figures = data["figures"]
    assert set(figures) | set(data["left_out"]) == PERF_FIGURES and not set(figures) & set(data["left_out"])
    assert {"sim_step", "propose", "score", "safety_check", "session_record", "viewer_update",
            "decision_latency"} <= set(figures)
    for name, f in [*figures.items(), *data["decision_phases"].items()]:
        assert positive(f["median"]) and f["unit"] == "ms" and f["n"] >= 1 and f["what"] and f["source"], name
    assert set(data["decision_phases"]) == PHASES
    counts = data["decision_counts"]
    assert figures["decision_latency"]["n"] == counts["steps"] == 2 == counts["plans"] + counts["no_plan"]
    # A decision contains its phases: the whole is at least the largest of them.
    assert figures["decision_latency"]["median"] >= max(f["median"] for f in data["decision_phases"].values())
    assert data["models"]["source"] == "untrained" and "untrained" in data["models"]["note"]
    assert data["models"]["sl"] != data["models"]["dpo"]
    # The paper's settings beside the defaults, timed in the same repeats (issue 16).
    paper, default = data["paper_settings"], data["default_settings"]
    assert (paper["ddim_steps"], paper["draws"]) == (100, 100) and default["ddim_steps"] < 100
    assert positive(paper["median"]) and positive(default["median"])
    assert data["paper_settings_ratio"] == pytest.approx(paper["median"] / default["median"])


def test_perf_table_says_the_models_are_untrained(perf_run, capsys, monkeypatch):
    # The table renders that run's result (gathering again would only repeat the measurement).
    monkeypatch.setattr(perf, "gather", lambda cfg, status=None: perf_run)
    assert main(["bench", "perf", "--steps", "2"]) == 0
    out = capsys.readouterr().out
    assert "performance summary" in out and "untrained" in out
    for name in ("sim_step", "decision_latency", "decision: capture", "viewer_update"):
        assert name in out, name


def test_perf_dpo_needs_its_sl_model(capsys, tmp_path):
    assert main(["bench", "perf", "--dpo", str(tmp_path)]) == 2
    assert "--dpo needs --policy" in capsys.readouterr().err


def test_perf_times_the_heatmap_heads_method_beside_the_papers_settings(capsys):
    # The shipped rope heatmap head and its DPO finetune decide on the cell; the diffusion figures (tiny,
    # untrained) are still measured, and the heatmap method's propose + score is timed in the same repeats.
    ck = "policy/checkpoints/rope"
    assert main(["bench", "perf", "--json", "--task", "rope", "--steps", "1", "--repeats", "1", "--size", "tiny",
                 "--threads", "1", "--method", "heatmap-pam", "--heatmap", f"{ck}/heatmap",
                 "--heatmap-dpo", f"{ck}/heatmap-dpo"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["method"] == "heatmap-pam"
    assert "method heatmap-pam" in data["figures"]["decision_latency"]["source"]
    assert data["decision_counts"]["steps"] == 1
    assert set(data["models"]["heatmap"]) == {"heatmap", "heatmap-dpo"}
    m = data["method_settings"]
    assert m["method"] == "heatmap-pam" and positive(m["median"])
    assert data["figures"]["method_propose_score"]["median"] == m["median"]
    assert data["method_paper_ratio"] == pytest.approx(data["paper_settings"]["median"] / m["median"])


@pytest.mark.parametrize(("args", "says"), [
    (["--method", "heatmap"], "--method heatmap needs --heatmap"),
    (["--method", "heatmap-pam", "--heatmap", "x"], "needs --heatmap-dpo"),
    (["--heatmap", "x"], "add --method heatmap"),
])
def test_perf_heatmap_methods_name_the_checkpoint_they_miss(args, says, capsys):
    assert main(["bench", "perf", *args]) == 2
    assert says in capsys.readouterr().err


@pytest.mark.parametrize("bench", ["sim", "expert", "policy", "safety", "perf", "cli"])
def test_every_bench_has_help_and_json(bench, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", bench, "--help"])
    assert exc.value.code == 0
    assert "--json" in capsys.readouterr().out


def test_bench_ceiling_json_compares_a0_with_the_mixture(capsys):
    assert main(["bench", "ceiling", "--json", "--task", "tshirt", "--seeds", "2", "-k", "3"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["task"] == "tshirt" and data["seeds"] == 2 and data["expert"] == "vetted"
    for rule in ("a0", "mixture"):
        r = data[rule]
        assert 0.0 <= r["final"] <= 1.0 and 0.0 <= r["success"] <= 1.0 and len(r["finals"]) == 2
        assert r["final_ci95"] >= 0.0
    assert data["a0"]["labels_per_step"] == 1.0 and data["mixture"]["labels_per_step"] >= 1.0
    assert data["mixture_over_a0"] == pytest.approx(data["mixture"]["final"] / data["a0"]["final"])


def test_bench_ceiling_refuses_unknown_rules(capsys):
    assert main(["bench", "ceiling", "--json", "--task", "rope", "--seeds", "2", "--rules", "a0,best"]) == 2
    assert "unknown rule(s) ['best']" in capsys.readouterr().err


def test_bench_fit_json_reports_fidelity_and_the_oracle(capsys, tmp_path):
    out = tmp_path / "fit"
    assert main(["bench", "fit", "--json", "--task", "rope", "--states", "2", "--model", "tiny", "--epochs", "4",
                 "--samples", "4", "--eval-every", "2", "--out", str(out)]) == 0
    data = json.loads(capsys.readouterr().out)
    assert {"task", "states", "epochs", "within_2cm", "median_cm", "oracle_median_cm"} <= set(data)
    assert data["task"] == "rope" and data["states"] == 2 and data["epochs"] == 4
    assert 0.0 <= data["within_2cm"] <= 1.0 and data["median_cm"] > 0
    assert data["oracle_median_cm"] < 0.5  # the sampler itself keeps sub-centimetre precision
    assert [c["epoch"] for c in data["curve"]] == [2, 4]
    assert (out / "fit.png").stat().st_size > 0 and (out / "policy.json").exists()
