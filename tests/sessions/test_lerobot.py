"""LeRobotDataset v3.0 export: the layout LeRobot reads, info.json consistent with the parquet files,
values that round-trip with pyarrow, statistics that match numpy, clear refusals, an untouched store."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from console.cli import main
from policy.config import ModelConfig
from sessions import (
    Decision,
    DuplicateError,
    ExportFormatError,
    InvalidRecordError,
    SQLiteSessionStore,
    UnknownSessionError,
    import_session,
)
from sessions.lerobot import (
    DEFAULT_N_POINTS,
    LeRobotExportConfig,
    export_lerobot,
    is_lerobot_dataset,
    read_feature,
)
from sessions.synthetic import synthetic_actions, synthetic_step

SMALL = LeRobotExportConfig(n_points=64)  # the synthetic clouds have 100 points: a subset
LARGE = LeRobotExportConfig(n_points=128)  # ... and every point plus repeats


def _steps():
    """rope-a: trial 0 (3 steps, 5 / 8 / 8 candidates), trial 1 (a step without labels, an override, a step
    with no candidates), trial 2 discarded, trial 3 open and empty. rope-b: one trial of 2 steps."""
    rng = np.random.default_rng(5)
    a = {
        (0, 0): synthetic_step("rope", 0, 0, n_points=100, n_candidates=5, n_auxiliary=3),
        (0, 1): synthetic_step("rope", 0, 1, n_points=100),
        (0, 2): synthetic_step("rope", 0, 2, n_points=100, n_auxiliary=0),
        (1, 0): synthetic_step("rope", 1, 0, n_points=100, with_annotations=False),
        (1, 1): dataclasses.replace(synthetic_step("rope", 1, 1, n_points=100),
                                    decision=Decision.overridden(synthetic_actions(rng, _rope(), 1)[0]), safety=()),
        (1, 2): synthetic_step("rope", 1, 2, n_points=100, n_candidates=0),
        (2, 0): synthetic_step("rope", 2, 0, n_points=100),
    }
    b = {(0, i): synthetic_step("rope", 0, i, seed=1, n_points=100) for i in range(2)}
    return a, b


def _rope():
    from hardware.tasks import get_task

    return get_task("rope")


@pytest.fixture
def recorded(tmp_path):
    root = tmp_path / "store"
    a_steps, b_steps = _steps()
    with SQLiteSessionStore(root) as s:
        a = s.create_session("rope", "ranking", "alice", session_id="rope-a", created=1_700_000_000.0)
        for t in range(4):
            s.start_trial(a.id, seed=10 + t)
            for (tt, _), st in sorted(a_steps.items()):
                if tt == t:
                    s.record_step(a.id, st)
            if t < 3:
                s.end_trial(a.id, t, ("success", "max_steps", "discarded")[t])
        b = s.create_session("rope", "guided", "bob", session_id="rope-b", created=1_700_000_100.0)
        s.start_trial(b.id, seed=3)
        for st in b_steps.values():
            s.record_step(b.id, st)
        s.end_trial(b.id, 0, "success")
        s.create_session("rope", "guided", "carol", session_id="rope-empty", created=1_700_000_200.0)
        g = s.create_session("granular", "guided", "dave", session_id="pile-c", created=1_700_000_300.0)
        s.start_trial(g.id)
        s.record_step(g.id, synthetic_step("granular", 0, 0, n_points=100))
    return root, {"rope-a": a_steps, "rope-b": b_steps}


def _export(root, out, **kw):
    with SQLiteSessionStore(root, read_only=True) as s:
        return export_lerobot(s, out, **kw)


def _load(out):
    info = json.loads((out / "meta/info.json").read_text())
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    return info, data, eps


def _col(data, info, name):
    return read_feature(data, name, info["features"][name]["shape"])


def test_layout_and_info_agree_with_the_parquet_files(recorded, tmp_path):
    root, _ = recorded
    out = tmp_path / "ds"
    rep = _export(root, out, sessions=["rope-a", "rope-b"], config=SMALL)
    for rel in ("meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
                "data/chunk-000/file-000.parquet", "README.md"):
        assert (out / rel).is_file(), rel
    info, data, eps = _load(out)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 1 and info["chunks_size"] == 1000
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None and "No video is exported" in info["deformpam"]["video"]
    # trials 0 and 1 of rope-a (2 is discarded, 3 empty) and rope-b's trial: 3 episodes, 3 + 3 + 2 frames
    assert (rep.episodes, rep.frames, info["total_episodes"], info["total_frames"]) == (3, 8, 3, 8)
    assert data.num_rows == info["total_frames"] and info["total_tasks"] == 1
    assert set(data.column_names) == set(info["features"])
    for name, ft in info["features"].items():
        assert {"dtype", "shape", "names", "description"} <= set(ft) and ft["description"], name
        assert _col(data, info, name).shape == (data.num_rows, *ft["shape"]), name
    assert info["features"]["observation.point_cloud"]["shape"] == [64, 6]
    assert info["features"]["candidates.actions"]["shape"] == [8, 2, 3]  # padded to at least the paper's N
    assert info["features"]["annotation.auxiliary"]["shape"] == [9, 2, 3]
    # episodes: contiguous frame ranges that point at the data file, provenance kept
    assert [(e["episode_index"], e["length"], e["dataset_from_index"], e["dataset_to_index"]) for e in eps] == [
        (0, 3, 0, 3), (1, 3, 3, 6), (2, 2, 6, 8)]
    assert [(e["deformpam/session_id"], e["deformpam/trial"], e["deformpam/seed"], e["deformpam/outcome"])
            for e in eps] == [("rope-a", 0, 10, "success"), ("rope-a", 1, 11, "max_steps"), ("rope-b", 0, 3, "success")]
    for e in eps:
        assert (e["data/chunk_index"], e["data/file_index"]) == (0, 0) and e["tasks"] == ["shape a looped rope into a circle"]
    np.testing.assert_array_equal(_col(data, info, "index")[:, 0], np.arange(8))
    np.testing.assert_array_equal(_col(data, info, "episode_index")[:, 0], [0, 0, 0, 1, 1, 1, 2, 2])
    np.testing.assert_array_equal(_col(data, info, "frame_index")[:, 0], [0, 1, 2, 0, 1, 2, 0, 1])
    np.testing.assert_array_equal(_col(data, info, "timestamp")[:, 0], [0, 1, 2, 0, 1, 2, 0, 1])
    np.testing.assert_array_equal(_col(data, info, "next.done")[:, 0], [0, 0, 1, 0, 0, 1, 0, 1])
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.to_pydict() == {"task_index": [0], "task": ["shape a looped rope into a circle"]}
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # pandas restores the index
    assert [s["id"] for s in info["deformpam"]["sessions"]] == ["rope-a", "rope-b"]
    assert is_lerobot_dataset(out) and not is_lerobot_dataset(root)
    with SQLiteSessionStore(tmp_path / "other") as other, pytest.raises(ExportFormatError, match="is a LeRobot dataset"):
        import_session(other, out)


def test_values_round_trip_with_pyarrow(recorded, tmp_path):
    root, recs = recorded
    for cfg in (SMALL, LARGE):
        out = tmp_path / f"ds{cfg.n_points}"
        _export(root, out, sessions=["rope-a", "rope-b"], config=cfg)
        info, data, eps = _load(out)
        col = {name: _col(data, info, name) for name in info["features"]}
        where = {e["episode_index"]: (e["deformpam/session_id"], e["deformpam/trial"]) for e in eps}
        for row in range(data.num_rows):
            sid, trial = where[int(col["episode_index"][row, 0])]
            r = recs[sid][(trial, int(col["frame_index"][row, 0]))]
            cloud = np.concatenate([r.observation.cloud.points, r.observation.cloud.colors / np.float32(255)], axis=1)
            pc = col["observation.point_cloud"][row]
            assert col["observation.n_points"][row, 0] == 100
            if cfg.n_points >= 100:  # every point, in order, then repeats of recorded points
                np.testing.assert_array_equal(pc[:100], cloud.astype(np.float32))
                assert {tuple(p) for p in pc[100:]} <= {tuple(p) for p in cloud.astype(np.float32)}
            else:  # distinct recorded points
                rows = {tuple(p): i for i, p in enumerate(cloud.astype(np.float32))}
                idx = [rows[tuple(p)] for p in pc]
                assert len(set(idx)) == cfg.n_points and idx == sorted(idx)
            m = len(r.candidates)
            cands = col["candidates.actions"][row]
            if m:
                np.testing.assert_array_equal(cands[:m], np.stack([c.points for c in r.candidates]))
            assert not cands[m:].any()
            np.testing.assert_array_equal(col["candidates.mask"][row], np.arange(8) < m)
            if r.rewards is None:
                assert not col["candidates.reward_mask"][row].any() and not col["candidates.rewards"][row].any()
            else:
                np.testing.assert_array_equal(col["candidates.rewards"][row][:m], np.float32(r.rewards))
                np.testing.assert_array_equal(col["candidates.reward_mask"][row], np.arange(8) < m)
            ex = r.executed_action
            assert col["decision.executed"][row, 0] == (ex is not None)
            np.testing.assert_array_equal(col["action"][row], np.zeros((2, 3)) if ex is None else ex.points)
            assert col["decision.kind"][row, 0] == ["approved", "selected", "overridden", "skipped", "done"].index(
                r.decision.kind.value)
            assert col["decision.candidate"][row, 0] == (-1 if r.decision.candidate is None else r.decision.candidate)
            s1 = r.stage1
            assert col["annotation.a0_mask"][row, 0] == (s1 is not None)
            if s1 is not None:
                np.testing.assert_array_equal(col["annotation.a0"][row], s1.a0.points)
                kk = len(s1.auxiliary)
                if kk:
                    np.testing.assert_array_equal(col["annotation.auxiliary"][row][:kk],
                                                  np.stack([a.points for a in s1.auxiliary]))
                np.testing.assert_array_equal(col["annotation.auxiliary_mask"][row], np.arange(9) < kk)
            else:
                assert not col["annotation.a0"][row].any() and not col["annotation.auxiliary_mask"][row].any()
            rk = r.ranking
            assert col["annotation.has_ranking"][row, 0] == (rk is not None)
            want = np.full(8, -1)
            unr = np.zeros(8, bool)
            if rk is not None:
                want[:len(rk.ranking)] = rk.ranking
                unr[list(rk.unrankable)] = True
                np.testing.assert_array_equal(col["annotation.ranking_a0"][row], rk.a0.points)
                assert col["annotation.a0_better"][row, 0] == rk.a0_better
            np.testing.assert_array_equal(col["annotation.ranking"][row], want)
            np.testing.assert_array_equal(col["annotation.unrankable"][row], unr)
    # what the fixture promised: an override, a step with no candidates, ranked and unrankable candidates
    assert set(col["decision.kind"][:, 0]) == {1, 2, 3}
    assert col["annotation.unrankable"].any() and (col["annotation.ranking"] >= 0).any()


def test_statistics_match_numpy(recorded, tmp_path):
    root, _ = recorded
    out = tmp_path / "ds"
    _export(root, out, task="rope", config=SMALL)
    info, data, _ = _load(out)
    stats = json.loads((out / "meta/stats.json").read_text())
    col = {name: _col(data, info, name) for name in info["features"]}

    def check(name, values):
        v = np.asarray(values, np.float64)
        s = stats[name]
        assert s["count"] == [len(v)], name
        for key, fn in (("min", np.min), ("max", np.max), ("mean", np.mean), ("std", np.std)):
            np.testing.assert_allclose(np.asarray(s[key]).reshape(np.shape(fn(v, axis=0))), fn(v, axis=0),
                                       rtol=1e-9, atol=1e-12, err_msg=f"{name} {key}")

    check("observation.point_cloud", col["observation.point_cloud"].reshape(-1, 6))
    check("action", col["action"][col["decision.executed"][:, 0]])
    check("candidates.actions", col["candidates.actions"][col["candidates.mask"]])
    check("candidates.rewards", col["candidates.rewards"][col["candidates.reward_mask"]][:, None])
    check("annotation.a0", col["annotation.a0"][col["annotation.a0_mask"][:, 0]])
    check("annotation.auxiliary", col["annotation.auxiliary"][col["annotation.auxiliary_mask"]])
    for name in ("timestamp", "index", "frame_index", "episode_index", "task_index", "observation.n_points"):
        check(name, col[name])
    assert np.asarray(stats["observation.point_cloud"]["mean"]).shape == (6,)
    assert np.asarray(stats["candidates.actions"]["std"]).shape == (2, 3)
    assert not {"candidates.mask", "annotation.ranking", "decision.kind"} & set(stats)  # masks and indices: none


def test_the_default_point_count_is_the_policys_and_frames_do_not_depend_on_the_selection(recorded, tmp_path):
    root, _ = recorded
    assert DEFAULT_N_POINTS == ModelConfig().n_points == 3000
    _export(root, tmp_path / "one", sessions=["rope-b"])
    _export(root, tmp_path / "two", sessions=["rope-a", "rope-b"])
    info, one, _ = _load(tmp_path / "one")
    _, two, _ = _load(tmp_path / "two")
    assert info["features"]["observation.point_cloud"]["shape"] == [3000, 6]
    np.testing.assert_array_equal(_col(one, info, "observation.point_cloud"),
                                  _col(two, info, "observation.point_cloud")[-2:])


def test_discarded_trials_come_with_the_option_and_large_exports_roll_over_files(recorded, tmp_path):
    root, _ = recorded
    cfg = LeRobotExportConfig(n_points=20_000, max_file_mb=1, include_discarded=True)  # ~0.5 MB a frame: 1 a file
    rep = _export(root, tmp_path / "ds", sessions=["rope-a"], config=cfg)
    info = json.loads((tmp_path / "ds" / "meta/info.json").read_text())
    eps = pq.read_table(tmp_path / "ds" / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["deformpam/outcome"] for e in eps] == ["success", "max_steps", "discarded"]
    assert rep.data_files == 3 and [e["data/file_index"] for e in eps] == [0, 1, 2]
    total = 0
    for e in eps:
        path = tmp_path / "ds" / info["data_path"].format(chunk_index=e["data/chunk_index"], file_index=e["data/file_index"])
        t = pq.read_table(path, columns=["index", "episode_index"])
        assert t.column("index").to_pylist() == list(range(e["dataset_from_index"], e["dataset_to_index"]))
        assert set(t.column("episode_index").to_pylist()) == {e["episode_index"]}
        total += t.num_rows
    assert total == info["total_frames"] == 7
    assert rep.skipped_trials == ("session rope-a trial 3: no recorded steps",)


def _tree_hashes(root):
    """Every file of the store and its sha256, but SQLite's WAL index files (``-wal``, ``-shm``): any reader of a
    WAL database may create them (empty of data) beside it."""
    return {p.relative_to(root): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file() and not p.name.endswith(("-wal", "-shm"))}


def test_refusals_name_the_problem_and_the_store_is_untouched(recorded, tmp_path):
    root, _ = recorded
    before = _tree_hashes(root)
    with pytest.raises(UnknownSessionError, match="no session 'nope'"):
        _export(root, tmp_path / "x", sessions=["nope"])
    with pytest.raises(InvalidRecordError, match="session rope-empty has no recorded steps"):
        _export(root, tmp_path / "x", sessions=["rope-empty"])
    with pytest.raises(UnknownSessionError, match="no 'tshirt' sessions .*granular, rope"):
        _export(root, tmp_path / "x", task="tshirt")
    with pytest.raises(InvalidRecordError, match="pile-c is a 'granular' session, not 'rope'"):
        _export(root, tmp_path / "x", sessions=["pile-c"], task="rope")
    with pytest.raises(InvalidRecordError, match="rope-a trial 0 step 0 has 5 candidates, more than n_candidates=4"):
        _export(root, tmp_path / "x", sessions=["rope-a"], config=LeRobotExportConfig(n_candidates=4))
    with pytest.raises(DuplicateError, match="inside the session store"):
        _export(root, root / "ds", sessions=["rope-a"])
    assert not (tmp_path / "x").exists()
    full = tmp_path / "full"
    full.mkdir()
    (full / "notes.txt").write_text("mine")
    with pytest.raises(DuplicateError, match="exists and is not empty.*--force"):
        _export(root, full, sessions=["rope-b"], config=SMALL)
    with pytest.raises(DuplicateError, match="holds no LeRobot dataset"):
        _export(root, full, sessions=["rope-b"], config=SMALL, force=True)
    assert (full / "notes.txt").read_text() == "mine"
    _export(root, tmp_path / "ds", sessions=["rope-b"], config=SMALL)
    with pytest.raises(DuplicateError, match="not empty"):
        _export(root, tmp_path / "ds", sessions=["rope-a"], config=SMALL)
    rep = _export(root, tmp_path / "ds", sessions=["rope-a"], config=SMALL, force=True)
    assert json.loads((tmp_path / "ds" / "meta/info.json").read_text())["total_frames"] == rep.frames == 6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "full", "store"]  # no partial folders left
    assert _tree_hashes(root) == before


def test_the_cli_exports_sessions_or_a_task(recorded, tmp_path, capsys):
    root, _ = recorded
    before = _tree_hashes(root)
    code = main(["sessions", "export", "rope-a", "rope-b", str(tmp_path / "ds"), "--format", "lerobot",
                 "--sessions", str(root), "--points", "32", "--json"])
    rep = json.loads(capsys.readouterr().out)
    assert code == 0 and (rep["episodes"], rep["frames"], rep["n_points"], rep["sessions"]) == (3, 8, 32, ["rope-a", "rope-b"])
    code = main(["sessions", "--sessions", str(root), "export", "--task", "rope", str(tmp_path / "ds2"),
                 "--format", "lerobot", "--points", "32", "--candidates", "10", "--include-discarded"])
    out = capsys.readouterr().out
    assert code == 0 and "4 episodes, 9 frames" in out and "left out: session rope-empty: no recorded steps" in out
    info = json.loads((tmp_path / "ds2" / "meta/info.json").read_text())
    assert info["features"]["candidates.actions"]["shape"] == [10, 2, 3]
    code = main(["sessions", "export", "rope-a", str(tmp_path / "ds"), "--format", "lerobot", "--sessions", str(root)])
    err = capsys.readouterr().err
    assert code == 2 and "exists and is not empty" in err
    code = main(["sessions", "export", "rope-a", "rope-b", str(tmp_path / "f"), "--sessions", str(root)])
    assert code == 2 and "folder format exports one session" in capsys.readouterr().err
    code = main(["sessions", "export", "rope-a", str(tmp_path / "f"), "--task", "rope", "--sessions", str(root)])
    assert code == 2 and "--task apply to --format lerobot only" in capsys.readouterr().err
    code = main(["sessions", "export", "nope", str(tmp_path / "f"), "--format", "lerobot", "--sessions", str(root)])
    assert code == 2 and "no session 'nope'" in capsys.readouterr().err
    assert _tree_hashes(root) == before


# --- video: the colour frames as observation.images.color ------------------------------------------

VIDEO_KEY = "observation.images.color"


def _framed_store(root, trials=((0, 3), (1, 2)), frame_at=lambda t, i: True, session_id="rope-f"):
    """A rope session whose steps carry synthetic 64 x 48 RGB-D frames (frame_at: which steps); returns the
    steps by (trial, index)."""
    steps = {}
    with SQLiteSessionStore(root) as s:
        info = s.create_session("rope", "guided", "erin", session_id=session_id, created=1_700_000_400.0)
        for t, n in trials:
            s.start_trial(info.id, seed=t)
            for i in range(n):
                st = synthetic_step("rope", t, i, seed=7, n_points=100, with_frame=frame_at(t, i))
                s.record_step(info.id, st)
                steps[(t, i)] = st
            s.end_trial(info.id, t, "success")
    return steps


def _decode(path):
    av = pytest.importorskip("av")
    with av.open(str(path)) as c:
        st = c.streams.video[0]
        codec, pix_fmt = st.codec_context.name, st.codec_context.pix_fmt
        frames = [(f.time, f.to_ndarray(format="rgb24")) for f in c.decode(video=0)]
    return codec, pix_fmt, frames


def test_recorded_frames_become_a_video_that_decodes_to_them(tmp_path):
    pytest.importorskip("av")
    steps = _framed_store(tmp_path / "store")
    out = tmp_path / "ds"
    rep = _export(tmp_path / "store", out, sessions=["rope-f"], config=dataclasses.replace(SMALL, fps=2))
    assert rep.video_files == 1 and rep.to_json()["video_files"] == 1
    info, data, eps = _load(out)
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    ft = info["features"][VIDEO_KEY]
    assert ft["dtype"] == "video" and ft["shape"] == [48, 64, 3] and ft["names"] == ["height", "width", "channels"]
    assert ft["info"] == {"video.height": 48, "video.width": 64, "video.codec": "h264", "video.pix_fmt": "yuv444p",
                          "video.is_depth_map": False, "video.fps": 2, "video.channels": 3, "has_audio": False}
    assert VIDEO_KEY not in data.column_names  # a video feature is no parquet column
    assert set(data.column_names) == set(info["features"]) - {VIDEO_KEY}
    assert "No video" not in info["deformpam"]["video"] and VIDEO_KEY in (out / "README.md").read_text()
    path = out / info["video_path"].format(video_key=VIDEO_KEY, chunk_index=0, file_index=0)
    assert path.is_file() and list((out / "videos").rglob("*.mp4")) == [path]
    codec, pix_fmt, frames = _decode(path)
    assert (codec, pix_fmt) == ("h264", "yuv444p")
    assert len(frames) == info["total_frames"] == 5
    # episodes: where each one is in the file, in seconds at the dataset's fps
    cols = [f"videos/{VIDEO_KEY}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
    assert [tuple(e[c] for c in cols) for e in eps] == [(0, 0, 0.0, 1.5), (0, 0, 1.5, 2.5)]
    ts = _col(data, info, "timestamp")[:, 0]
    ep_of = _col(data, info, "episode_index")[:, 0]
    for row, (t, rgb) in enumerate(frames):  # the frame of data row r is at from_timestamp + timestamp
        assert t == pytest.approx(eps[ep_of[row]][cols[2]] + ts[row], abs=1e-6)
        e = eps[ep_of[row]]
        want = steps[(e["deformpam/trial"], int(_col(data, info, "frame_index")[row, 0]))].observation.frame.color
        assert rgb.shape == (48, 64, 3)
        assert np.abs(rgb.astype(int) - want.astype(int)).max() <= 3  # lossless in YUV: rounding only
    stats = json.loads((out / "meta/stats.json").read_text())[VIDEO_KEY]
    allpix = np.concatenate([st.observation.frame.color.reshape(-1, 3) for st in steps.values()]) / 255.0
    np.testing.assert_allclose(np.array(stats["mean"]).reshape(3), allpix.mean(axis=0), atol=1e-9)
    assert np.array(stats["std"]).shape == (3, 1, 1) and stats["count"] == [allpix.shape[0]]


def test_video_files_roll_over_at_episode_boundaries(tmp_path, monkeypatch):
    pytest.importorskip("av")
    import sessions.lerobot as lr

    _framed_store(tmp_path / "store", trials=((0, 2), (1, 2), (2, 1)))
    out = tmp_path / "ds"
    rep = _export(tmp_path / "store", out, sessions=["rope-f"], config=dataclasses.replace(SMALL, chunks_size=2))
    assert rep.video_files == 1  # 200 MB: one file
    monkeypatch.setattr(lr, "_MB", 1)  # max_video_file_mb=1 is now 1 byte: every episode fills its file
    out = tmp_path / "ds2"
    rep = _export(tmp_path / "store", out, sessions=["rope-f"],
                  config=dataclasses.replace(SMALL, chunks_size=2, max_video_file_mb=1))
    info, _, eps = _load(out)
    assert rep.video_files == 3 and info["video_files_size_in_mb"] == 1
    where = [(e[f"videos/{VIDEO_KEY}/chunk_index"], e[f"videos/{VIDEO_KEY}/file_index"],
              e[f"videos/{VIDEO_KEY}/from_timestamp"], e[f"videos/{VIDEO_KEY}/to_timestamp"]) for e in eps]
    assert where == [(0, 0, 0.0, 2.0), (0, 1, 0.0, 2.0), (1, 0, 0.0, 1.0)]  # 2 files a chunk
    for (c, f, _, _), e in zip(where, eps, strict=True):
        path = out / info["video_path"].format(video_key=VIDEO_KEY, chunk_index=c, file_index=f)
        assert len(_decode(path)[2]) == e["length"]


def test_no_frames_no_video_feature(recorded, tmp_path):
    root, _ = recorded
    out = tmp_path / "ds"
    rep = _export(root, out, sessions=["rope-a"], config=SMALL)
    info, _, eps = _load(out)
    assert rep.video_files == 0 and not (out / "videos").exists()
    assert info["video_path"] is None and VIDEO_KEY not in info["features"]
    assert not any(k.startswith("videos/") for k in eps[0])
    assert "no exported step has a camera frame" in info["deformpam"]["video"]


def test_mixed_frames_are_refused_unless_no_video(tmp_path):
    _framed_store(tmp_path / "store", frame_at=lambda t, i: (t, i) != (1, 1))
    with pytest.raises(InvalidRecordError, match=r"4 of the 5 exported steps have a camera frame.*rope-f trial 1 "
                                                 r"\(1 of 2\).*--no-video"):
        _export(tmp_path / "store", tmp_path / "ds", sessions=["rope-f"], config=SMALL)
    assert not (tmp_path / "ds").exists()
    rep = _export(tmp_path / "store", tmp_path / "ds", sessions=["rope-f"], config=dataclasses.replace(SMALL, video=False))
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert rep.video_files == 0 and VIDEO_KEY not in info["features"] and "--no-video" in info["deformpam"]["video"]


def test_frames_without_pyav_are_refused_naming_the_fix(tmp_path, monkeypatch):
    import sys

    _framed_store(tmp_path / "store", trials=((0, 1),))
    monkeypatch.setitem(sys.modules, "av", None)  # import av raises ImportError
    with pytest.raises(InvalidRecordError, match=r"needs PyAV.*deformpam\[video\].*--no-video"):
        _export(tmp_path / "store", tmp_path / "ds", sessions=["rope-f"], config=SMALL)
    assert not (tmp_path / "ds").exists()
    rep = _export(tmp_path / "store", tmp_path / "ds", sessions=["rope-f"], config=dataclasses.replace(SMALL, video=False))
    assert rep.video_files == 0 and rep.frames == 1


def test_cli_no_video(tmp_path, capsys):
    pytest.importorskip("av")
    _framed_store(tmp_path / "store", trials=((0, 2),))
    assert main(["sessions", "export", "rope-f", str(tmp_path / "a"), "--format", "lerobot", "--points", "16",
                 "--sessions", str(tmp_path / "store")]) == 0
    assert "as video (1 mp4 file(s))" in capsys.readouterr().out
    assert main(["sessions", "export", "rope-f", str(tmp_path / "b"), "--format", "lerobot", "--points", "16",
                 "--no-video", "--sessions", str(tmp_path / "store")]) == 0
    assert not (tmp_path / "b/videos").exists()
