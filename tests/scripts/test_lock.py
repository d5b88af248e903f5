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


def project_pins() -> dict[str, str]:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(meta["dependencies"]) + list(meta["optional-dependencies"]["test"])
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
