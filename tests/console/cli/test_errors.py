"""The CLI's error boundary: a project error (``hardware.errors.DeformpamError``) is one clean line and
exit code 2; anything else is a bug and keeps its traceback."""

import pytest

from console.cli import main, sim
from hardware.errors import CameraTimeoutError, ConfigError, DeformpamError, UsageError
from policy.checkpoint_io import CheckpointError
from sessions.errors import UnknownSessionError


def _raising(exc: BaseException):
    def command(args):
        raise exc

    return command


@pytest.mark.parametrize("exc", [
    UsageError("--states must be at least 1"),
    ConfigError("unknown task 'dough'"),
    CheckpointError("ck/policy.json is corrupt"),
    CameraTimeoutError("no frame within 2 s"),  # a RuntimeError as well: caught as a project error
    UnknownSessionError("no session 'nope'"),  # a KeyError as well: not quoted
], ids=lambda e: type(e).__name__)
def test_a_project_error_is_one_clean_line_and_exit_2(monkeypatch, capsys, exc):
    monkeypatch.setattr(sim, "run", _raising(exc))
    assert main(["sim", "--task", "rope"]) == 2
    captured = capsys.readouterr()
    assert captured.err == f"deformpam sim: error: {exc.args[0]}\n"
    assert captured.out == ""


@pytest.mark.parametrize("exc", [ValueError("a bug's message"), KeyError("x"), RuntimeError("boom"),
                                 ZeroDivisionError()], ids=lambda e: type(e).__name__)
def test_an_unexpected_exception_is_not_swallowed(monkeypatch, capsys, exc):
    monkeypatch.setattr(sim, "run", _raising(exc))
    with pytest.raises(type(exc)) as info:
        main(["sim", "--task", "rope"])
    assert info.value is exc
    assert "error:" not in capsys.readouterr().err


def test_keyboard_interrupt_exits_130(monkeypatch, capsys):
    monkeypatch.setattr(sim, "run", _raising(KeyboardInterrupt()))
    assert main(["sim", "--task", "rope"]) == 130
    assert capsys.readouterr().err == "interrupted\n"


@pytest.mark.parametrize("argv, message", [
    (["sim", "--task", "rope", "--steps", "-1"], "--steps must be >= 0, got -1"),
    (["bench", "ceiling", "--task", "rope", "--seeds", "1"], "--seeds must be at least 2"),
    (["bench", "ceiling", "--task", "rope", "--rules", "nope"], "--rules: unknown rule(s) ['nope']"),
    (["run", "--headless", "--task", "rope", "--mode", "guided", "--trials", "0"], "--trials must be >= 1, got 0"),
    (["run", "--headless", "--task", "rope", "--mode", "autonomous"], "--mode autonomous needs --policy CKPT"),
    (["bench", "fit", "--task", "rope", "--threads", "0"], "--threads must be at least 1, got 0"),
], ids=lambda v: "-".join(v) if isinstance(v, list) else None)
def test_bad_options_are_usage_errors_with_a_clean_message(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.chdir(tmp_path)  # nothing a refused command might write lands in the checkout
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"deformpam {argv[0]}: error: ") and message in err and "Traceback" not in err


def test_the_usage_and_config_errors_are_value_errors():
    """Callers that catch ``ValueError`` (the app, the viewer, older scripts) still catch them."""
    for cls in (UsageError, ConfigError):
        assert issubclass(cls, DeformpamError) and issubclass(cls, ValueError)
