import json
import subprocess
import sys

import pytest

from console.cli import build_parser, main
from tests.waiting import deadline


def test_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("demo", "sim", "bench", "sessions", "train"):
        assert cmd in out


@pytest.mark.parametrize("cmd", [["sim"], ["demo"], ["bench", "sim"], ["bench", "expert"], ["bench", "policy"],
                                 ["bench", "safety"], ["bench", "perf"], ["train", "sl"], ["train", "dpo"],
                                 ["train", "reward"], ["train", "heatmap"], ["train", "heatmap-dpo"]])
def test_each_command_has_help(cmd, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*cmd, "--help"])
    assert exc.value.code == 0
    assert "usage: deformpam" in capsys.readouterr().out


def test_unknown_task_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["sim", "--task", "dough"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_negative_steps_is_a_clear_error(capsys, tmp_path):
    assert main(["sim", "--task", "rope", "--steps", "-1", "--out", str(tmp_path)]) == 2
    assert "--steps must be >= 0" in capsys.readouterr().err


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "usage: deformpam" in capsys.readouterr().out


def test_sim_writes_pictures_and_metrics(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["sim", "--task", "rope", "--seed", "1", "--steps", "2", "--out", str(out)]) == 0
    data = json.loads((out / "metrics.json").read_text())
    assert [s["step"] for s in data["steps"]] == [0, 1, 2]
    assert {"iou", "coverage", "emd"} <= set(data["steps"][0])
    assert sorted(p.name for p in out.glob("step_*.png")) == ["step_000.png", "step_001.png", "step_002.png"]
    assert str(out) in capsys.readouterr().out


def test_bench_sim_json_shape():
    proc = subprocess.run(
        [sys.executable, "-m", "console.cli", "bench", "sim", "--json", "--steps", "1", "--seeds", "1"],
        capture_output=True, text=True, timeout=deadline(480),
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert set(data) == {"granular", "rope", "tshirt"}
    assert all(v["step_s"] > 0 for v in data.values())


def test_parser_has_entry_point_name():
    assert build_parser().prog == "deformpam"


def test_train_sl_on_a_store_without_states_says_so(tmp_path, capsys):
    from sessions import open_store

    open_store(tmp_path).close()
    rc = main(["train", "sl", "--task", "rope", "--data", str(tmp_path), "--out", str(tmp_path / "ck")])
    assert rc == 2
    assert "no annotated 'rope' states" in capsys.readouterr().err


def test_train_sl_on_a_missing_store_is_a_clear_error(tmp_path, capsys):
    rc = main(["train", "sl", "--task", "rope", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "ck")])
    assert rc == 2
    assert "nowhere" in capsys.readouterr().err


def test_bench_safety_json(capsys):
    assert main(["bench", "safety", "--repeats", "1", "--json"]) == 0
    data = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"check_ms", "check_planned_ms", "segment_ms"} <= set(data)
