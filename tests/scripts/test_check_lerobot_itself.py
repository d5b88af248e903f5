"""``scripts/check_lerobot_itself.sh``: its refusals, which come before any venv is built. The check itself
(a venv of about 1.5 GB with lerobot) is run by hand: docs/BENCHMARKS.md "LeRobot loads the export"."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "check_lerobot_itself.sh"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def run(tmp_path: Path, *args: str, **env: str) -> subprocess.CompletedProcess:
    tmp = tmp_path / "tmp"
    tmp.mkdir(exist_ok=True)
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "DEFORMPAM_PY": sys.executable, "TMPDIR": str(tmp), **env})


def test_without_a_package_index_it_refuses_before_building_anything(tmp_path):
    wheels = tmp_path / "no-wheels"
    wheels.mkdir()
    out = run(tmp_path, PIP_NO_INDEX="1", PIP_FIND_LINKS=str(wheels))
    assert out.returncode == 2, out.stdout + out.stderr
    assert "REFUSED: cannot fetch lerobot==0.4.4 from the package index (offline?)" in out.stderr
    assert "PIP_NO_INDEX=1 PIP_FIND_LINKS=DIR" in out.stderr
    assert list((tmp_path / "tmp").iterdir()) == []  # its temporary folder is gone


def test_a_folder_that_is_no_lerobot_export_is_refused(tmp_path):
    out = run(tmp_path, str(tmp_path))
    assert out.returncode == 64
    assert "has no meta/info.json: not a LeRobot export" in out.stderr
