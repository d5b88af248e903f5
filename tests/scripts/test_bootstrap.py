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
