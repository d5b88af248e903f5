"""``deformpam sessions``: list, show, stats, export, import through the real CLI entry point."""

from __future__ import annotations

import json

import pytest

from console.cli import main
from hardware.metrics import Metrics
from sessions import SQLiteSessionStore, StepKey
from sessions.synthetic import synthetic_step


@pytest.fixture
def root(tmp_path):
    """A store with a rope session (2 trials x 3 steps, one step missing its labels) and a granular one."""
    r = tmp_path / "store"
    with SQLiteSessionStore(r) as s:
        a = s.create_session("rope", "ranking", "alice", session_id="rope-a", created=1_700_000_000.0)
        for t in range(2):
            s.start_trial(a.id, seed=10 + t, initial_metrics=Metrics(0.1, 0.2, 0.05))
            for i in range(3):
                s.record_step(a.id, synthetic_step("rope", t, i, n_points=100, with_annotations=(t, i) != (1, 2),
                                                   metrics=Metrics(0.2 + 0.1 * i, 0.3, 0.04)))
            s.end_trial(a.id, t, "success" if t else "max_steps")
        g = s.create_session("granular", "guided", "bob", session_id="pile-b", created=1_800_000_000.0)
        s.start_trial(g.id)
        s.record_step(g.id, synthetic_step("granular", 0, 0, n_points=100))
    return r


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_list_json_and_table(root, capsys):
    code, out, _ = run(capsys, "sessions", "--sessions", str(root), "list", "--json")
    assert code == 0
    rows = json.loads(out)
    assert [(r["id"], r["task"], r["trials"], r["steps"]) for r in rows] == [("rope-a", "rope", 2, 6), ("pile-b", "granular", 1, 1)]
    code, out, _ = run(capsys, "sessions", "list", "--sessions", str(root), "--task", "granular")
    assert code == 0 and "pile-b" in out and "rope-a" not in out


def test_list_by_date_and_operator(root, capsys):
    _, out, _ = run(capsys, "sessions", "list", "--sessions", str(root), "--since", "2025-01-01", "--json")
    assert [r["id"] for r in json.loads(out)] == ["pile-b"]
    _, out, _ = run(capsys, "sessions", "list", "--sessions", str(root), "--operator", "alice", "--json")
    assert [r["id"] for r in json.loads(out)] == ["rope-a"]


def test_the_environment_names_the_root(root, capsys, monkeypatch):
    monkeypatch.setenv("DEFORMPAM_SESSIONS", str(root))
    _, out, _ = run(capsys, "sessions", "list", "--json")
    assert len(json.loads(out)) == 2


def test_list_of_an_empty_root_says_so(tmp_path, capsys):
    code, out, _ = run(capsys, "sessions", "list", "--sessions", str(tmp_path / "none"))
    assert code == 0 and "no sessions" in out
    assert not (tmp_path / "none").exists()


def test_show_reports_decisions_coverage_and_trial_metrics(root, capsys):
    code, out, _ = run(capsys, "sessions", "show", "rope", "--sessions", str(root), "--json")
    assert code == 0
    d = json.loads(out)
    assert d["id"] == "rope-a" and d["steps"] == 6 and d["decisions"]["selected"] == 6
    assert d["coverage"] == {"states": 6, "with_a0": 5, "with_auxiliary": 5, "auxiliary_actions": 45, "with_ranking": 5}
    assert [(t["trial"], t["seed"], t["steps"], t["outcome"]) for t in d["trials"]] == [(0, 10, 3, "max_steps"), (1, 11, 3, "success")]
    assert d["trials"][1]["final_metrics"]["iou"] == pytest.approx(0.4)
    assert d["trials"][0]["initial_metrics"]["iou"] == pytest.approx(0.1)
    assert len(d["step_records"]) == 6 and d["step_records"][5]["ranked"] is None
    code, out, _ = run(capsys, "sessions", "--sessions", str(root), "show", "rope-a", "--trial", "1")
    assert code == 0 and "annotation coverage" in out and "decisions" in out and "success" in out


def test_show_reports_a_missing_blob_and_fails(root, capsys):
    with SQLiteSessionStore(root) as s:
        st = s.read_step(StepKey("rope-a", 0, 1), load_observation=False)
        (root / st.blob).unlink()
    code, out, _ = run(capsys, "sessions", "show", "rope-a", "--sessions", str(root), "--check-blobs", "--json")
    assert code == 1
    assert "rope-a trial 0 step 1: observation blob is missing" in json.loads(out)["problems"][0]


def test_show_errors_are_clear(root, tmp_path, capsys):
    code, _, err = run(capsys, "sessions", "show", "nope", "--sessions", str(root))
    assert code == 2 and "no session 'nope'" in err
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "sessions.db").write_bytes(b"not a database at all" * 100)
    code, _, err = run(capsys, "sessions", "show", "x", "--sessions", str(tmp_path / "bad"))
    assert code == 2 and "is not a readable deformpam session store" in err


def test_stats_totals_per_task(root, capsys):
    code, out, _ = run(capsys, "sessions", "stats", "--sessions", str(root), "--json")
    assert code == 0
    by_task = {r["task"]: r for r in json.loads(out)}
    assert by_task["rope"]["steps"] == 6 and by_task["rope"]["successes"] == 1 and by_task["granular"]["trials"] == 1
    assert by_task["rope"]["coverage"]["with_ranking"] == 5
    code, out, _ = run(capsys, "sessions", "stats", "--sessions", str(root))
    assert code == 0 and "granular" in out


