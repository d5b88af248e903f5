"""The sessions benchmark runs end to end at tiny sizes and reports every figure it documents."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "sessions_record.py"


def test_benchmark_reports_record_and_dataset_figures(capsys, tmp_path):
    spec = importlib.util.spec_from_file_location("sessions_record_bench", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--record-steps", "4", "--dataset-steps", "6", "--per-trial", "4", "--points", "500",
                     "--root", str(tmp_path / "b"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["record_steps"] == 4 and out["dataset_steps"] == 6 and out["points"] == 500
    for k in ("record_step_ms", "record_step_p90_ms", "build_sl_s", "build_preference_s", "blob_kb_per_step"):
        assert out[k] > 0
