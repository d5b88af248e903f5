"""Export to a portable folder and import into another store: lossless, idempotent, refuses conflicts."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from hardware.annotation import RankingAnnotation
from hardware.metrics import Metrics
from sessions import (
    DuplicateError,
    ExportFormatError,
    MissingBlobError,
    SQLiteSessionStore,
    StepKey,
    export_session,
    import_session,
)
from sessions.synthetic import synthetic_step
from tests.sessions.conftest import assert_same_step


@pytest.fixture
def recorded(store):
    info = store.create_session("rope", "ranking", "alice", cell_hash="cd" * 32, policy={"sl": "a", "dpo": "b"},
                                notes="pilot")
    steps = []
    for t in range(2):
        store.start_trial(info.id, seed=t, initial_metrics=Metrics(0.1, 0.2, float("nan")))
        for i in range(3):
            s = synthetic_step("rope", t, i, n_points=400, with_frame=i == 1, metrics=Metrics(0.3, 0.4, 0.05))
            store.record_step(info.id, s)
            steps.append(s)
        store.end_trial(info.id, t, "success" if t == 0 else "max_steps")
    key = StepKey(info.id, 1, 2)
    store.annotate_ranking(key, RankingAnnotation(8, (7, 6), (0,)), author="bob")
    store.log_event(info.id, "estop", {"why": "test"}, trial=1, step=2)
    return info, steps


def test_export_then_import_is_lossless(store, recorded, tmp_path):
    info, steps = recorded
    rep = export_session(store, info.id, tmp_path / "exp")
    assert (rep.trials, rep.steps, rep.annotations) == (2, 6, 13)
    with SQLiteSessionStore(tmp_path / "other") as other:
        imp = import_session(other, tmp_path / "exp")
        assert imp.created_session and (imp.trials_added, imp.steps_added, imp.annotations_added) == (2, 6, 13)
        got = other.get_session(info.id)
        assert (got.task, got.mode, got.operator, got.cell_hash, got.policy, got.created, got.notes) == (
            info.task, info.mode, info.operator, info.cell_hash, info.policy, info.created, info.notes)
        for s in steps:
            assert_same_step(other.read_step(StepKey(info.id, s.trial, s.index)).record, s, annotations=False)
        key = StepKey(info.id, 1, 2)
        for kind in ("stage1", "ranking"):
            a = [(h.revision, h.author, h.created) for h in store.annotation_history(key, kind)]
            assert a == [(h.revision, h.author, h.created) for h in other.annotation_history(key, kind)]
        assert other.read_step(key, load_observation=False).record.ranking.ranking == (7, 6)
        assert [t.outcome.value for t in other.trials(info.id)] == ["success", "max_steps"]
        assert np.isnan(other.trials(info.id)[0].initial_metrics.emd)
        mine = [(e.time, e.kind, e.payload) for e in store.events(info.id)]
        theirs = [(e.time, e.kind, e.payload) for e in other.events(info.id)]
        assert theirs[:-1] == mine and theirs[-1][1] == "imported"


def test_import_is_idempotent(store, recorded, tmp_path):
    info, _ = recorded
    export_session(store, info.id, tmp_path / "exp")
    with SQLiteSessionStore(tmp_path / "other") as other:
        import_session(other, tmp_path / "exp")
        n_events = len(other.events(info.id))
        again = import_session(other, tmp_path / "exp")
        assert again.unchanged and len(other.events(info.id)) == n_events
    assert import_session(store, tmp_path / "exp").unchanged  # into the store it came from


def test_import_adds_what_a_later_export_has(store, recorded, tmp_path):
    info, _ = recorded
    export_session(store, info.id, tmp_path / "early")
    store.start_trial(info.id, seed=2)
    store.record_step(info.id, synthetic_step("rope", 2, 0, n_points=400))
    store.annotate_ranking(StepKey(info.id, 0, 0), None, author="carol")
    export_session(store, info.id, tmp_path / "late")
    with SQLiteSessionStore(tmp_path / "other") as other:
        import_session(other, tmp_path / "early")
        rep = import_session(other, tmp_path / "late")
        assert (rep.trials_added, rep.steps_added, rep.annotations_added) == (1, 1, 3)  # the new step's two labels and a retraction
        assert other.read_step(StepKey(info.id, 0, 0), load_observation=False).record.ranking is None


def test_conflicting_content_is_refused_before_anything_is_written(store, recorded, tmp_path):
    info, _ = recorded
    export_session(store, info.id, tmp_path / "exp")
    with SQLiteSessionStore(tmp_path / "other") as other:
        import_session(other, tmp_path / "exp")
        other.annotate_ranking(StepKey(info.id, 0, 1), None, author="dave")  # revised here ...
    store.annotate_ranking(StepKey(info.id, 0, 1), RankingAnnotation(8, (1,), ()), author="erin")  # ... and there
    export_session(store, info.id, tmp_path / "exp2")
    with SQLiteSessionStore(tmp_path / "other") as other:
        before = len(other.events(info.id))
        with pytest.raises(DuplicateError, match="trial 0 step 1: ranking revision 2 differs"):
            import_session(other, tmp_path / "exp2")
        assert len(other.events(info.id)) == before


def test_a_different_session_with_the_same_id_is_refused(store, recorded, tmp_path):
    info, _ = recorded
    export_session(store, info.id, tmp_path / "exp")
    with SQLiteSessionStore(tmp_path / "other") as other:
        other.create_session("rope", "guided", "mallory", session_id=info.id)
        with pytest.raises(DuplicateError, match="different session .*differs in: mode, operator"):
            import_session(other, tmp_path / "exp")


def test_a_changed_step_is_refused(store, recorded, tmp_path):
    info, _ = recorded
    export_session(store, info.id, tmp_path / "exp")
    manifest = tmp_path / "exp" / "manifest.jsonl"
    lines = [json.loads(x) for x in manifest.read_text().splitlines()]
    for rec in lines:
        if rec["type"] == "step" and (rec["trial"], rec["index"]) == (0, 2):
            rec["decision"] = {"kind": "skipped", "candidate": None, "action": None}
    manifest.write_text("".join(json.dumps(r) + "\n" for r in lines))
    with pytest.raises(DuplicateError, match="trial 0 step 2 differs .*decision"):
        import_session(store, tmp_path / "exp")


def test_a_damaged_export_is_refused_with_its_line(store, recorded, tmp_path):
    info, _ = recorded
    export_session(store, info.id, tmp_path / "exp")
    state = sorted((tmp_path / "exp" / "states").iterdir())[3]
    state.write_bytes(state.read_bytes()[:-10])
    with SQLiteSessionStore(tmp_path / "other") as other:
        with pytest.raises(ExportFormatError, match=r"line \d+: state file states/t0001-s0000.npz does not match its sha256"):
            import_session(other, tmp_path / "exp")
        assert other.list_sessions() == []
        state.unlink()
        with pytest.raises(ExportFormatError, match="is missing"):
            import_session(other, tmp_path / "exp")


@pytest.mark.parametrize("mutate, match", [
    (lambda lines: lines.insert(1, "{not json"), "line 2 is not JSON"),
    (lambda lines: lines.__setitem__(0, lines[0].replace('"format_version":2', '"format_version":7')), "format version 7"),
    (lambda lines: lines.pop(0), "does not start with a header"),
    (lambda lines: lines.append('{"type": "step", "trial": 0}'), "malformed step record"),
])
def test_a_malformed_manifest_is_refused(store, recorded, tmp_path, mutate, match):
    info, _ = recorded
    export_session(store, info.id, tmp_path / "exp")
    manifest = tmp_path / "exp" / "manifest.jsonl"
    lines = manifest.read_text().splitlines()
    mutate(lines)
    manifest.write_text("\n".join(lines) + "\n")
    with SQLiteSessionStore(tmp_path / "other") as other, pytest.raises(ExportFormatError, match=match):
        import_session(other, tmp_path / "exp")


def test_not_an_export_and_not_an_empty_target(store, recorded, tmp_path):
    info, _ = recorded
    with pytest.raises(ExportFormatError, match="no manifest.jsonl"):
        import_session(store, tmp_path)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(DuplicateError, match="not empty"):
        export_session(store, info.id, tmp_path / "full")


def test_export_stops_at_a_missing_blob_and_leaves_no_folder(store, recorded, tmp_path):
    info, _ = recorded
    st = store.read_step(StepKey(info.id, 1, 0), load_observation=False)
    (store.root / st.blob).unlink()
    with pytest.raises(MissingBlobError, match="trial 1 step 0"):
        export_session(store, info.id, tmp_path / "exp")
    assert list(tmp_path.iterdir()) == [store.root]


def test_the_export_reads_with_numpy_and_json_alone(store, recorded, tmp_path):
    info, steps = recorded
    export_session(store, info.id, tmp_path / "exp")
    assert "manifest.jsonl" in (tmp_path / "exp" / "README.md").read_text()
    code = (
        "import json, sys, numpy as np\n"
        "assert 'sessions' not in sys.modules\n"
        "recs = [json.loads(l) for l in open('manifest.jsonl')]\n"
        "steps = [r for r in recs if r['type'] == 'step']\n"
        "z = np.load(steps[4]['file'])\n"
        "print(json.dumps({'n': len(steps), 'points': z['points'].tolist(), 'cands': z['candidates'].shape,"
        " 'a0': z['a0'].tolist(), 'aux': z['auxiliary'].shape, 'decision': steps[4]['decision']['kind'],"
        " 'ranking': z['ranking'].tolist(), 'frame': z['frame_depth'].shape}))\n"
    )
    out = subprocess.run([sys.executable, "-I", "-c", code], cwd=tmp_path / "exp", capture_output=True, text=True,
                         check=True)
    got = json.loads(out.stdout)
    want = steps[4]
    assert got["n"] == 6 and got["cands"] == [8, 2, 3] and got["aux"] == [9, 2, 3] and got["frame"] == [48, 64]
    np.testing.assert_array_equal(np.array(got["points"], np.float32), want.observation.cloud.points)
    np.testing.assert_array_equal(np.array(got["a0"], np.float32), want.stage1.a0.points)
    assert got["decision"] == "selected" and tuple(got["ranking"]) == want.ranking.ranking
