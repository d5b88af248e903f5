"""Which code wrote a file: one identity, recorded by checkpoints and sessions alike (no git needed).

``code_version()`` is the installed package's version; ``code_version(sources=...)`` adds a digest
of named source files, for files whose meaning depends on that code (a policy checkpoint hashes the
modules that define the model and its training). Two recorded forms exist, and ``CodeVersion.from_json``
reads both:

- a session (``sessions.code_version``, the ``meta`` table, exports) records the plain version string,
  e.g. ``"0.1.0"`` (``"unknown"`` from a checkout that is not installed);
- a checkpoint (``policy.json``, ``reward.json``) records ``{"package": "0.1.0",
  "policy_sources_sha256": "<16 hex>"}``.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from hashlib import sha256
from importlib import metadata
from pathlib import Path
from typing import Any

PACKAGE = "deformpam"
UNKNOWN = "unknown"


def package_version() -> str:
    """The installed deformpam version, or ``"unknown"`` in a bare checkout."""
    try:
        return metadata.version(PACKAGE)
    except metadata.PackageNotFoundError:
        return UNKNOWN


def sources_sha256(files: Iterable[str | os.PathLike]) -> str:
    """First 16 hex of the sha256 over the files (name, then bytes), in the order of their names."""
    h = sha256()
    for f in sorted((Path(f) for f in files), key=lambda p: p.name):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class CodeVersion:
    """The identity of the code that wrote a file.

    package: the installed package version (``"unknown"`` when not installed).
    sources / sources_sha256: which source set was hashed (e.g. ``"policy"``) and its digest
        (``sources_sha256``); both None when only the version is recorded.
    """

    package: str
    sources: str | None = None
    sources_sha256: str | None = None

    def __str__(self) -> str:
        return self.package if self.sources is None else f"{self.package} ({self.sources} {self.sources_sha256})"

    def to_json(self) -> str | dict[str, str]:
        """The recorded form: the version string alone, or the checkpoint table when sources were hashed."""
        if self.sources is None:
            return self.package
        return {"package": self.package, f"{self.sources}_sources_sha256": str(self.sources_sha256)}

    @classmethod
    def from_json(cls, value: Any) -> CodeVersion:
        """Read either recorded form (a session's string, a checkpoint's table); anything else is an error."""
        if isinstance(value, str):
            return cls(value)
        if isinstance(value, dict) and isinstance(value.get("package"), str):
            digests = [(k[: -len("_sources_sha256")], v) for k, v in value.items() if k.endswith("_sources_sha256")]
            if len(digests) == 1 and isinstance(digests[0][1], str):
                return cls(value["package"], *digests[0])
            if not digests:
                return cls(value["package"])
        raise ValueError(f"not a recorded code version: {value!r}")


def code_version(sources: tuple[str, Iterable[str | os.PathLike]] | None = None) -> CodeVersion:
    """The running code's identity; ``sources`` = (name, files) adds the digest of those files."""
    if sources is None:
        return CodeVersion(package_version())
    name, files = sources
    return CodeVersion(package_version(), name, sources_sha256(files))
