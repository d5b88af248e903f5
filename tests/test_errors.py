"""Every error class the project defines derives from the one root, ``hardware.errors.DeformpamError``
(docs/decisions/0077-one-root-error.md), so the CLI can tell a refusal from a bug.

The classes are found in the source (every ``class`` statement of the four packages whose base is an
exception), then imported and checked, so a new error class cannot be forgotten."""

import ast
import builtins
import importlib
from pathlib import Path

import pytest

from hardware.errors import ConfigError, DeformpamError, UsageError

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hardware", "policy", "sessions", "console")
BUILTIN_EXCEPTIONS = {n for n, v in vars(builtins).items() if isinstance(v, type) and issubclass(v, BaseException)}
#: Exceptions that are control flow inside one module, never a refusal a person reads (a traceback if one escapes).
NOT_ERRORS = {"console.experiments.pipeline.NotFinished"}


def _base_name(node: ast.expr) -> str:
    return node.attr if isinstance(node, ast.Attribute) else getattr(node, "id", "")


def _exception_classes() -> list[tuple[str, str]]:
    """(module, class) of every class whose base looks like an exception (a built-in one, or a name ending
    in Error / Exception / Refusal)."""
    found = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            tree = ast.parse(path.read_text(), str(path))
            module = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            for node in ast.walk(tree):
                if isinstance(node, ast.ClassDef) and any(
                        (b := _base_name(base)) in BUILTIN_EXCEPTIONS or b.endswith(("Error", "Exception", "Refusal"))
                        for base in node.bases):
                    found.append((module, node.name))
    return found


CLASSES = _exception_classes()


def test_the_walk_finds_the_known_errors():
    names = {c for _, c in CLASSES}
    assert {"CheckpointError", "PreferenceError", "SegmentationError", "InvalidRecordError", "CellConfigError",
            "CameraTimeoutError", "MissingDriverError", "Refusal", "SessionStoreError", "UnknownSessionError"} <= names


@pytest.mark.parametrize("module, name", CLASSES, ids=[f"{m}.{c}" for m, c in CLASSES])
def test_every_project_error_derives_from_the_root(module, name):
    cls = getattr(importlib.import_module(module), name)
    assert issubclass(cls, BaseException)
    if name.startswith("_") or f"{module}.{name}" in NOT_ERRORS:
        assert not issubclass(cls, DeformpamError), f"{module}.{name} is control flow, not a refusal"
        return
    assert issubclass(cls, DeformpamError), f"{module}.{name} does not derive from hardware.errors.DeformpamError"


def test_the_errors_keep_their_builtin_bases():
    """``except ValueError`` / ``except RuntimeError`` callers written before the root still catch them."""
    from console.judgement import Refusal
    from hardware import errors as hw
    from policy.checkpoint_io import CheckpointError
    from policy.pairs import PreferenceError
    from sessions import errors as st

    for cls in (UsageError, ConfigError, hw.InvalidActionError, hw.InvalidCloudError, hw.CellConfigError,
                hw.SegmentationError, hw.EmptyFrameError, CheckpointError, PreferenceError, Refusal,
                st.SessionStoreError, st.InvalidRecordError, st.ExportFormatError):
        assert issubclass(cls, ValueError), cls
    for cls in (hw.DeviceNotConnectedError, hw.CameraTimeoutError, hw.UnsafePlanError, hw.InvalidJointStateError):
        assert issubclass(cls, RuntimeError), cls
    assert issubclass(hw.MissingDriverError, ImportError)
    assert issubclass(st.UnknownSessionError, KeyError)
    assert str(st.UnknownSessionError("no session 'x'")) == "no session 'x'"  # not quoted as a KeyError's
