"""The README's path at toy scale: collect with the expert, train SL, run the policy autonomously."""

import json

from console.cli import main
from sessions import open_store


def test_collect_train_and_run(tmp_path, capsys):
    root, ck = str(tmp_path / "s"), tmp_path / "ck"
    assert main(["run", "--task", "rope", "--mode", "guided", "--headless", "--states", "4",
                 "--sessions", root, "--json"]) == 0
    collected = json.loads(capsys.readouterr().out)
    assert len(collected["steps"]) == 4
    assert main(["train", "sl", "--task", "rope", "--data", root, "--out", str(ck), "--epochs", "2", "--model", "tiny",
                 "--fidelity-every", "1", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    meta = json.loads((ck / "policy.json").read_text())
    assert meta["task"] == "rope" and (ck / "model.safetensors").stat().st_size > 0
    assert meta["model"]["n_points"] == 256 and meta["model"]["canonical_yaw"]  # the tiny preset, for the rope
    assert summary["config"]["noise_draws"] == 4
    hist = json.loads((ck / "train_state.json").read_text())["history"]
    assert [h["epoch"] for h in hist] == [1, 2] and all(0.0 <= h["within_2cm"] <= 1.0 for h in hist)
    assert main(["run", "--task", "rope", "--mode", "autonomous", "--policy", str(ck), "--headless", "--steps", "1",
                 "--sessions", root, "--json"]) == 0
    run = json.loads(capsys.readouterr().out)
    store = open_store(root)
    info = store.get_session(run["session"])
    assert info.mode.value == "autonomous" and info.policy["sl"] == meta["model_id"]
    step = next(iter(store.steps(run["session"]))).record
    assert len(step.candidates) == 8 and step.safety


def test_collect_train_a_heatmap_head_and_run_it(tmp_path, capsys):
    """The other stage-1 head goes the same way: `train heatmap`, then `run --policy` proposes with it."""
    root, ck = str(tmp_path / "s"), tmp_path / "hm"
    assert main(["run", "--task", "rope", "--mode", "guided", "--headless", "--states", "3",
                 "--sessions", root, "--json"]) == 0
    capsys.readouterr()
    assert main(["train", "heatmap", "--task", "rope", "--data", root, "--out", str(ck), "--epochs", "2",
                 "--model", "tiny", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    meta = json.loads((ck / "heatmap.json").read_text())
    assert summary["head"] == meta["head"] == "heatmap" and summary["steps"] == 2
    assert meta["heatmap"]["best_of"] == 32  # the rope's default (decision 0097)
    assert meta["model"]["n_points"] == 256 and not (ck / "policy.json").exists()
    assert main(["run", "--task", "rope", "--mode", "autonomous", "--policy", str(ck), "--headless", "--steps", "1",
                 "--sessions", root, "--json"]) == 0
    run = json.loads(capsys.readouterr().out)
    store = open_store(root)
    assert store.get_session(run["session"]).policy["sl"] == meta["model_id"]
    step = next(iter(store.steps(run["session"]))).record
    assert len(step.candidates) == 8 and step.safety
    store.close()
    # its SL+SL: the oracle ranks the head's own proposals and marks a0 there; --with-stage2-a0 adds those states
    assert main(["run", "--task", "rope", "--mode", "ranking", "--policy", str(ck), "--headless", "--states", "2",
                 "--sessions", root, "--json"]) == 0
    capsys.readouterr()
    trained = {}
    for flag in ([], ["--with-stage2-a0"]):
        assert main(["train", "heatmap", "--task", "rope", "--data", root, "--out", str(tmp_path / f"hm{len(flag)}"),
                     "--epochs", "1", "--model", "tiny", "--json", *flag]) == 0
        trained[bool(flag)] = json.loads(capsys.readouterr().out)
    assert trained[True]["states_train"] + trained[True]["states_val"] == (
        trained[False]["states_train"] + trained[False]["states_val"] + 2)
    # the rope's circle goes with the rope, so its states may be mirrored; a0 may weigh more than the rest
    assert main(["train", "heatmap", "--task", "rope", "--data", root, "--out", str(tmp_path / "hm-mirror"),
                 "--epochs", "1", "--model", "tiny", "--mirror", "--a0-weight", "0.5", "--best-of", "0", "--json"]) == 0
    config = json.loads(capsys.readouterr().out)["config"]
    assert config["augment"]["mirror_x"] is True and config["a0_weight"] == 0.5
    assert json.loads((tmp_path / "hm-mirror" / "heatmap.json").read_text())["heatmap"]["best_of"] == 0


def test_recorded_frames_become_the_exports_video(tmp_path, capsys):
    """`run --record-frames` keeps each step's RGB-D frame; the LeRobot export then writes them as video."""
    import pytest

    av = pytest.importorskip("av")
    root, ds = str(tmp_path / "s"), tmp_path / "ds"
    assert main(["run", "--task", "rope", "--mode", "guided", "--headless", "--states", "2", "--record-frames",
                 "--sessions", root, "--json"]) == 0
    session = json.loads(capsys.readouterr().out)["session"]
    store = open_store(root, create=False)
    frames = [s.record.observation.frame for s in store.steps(session, load_observation=True)]
    assert len(frames) == 2 and all(f is not None for f in frames)
    store.close()
    assert main(["sessions", "export", session, str(ds), "--format", "lerobot", "--points", "64",
                 "--sessions", root]) == 0
    videos = sorted(ds.glob("videos/observation.images.color/chunk-*/file-*.mp4"))
    assert len(videos) == 1
    with av.open(str(videos[0])) as container:
        decoded = [f for f in container.decode(video=0)]
    assert len(decoded) == 2 and (decoded[0].height, decoded[0].width) == frames[0].color.shape[:2]
