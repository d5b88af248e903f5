"""``scripts/bootstrap.sh``: its libusb detection, run in bash against a stand-in ``ldconfig``."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "bootstrap.sh"
LIBUSB = "\tlibusb-1.0.so.0 (libc6,x86-64) => /lib/x86_64-linux-gnu/libusb-1.0.so.0"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def fake_ldconfig(folder: Path, first: str | None, filler_lines: int = 40000) -> Path:
    """An ``ldconfig`` that lists ``first`` and then far more than a pipe buffer (64 KiB) of other
    libraries, so a reader that stops at the first match always leaves it writing into a closed pipe."""
    folder.mkdir(parents=True, exist_ok=True)
    exe = folder / "ldconfig"
    head = f"echo '{first}'\n" if first else ""
    exe.write_text("#!/usr/bin/env bash\n" + head
                   + f"yes $'\\tlibfiller.so.1 (libc6,x86-64) => /usr/lib/libfiller.so.1' | head -n {filler_lines}\n")
    exe.chmod(0o755)
    return folder


def have_libusb(bin_dir: Path, times: int = 1) -> list[bool]:
    """Source the script (functions only) under its own ``set -euo pipefail`` and ask ``times`` times."""
    loop = f'source "{SCRIPT}"; for i in $(seq {times}); do if have_libusb; then echo yes; else echo no; fi; done'
    out = subprocess.run(["bash", "-c", loop], capture_output=True, text=True, timeout=60,
                         env={"PATH": f"{bin_dir}:/usr/bin:/bin", "LC_ALL": "C"})
    assert out.returncode == 0, out.stderr
    return [w == "yes" for w in out.stdout.split()]


def test_libusb_is_found_although_ldconfig_keeps_writing_after_the_match(tmp_path):
    # With `ldconfig -p | grep -q` under pipefail this listing read as "missing" every time.
    assert have_libusb(fake_ldconfig(tmp_path / "bin", LIBUSB), times=20) == [True] * 20


def test_a_missing_libusb_or_ldconfig_reads_as_missing(tmp_path):
    assert have_libusb(fake_ldconfig(tmp_path / "bin", None)) == [False]
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "ldconfig").write_text("#!/usr/bin/env bash\nexit 1\n")
    (broken / "ldconfig").chmod(0o755)
    assert have_libusb(broken) == [False]


def test_sourcing_the_script_only_defines_its_functions(tmp_path):
    out = subprocess.run(["bash", "-c", f'source "{SCRIPT}"; pwd; type -t have_libusb'], capture_output=True,
                         text=True, timeout=60, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [str(tmp_path), "function"]  # no cd, no install


PIP_OUTPUT = """Obtaining file:///work/deformpam
  Installing build dependencies: started
Collecting torch==2.13.0 (from deformpam==0.1.0)
  Downloading torch-2.13.0-cp311-none-linux_x86_64.whl (190.1 MB)
     ━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━━ 190.1/190.1 MB 50.0 MB/s eta 0:00:00
Collecting open3d==0.20.0 (from deformpam==0.1.0)
  Using cached open3d-0.20.0-cp311-cp311-manylinux_2_31_x86_64.whl (900 MB)
Building wheels for collected packages: deformpam
  Building editable for deformpam (pyproject.toml): started
Installing collected packages: torch, open3d, deformpam
Successfully installed deformpam-0.1.0 open3d-0.20.0 torch-2.13.0"""


def pip_condensed(tmp_path: Path, rc: int) -> tuple[subprocess.CompletedProcess, Path]:
    """Source the script and run its pip filter on a stand-in pip that prints pip's usual lines and
    exits with ``rc``, under the script's own ``set -euo pipefail``."""
    fake = tmp_path / "pip"
    fake.write_text(f"#!/usr/bin/env bash\ncat <<'OUT'\n{PIP_OUTPUT}\nOUT\necho 'a warning' >&2\nexit {rc}\n")
    fake.chmod(0o755)
    log = tmp_path / "pip.log"
    cmd = f'source "{SCRIPT}"; if pip_condensed "{log}" "{fake}" install x; then echo "rc 0"; else echo "rc $?"; fi'
    return subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=60), log


def test_pip_output_is_condensed_to_one_line_a_package_and_the_whole_log_is_kept(tmp_path):
    out, log = pip_condensed(tmp_path, 0)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [
        "bootstrap:     1 torch==2.13.0 (from deformpam==0.1.0)",
        "bootstrap:     2 open3d==0.20.0 (from deformpam==0.1.0)",
        "bootstrap: Building editable for deformpam",
        "bootstrap: installing 3 packages (unpacking torch and open3d takes the longest)",
        "bootstrap: installed 3 packages",
        "rc 0",
    ]
    assert log.read_text() == PIP_OUTPUT + "\na warning\n"  # stderr too, for a failure's report


@pytest.mark.parametrize("rc", [1, 3])
def test_a_failing_pip_is_a_failure_although_the_filter_succeeds(tmp_path, rc):
    out, log = pip_condensed(tmp_path, rc)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines()[-1] == f"rc {rc}"
    assert "Successfully installed" in log.read_text()
