"""``requirements.lock``: the exact versions the bootstrap installs (issue 15, a locked install)."""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;#]+)$")


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def locked() -> dict[str, str]:
    pins: dict[str, str] = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        m = PIN.match(line.strip())
        assert m, f"requirements.lock: not an exact pin: {line!r}"
        name = canonical(m.group(1))
        assert name not in pins, f"requirements.lock pins {name} twice"
        pins[name] = m.group(2)
    return pins


def installed_extras(script: str) -> list[str]:
    """The extras a script installs: its ``EXTRAS=a,b`` line."""
    found = re.findall(r"^EXTRAS=([A-Za-z0-9_,-]+)", (ROOT / "scripts" / script).read_text(), re.MULTILINE)
    assert len(found) == 1, f"scripts/{script} should set EXTRAS once, found {found}"
    return found[0].split(",")


def project_pins() -> dict[str, str]:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(meta["dependencies"])
    for extra in installed_extras("bootstrap.sh"):
        reqs += meta["optional-dependencies"][extra]
    out = {}
    for req in reqs:
        m = PIN.match(req.replace(" ", ""))
        if m:
            out[canonical(m.group(1))] = m.group(2)
    return out


def test_every_direct_pin_is_locked_at_the_same_version():
    lock = locked()
    for name, version in project_pins().items():
        assert lock.get(name) == version, f"pyproject pins {name}=={version}, requirements.lock has {lock.get(name)}"
    assert lock["torch"] == "2.13.0"  # the CPU wheel on the machine; any other spec downloads gigabytes


def test_the_bootstrap_installs_the_extras_the_lock_was_made_from():
    """bootstrap.sh installs and lock.sh pins the same extras: the test tools and pyrealsense2, whose
    software device the RealSense tests drive (tests/hardware/drivers/test_realsense.py)."""
    assert installed_extras("bootstrap.sh") == installed_extras("lock.sh")
    assert {"test", "realsense"} <= set(installed_extras("bootstrap.sh"))
    assert "pyrealsense2" in locked()


def test_the_environment_has_the_locked_versions():
    """What the bootstrap installed is what the lock says (a package the lock does not know, e.g. a
    developer's extra, is not this test's business)."""
    lock = locked()
    wrong = {}
    for dist in metadata.distributions():
        name = canonical(dist.metadata["Name"])
        if name in lock and dist.version.split("+")[0] != lock[name]:
            wrong[name] = (dist.version, lock[name])
    assert not wrong, f"installed (version, locked): {wrong}; run `bash scripts/bootstrap.sh` (or `make lock`)"
    have = {canonical(d.metadata["Name"]) for d in metadata.distributions()}
    missing = sorted(set(lock) - have)
    assert not missing, f"locked but not installed: {missing}; run `bash scripts/bootstrap.sh`"
