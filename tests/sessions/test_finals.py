"""A trial's final observation (schema version 3): the cloud after its last step, stored when it ends,
written like a step's blob, checked by ``sessions check``, carried by both exports; and a version-2 store
(built by the version-2 code: tests/sessions/fixtures/store_v2) upgraded in place without losing anything."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from console.cli import main
from hardware.cloud import CameraIntrinsics, PointCloud, RGBDFrame
from sessions import (
    SCHEMA_VERSION,
    CorruptBlobError,
    DuplicateError,
    InvalidRecordError,
    MissingBlobError,
    Observation,
    SchemaVersionError,
    SQLiteSessionStore,
    export_session,
    import_session,
)
from sessions.store import recording
from tests.sessions.conftest import assert_same_step, record_n
from tests.sessions.fixtures import make_store_v2 as v2

FIXTURE_V2 = Path(__file__).with_name("fixtures") / "store_v2"


def final_obs(seed: int = 0, n: int = 50, frame: bool = False) -> Observation:
    rng = np.random.default_rng([seed, 77])
    pts = rng.normal(0.0, 0.05, (n, 3)).astype(np.float32)
    cols = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    f = None
    if frame:
        k = CameraIntrinsics(8, 6, 10.0, 10.0, 4.0, 3.0)
        f = RGBDFrame(rng.integers(0, 256, (6, 8, 3), dtype=np.uint8), rng.uniform(0.5, 1.0, (6, 8)).astype(np.float32),
                      k, np.eye(4), timestamp=1.5, meta={"device": "test"})
    return Observation(PointCloud(pts, cols), f)


def files_of(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def ended_with_final(store, seed: int = 0, frame: bool = False):
    info = store.create_session("rope", "ranking", "alice", session_id=f"rope-{seed}")
    store.start_trial(info.id, seed=seed)
    record_n(store, info.id, 2, n_points=60)
    obs = final_obs(seed, frame=frame)
    return info, store.end_trial(info.id, 0, "success", ended=1_700_000_123.0, final=obs), obs


def test_an_ended_trial_keeps_its_final_observation(store):
    info, ended, obs = ended_with_final(store, frame=True)
    f = ended.final
    assert f is not None and f.blob == f"blobs/{info.id}/t0000-final.npz" and f.n_points == 50 and f.has_frame
    assert f.created == 1_700_000_123.0 and ended.outcome.value == "success"
    assert not [p for p in (store.root / "blobs" / info.id).iterdir() if ".tmp" in p.name]  # renamed into place
    [tr] = store.trials(info.id)
    assert tr.final == f
    got = store.load_final(tr)
    np.testing.assert_array_equal(got.cloud.points, obs.cloud.points)
    np.testing.assert_array_equal(got.cloud.colors, obs.cloud.colors)
    np.testing.assert_array_equal(got.frame.depth, obs.frame.depth)
    store.start_trial(info.id)
    record_n(store, info.id, 1, trial=1)
    no_final = store.end_trial(info.id, 1, "done")  # nothing given: none recorded
    assert no_final.final is None and store.load_final(no_final) is None
    assert store.check().ok and store.check().blobs_checked == 4  # 3 steps + 1 final
    with SQLiteSessionStore(store.root, read_only=True) as ro:
        assert ro.trials(info.id)[0].final == f and ro.load_final(ro.trials(info.id)[0]).cloud.points.shape == (50, 3)


def test_a_final_that_is_not_an_observation_is_refused_and_the_trial_stays_open(store, session):
    record_n(store, session.id, 1)
    with pytest.raises(InvalidRecordError, match="final observation is an Observation, got PointCloud"):
        store.end_trial(session.id, 0, "success", final=final_obs().cloud)
    assert store.trials(session.id)[0].is_open
    assert not (store.root / "blobs" / session.id / "t0000-final.npz").exists()


def test_a_crash_inside_end_trial_leaves_the_trial_open_and_its_final_blob_is_removed_on_recovery(tmp_path, monkeypatch):
    root = tmp_path / "store"
    with SQLiteSessionStore(root) as s:
        sid = s.create_session("rope", "ranking", "alice", session_id="rope-x").id
        s.start_trial(sid, seed=3)
        record_n(s, sid, 2)

        def killed(*args, **kwargs):  # the process dies after the blob's rename, before the commit
            raise KeyboardInterrupt

        with monkeypatch.context() as m:
            m.setattr(recording, "append_event", killed)  # the event end_trial writes last
            with pytest.raises(KeyboardInterrupt):
                s.end_trial(sid, 0, "success", final=final_obs())
        blob = root / "blobs" / sid / "t0000-final.npz"
        assert blob.exists()  # written before the commit, as a step's blob is
        [tr] = s.trials(sid)
        assert tr.is_open and tr.final is None  # rolled back: neither the end nor its final
        assert s.check().orphans == ()  # this store is the live writer: its final in flight is no debris
        s.core.claims.pop(sid).release(clean=False)  # the writer dies (its lock says it was writing)
    with SQLiteSessionStore(root) as s:  # the next writable open recovers the dead writer's trial
        [i] = s.interrupted
        assert i.trial == 0 and f"blobs/{sid}/t0000-final.npz" in i.removed
        assert not blob.exists() and s.trials(sid)[0].outcome.value == "interrupted"
        assert len(list(s.steps(sid))) == 2 and s.check().ok  # every committed step kept


def test_check_names_a_missing_or_damaged_final_and_an_orphan_one(tmp_path, capsys):
    root = tmp_path / "store"
    with SQLiteSessionStore(root) as s:
        info, ended, _ = ended_with_final(s)
        s.start_trial(info.id)
        record_n(s, info.id, 1, trial=1)
        s.end_trial(info.id, 1, "done")
    blob = root / ended.final.blob
    good = blob.read_bytes()
    orphan = root / "blobs" / info.id / "t0001-final.npz"  # a final without its row (trial 1 ended without one)
    orphan.write_bytes(good)
    blob.write_bytes(good[:-9] + b"damaged!!")
    with SQLiteSessionStore(root, read_only=True) as s:
        rep = s.check()
        assert [(p.path, p.owner, p.problem) for p in rep.corrupt] == [
            (ended.final.blob, f"session {info.id} trial 0 final observation", "sha256 mismatch")]
        assert rep.orphans == (f"blobs/{info.id}/t0001-final.npz",) and not rep.ok
        with pytest.raises(CorruptBlobError, match=f"session {info.id} trial 0 final observation.*sha256"):
            s.load_final(s.trials(info.id)[0])
    assert main(["sessions", "check", "--sessions", str(root)]) == 1
    out = capsys.readouterr().out
    assert f"damaged blob (sha256 mismatch): {ended.final.blob} (session {info.id} trial 0 final observation)" in out
    blob.unlink()
    assert main(["sessions", "check", "--sessions", str(root), "--json"]) == 1
    rep = json.loads(capsys.readouterr().out)
    assert rep["missing"] == [{"path": ended.final.blob, "owner": f"session {info.id} trial 0 final observation",
                               "problem": "missing"}]
    with SQLiteSessionStore(root) as s:
        with pytest.raises(MissingBlobError, match="trial 0 final observation.*missing"):
            s.load_final(s.trials(info.id)[0])
        repaired = s.repair()  # the orphan goes; the missing blob cannot be repaired
        assert repaired.removed == (f"blobs/{info.id}/t0001-final.npz",) and not orphan.exists()
        assert [p.path for p in repaired.after.missing] == [ended.final.blob]


def test_record_final_adds_one_only_to_an_ended_trial_without_one(store, session):
    record_n(store, session.id, 1)
    with pytest.raises(InvalidRecordError, match="is open: its final observation is recorded when it ends"):
        store.record_final(session.id, 0, final_obs())
    store.end_trial(session.id, 0, "max_steps", ended=1_700_000_050.0)
    tr = store.record_final(session.id, 0, final_obs(1))
    assert tr.final.n_points == 50 and tr.final.created == 1_700_000_050.0
    with pytest.raises(DuplicateError, match="already has a final observation"):
        store.record_final(session.id, 0, final_obs(2))
    np.testing.assert_array_equal(store.load_final(store.trials(session.id)[0]).cloud.points, final_obs(1).cloud.points)


# --- the upgrade from version 2 -------------------------------------------------------------------------

def test_a_version_2_store_is_upgraded_in_place_and_keeps_everything(tmp_path, capsys):
    root = tmp_path / "v2"
    shutil.copytree(FIXTURE_V2, root)
    before = files_of(root)
    with SQLiteSessionStore(root, read_only=True) as s:  # a reader sees it as a store without finals
        assert s.schema_version == 2 and [t.final for t in s.trials(v2.SESSION)] == [None] * 3
        assert len(list(s.steps(v2.SESSION))) == 6 and s.check().ok and s.check().blobs_checked == 7
    assert main(["sessions", "show", v2.SESSION, "--sessions", str(root), "--json"]) == 0
    assert files_of(root) == before  # and changes nothing
    with SQLiteSessionStore(root) as s:
        assert s.schema_version == SCHEMA_VERSION == 3 and s.interrupted == ()
        [info] = s.list_sessions()
        assert (info.id, info.task, info.operator, info.cell_hash) == (v2.SESSION, "rope", "alice", "cd" * 32)
        trials = s.trials(v2.SESSION)
        assert [(t.index, t.seed, None if t.outcome is None else t.outcome.value, t.final) for t in trials] == [
            (0, 100, "success", None), (1, 101, "discarded", None), (2, 102, None, None)]
        for trial, n, _ in v2.TRIALS:
            got = list(s.steps(v2.SESSION, trial=trial, load_observation=True))
            assert len(got) == n
            for st, want in zip(got, v2.steps_of(trial, n), strict=True):
                assert_same_step(st.record, want, annotations=(trial, st.key.index) != (0, 0))
                assert before[st.blob] == (root / st.blob).read_bytes()  # blobs untouched
        key = next(iter(s.steps(v2.SESSION))).key
        assert [r.revision for r in s.annotation_history(key, "stage1")] == [1, 2]
        assert [r.author for r in s.annotation_history(key, "stage1")] == ["alice", "bob"]
        assert any(e.kind == "note" for e in s.events(v2.SESSION))
        target = s.latest_target("rope", "rope")
        np.testing.assert_array_equal(target.cloud.points, v2.target_cloud().points)
        rep = s.check()
        assert rep.ok and rep.blobs_checked == 7  # 6 steps + the target
        point = s.resume(v2.SESSION)  # the trial left open stays open and resumable
        assert (point.trial, point.step, point.trial_open) == (2, 2, True)
        ended = s.end_trial(v2.SESSION, 2, "success", final=final_obs(4))
        assert ended.final is not None and s.check().ok
    with SQLiteSessionStore(root) as s:  # opened again: nothing to upgrade, the new final kept
        assert s.schema_version == 3 and s.trials(v2.SESSION)[2].final.n_points == 50


def test_an_older_version_than_2_still_needs_its_writable_upgrade_before_reading(tmp_path):
    import sqlite3

    root = tmp_path / "v1"
    shutil.copytree(FIXTURE_V2, root)
    conn = sqlite3.connect(root / "sessions.db")  # what version 1 wrote: no targets table
    conn.execute("DROP TABLE targets")
    conn.execute("UPDATE meta SET value = '1' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    with pytest.raises(SchemaVersionError, match="schema version 1; reading it needs the upgrade to 3"):
        SQLiteSessionStore(root, read_only=True)
    with SQLiteSessionStore(root) as s:
        assert s.schema_version == 3 and len(list(s.steps(v2.SESSION))) == 6 and s.targets("rope") == []


# --- exports -------------------------------------------------------------------------------------------

def test_the_folder_export_carries_finals_and_imports_them(store, tmp_path):
    info, ended, obs = ended_with_final(store)
    store.start_trial(info.id)
    record_n(store, info.id, 1, trial=1)
    store.end_trial(info.id, 1, "done")  # no final
    rep = export_session(store, info.id, tmp_path / "exp")
    assert rep.finals == 1 and (tmp_path / "exp" / "states" / "t0000-final.npz").is_file()
    lines = [json.loads(x) for x in (tmp_path / "exp" / "manifest.jsonl").read_text().splitlines()]
    header, trials = lines[0], [x for x in lines if x["type"] == "trial"]
    assert header["format_version"] == 2 and header["counts"]["finals"] == 1
    assert trials[0]["final"]["sha256"] == ended.final.blob_sha256 and trials[1]["final"] is None
    with np.load(tmp_path / "exp" / "states" / "t0000-final.npz") as z:
        np.testing.assert_array_equal(z["points"], obs.cloud.points)
    with SQLiteSessionStore(tmp_path / "other") as other:
        got = import_session(other, tmp_path / "exp")
        assert got.finals_added == 1 and got.trials_added == 2
        t0, t1 = other.trials(info.id)
        assert t0.final.blob_sha256 == ended.final.blob_sha256 and t1.final is None
        np.testing.assert_array_equal(other.load_final(t0).cloud.points, obs.cloud.points)
        assert import_session(other, tmp_path / "exp").unchanged  # twice: nothing added


def test_an_older_export_imports_and_a_later_one_adds_the_final(store, tmp_path):
    info, ended, obs = ended_with_final(store)
    export_session(store, info.id, tmp_path / "exp")
    old = tmp_path / "old"  # what format 1 wrote: no final on the trial lines, no final state files
    shutil.copytree(tmp_path / "exp", old)
    (old / "states" / "t0000-final.npz").unlink()
    lines = [json.loads(x) for x in (old / "manifest.jsonl").read_text().splitlines()]
    lines[0]["format_version"] = 1
    for x in lines:
        x.pop("final", None)
    (old / "manifest.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    with SQLiteSessionStore(tmp_path / "other") as other:
        first = import_session(other, old)
        assert first.finals_added == 0 and other.trials(info.id)[0].final is None
        later = import_session(other, tmp_path / "exp")  # the trial is ended in the store: its final is added
        assert later.finals_added == 1 and later.steps_added == 0 and not later.unchanged
        assert other.trials(info.id)[0].final.blob_sha256 == ended.final.blob_sha256
        assert import_session(other, tmp_path / "exp").unchanged
    with SQLiteSessionStore(tmp_path / "third") as third:
        import_session(third, tmp_path / "exp")
        third.core.conn.execute("UPDATE trial_finals SET blob_sha256 = 'x' WHERE trial = 0")  # another final
        with pytest.raises(DuplicateError, match="trial 0: its final observation differs"):
            import_session(third, tmp_path / "exp")


def test_the_lerobot_export_writes_finals_beside_the_frames(store, tmp_path):
    import pyarrow.parquet as pq

    from sessions.lerobot import FINALS_PATH, LeRobotExportConfig, export_lerobot, read_feature

    info, ended, obs = ended_with_final(store)
    store.start_trial(info.id)
    record_n(store, info.id, 1, trial=1)
    store.end_trial(info.id, 1, "max_steps")  # no final
    rep = export_lerobot(store, tmp_path / "lr", sessions=[info.id], config=LeRobotExportConfig(n_points=64))
    assert rep.episodes == 2 and rep.frames == 3  # the final cloud is not a frame
    out = tmp_path / "lr"
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert eps["deformpam/final_n_points"] == [50, 0]
    finals = pq.read_table(out / FINALS_PATH)
    assert finals.column("episode_index").to_pylist() == [0]
    assert finals.column("observation.n_points").to_pylist() == [50]
    cloud = read_feature(finals, "observation.point_cloud", (64, 6))[0]
    assert {tuple(p) for p in cloud[:, :3]} == {tuple(p) for p in obs.cloud.points}  # every point, some repeated
    info_json = json.loads((out / "meta/info.json").read_text())
    assert info_json["deformpam"]["final_observations_path"] == FINALS_PATH
    assert "is no frame" in info_json["deformpam"]["final_observations"]
    assert "## Final observations" in (out / "README.md").read_text()
    assert "deformpam/final" not in json.dumps(info_json["features"])  # no LeRobot feature