def test_export_then_import_through_the_cli(root, tmp_path, capsys):
    code, out, _ = run(capsys, "sessions", "export", "rope-a", str(tmp_path / "exp"), "--sessions", str(root), "--json")
    assert code == 0 and json.loads(out)["steps"] == 6
    other = tmp_path / "other"
    code, out, _ = run(capsys, "sessions", "import", str(tmp_path / "exp"), "--sessions", str(other), "--json")
    assert code == 0 and json.loads(out)["steps_added"] == 6
    code, out, _ = run(capsys, "sessions", "import", str(tmp_path / "exp"), "--sessions", str(other))
    assert code == 0 and "nothing to import" in out
    code, _, err = run(capsys, "sessions", "export", "rope-a", str(tmp_path / "exp"), "--sessions", str(root))
    assert code == 2 and "not empty" in err


@pytest.mark.parametrize("cmd", [["sessions"], ["sessions", "list"], ["sessions", "show"], ["sessions", "export"],
                                 ["sessions", "import"], ["sessions", "stats"]])
def test_each_subcommand_has_help(cmd, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*cmd, "--help"])
    assert exc.value.code == 0 and "--sessions" in capsys.readouterr().out


def test_sessions_without_subcommand_prints_help(capsys):
    assert main(["sessions"]) == 2
    assert "SUBCOMMAND" in capsys.readouterr().out


def _deny_writes(monkeypatch, under):
    """A read-only store as ``os.access`` reports it (chmod does not stop root)."""
    import os

    import sessions.store as store_mod

    real = os.access
    monkeypatch.setattr(store_mod.os, "access",
                        lambda p, mode: False if mode & os.W_OK and str(p).startswith(str(under)) else real(p, mode))


def test_a_read_only_store_is_listed_shown_and_exported_and_refuses_an_import(root, tmp_path, capsys, monkeypatch):
    before = (root / "sessions.db").read_bytes()
    _deny_writes(monkeypatch, root)
    code, out, _ = run(capsys, "sessions", "--sessions", str(root), "list", "--json")
    assert code == 0 and {s["id"] for s in json.loads(out)} == {"rope-a", "pile-b"}
    code, out, _ = run(capsys, "sessions", "--sessions", str(root), "show", "rope-a", "--json")
    assert code == 0 and json.loads(out)
    code, out, _ = run(capsys, "sessions", "--sessions", str(root), "export", "rope-a", str(tmp_path / "x"), "--json")
    assert code == 0 and json.loads(out)["steps"] == 6
    code, _, err = run(capsys, "sessions", "--sessions", str(root), "import", str(tmp_path / "x"))
    assert code == 2 and "read-only" in err and str(root) in err and "Traceback" not in err
    assert (root / "sessions.db").read_bytes() == before


def test_a_zero_byte_database_is_left_alone_by_list(tmp_path, capsys):
    r = tmp_path / "s"
    r.mkdir()
    (r / "sessions.db").write_bytes(b"")
    code, out, _ = run(capsys, "sessions", "--sessions", str(r), "list")
    assert code == 0 and "no sessions" in out
    assert (r / "sessions.db").stat().st_size == 0


def test_a_regular_file_as_root_is_an_error_naming_it(tmp_path, capsys):
    f = tmp_path / "sessions.txt"
    f.write_text("")
    for argv in (["list"], ["show", "x"], ["import", str(tmp_path)]):
        code, _, err = run(capsys, "sessions", "--sessions", str(f), *argv)
        assert code == 2 and "is a file, not a sessions folder" in err and str(f) in err, (argv, err)
    assert f.read_text() == ""

@pytest.fixture
def long_ids(tmp_path):
    """Sessions with the store's own ids (date-time-task-hex, about 30 characters), as in real use."""
    r = tmp_path / "long"
    with SQLiteSessionStore(r) as s:
        for task, mode, operator in (("granular", "guided", "alice"), ("tshirt", "autonomous", "console")):
            info = s.create_session(task, mode, operator)
            s.start_trial(info.id)
            s.record_step(info.id, synthetic_step(task, 0, 0, n_points=50))
    return r


def _expected(root) -> list[list[str]]:
    with SQLiteSessionStore(root) as s:
        return [[i.id, i.task, i.mode.value, i.operator] for i in s.list_sessions()]


def test_list_in_a_pipe_keeps_every_value_whole(long_ids, capsys, monkeypatch):
    """Issue 17: at 80 columns every column but id and created showed as "…"."""
    monkeypatch.setenv("COLUMNS", "80")
    code, out, _ = run(capsys, "sessions", "list", "--sessions", str(long_ids))
    assert code == 0 and "…" not in out
    header, *rows = [line.split("\t") for line in out.splitlines()]
    assert header == ["id", "task", "mode", "operator", "created", "trials", "steps", "a0", "ranked"]
    assert [r[:4] for r in rows] == _expected(long_ids)
    assert all(r[5:] == ["1", "1", "1", "1"] for r in rows)


def test_list_in_a_narrow_terminal_falls_back_to_blocks_and_a_wide_one_gets_the_table(long_ids):
    import io

    from rich.console import Console

    from console.cli import sessions as sessions_cmd

    def render(width: int) -> str:
        buf = io.StringIO()
        console = Console(file=buf, width=width, force_terminal=True, color_system=None)
        rows = [(*e, "2026-01-01 10:00", "1", "1", "1", "1") for e in _expected(long_ids)]
        sessions_cmd.print_list(rows, long_ids, console)
        return buf.getvalue()

    narrow = render(80)
    assert "…" not in narrow and max(len(line) for line in narrow.splitlines()) <= 80
    for sid, task, mode, operator in _expected(long_ids):
        assert sid in narrow and f"task {task}  mode {mode}  operator {operator}" in narrow
    wide = render(160)
    assert "┃ id" in wide and "…" not in wide and all(e[0] in wide for e in _expected(long_ids))
