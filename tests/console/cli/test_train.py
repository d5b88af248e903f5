"""``deformpam train dpo`` / ``train reward`` end to end: a store of ranking-mode sessions, a tiny SL
checkpoint, the CLI, and the checkpoints it writes."""

from __future__ import annotations

import json

import pytest

from console.cli import main
from deformpam_toys import toy_states
from policy.checkpoint import load_policy
from policy.config import ModelConfig
from policy.explicit import ExplicitRewardModel
from policy.train_sl import TrainConfig, train
from sessions import StepKey, open_store
from sessions.synthetic import synthetic_step

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def sl_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sl")
    train(toy_states("rope", 4, n_points=300, seed=0), "rope", out,
          TrainConfig(epochs=1, batch_size=4, model=ModelConfig.tiny(), val_fraction=0.0, progress=False,
                      device="cpu"))
    return out


def fill(root, mode="ranking", trials=3, steps=3, annotate=True, task="rope"):
    """A store with one session of synthetic steps (ranking annotations with random cuts: some give no pair)."""
    store = open_store(root)
    info = store.create_session(task, mode, "alice")
    for t in range(trials):
        store.start_trial(info.id, seed=t)
        for i in range(steps):
            store.record_step(info.id, synthetic_step(task, t, i, n_points=300, with_annotations=annotate))
        store.end_trial(info.id, t, "max_steps")
    return store, info


def run_json(argv, capsys) -> tuple[dict, str]:
    assert main(argv) == 0
    cap = capsys.readouterr()
    return json.loads(cap.out), cap.err


def test_train_dpo_then_resume_then_start_over(sl_dir, tmp_path, capsys):
    store, info = fill(tmp_path / "store")
    lost = store.read_step(StepKey(info.id, 1, 1), load_observation=False)
    (store.root / lost.blob).unlink()  # one state's cloud is gone: skipped and named
    store.close()
    out = tmp_path / "dpo"
    base = ["train", "dpo", "--task", "rope", "--sl", str(sl_dir), "--data", str(tmp_path / "store"), "--out", str(out),
            "--device", "cpu", "--batch-size", "4", "--json"]
    summary, err = run_json([*base, "--epochs", "2", "--beta", "2.5", "--loss", "paper"], capsys)
    assert "skipped" in err and "missing" in err and "8 ranked states" in err
    sl = load_policy(sl_dir, device="cpu")
    dpo = load_policy(out, device="cpu")
    training = dpo.checkpoint_meta["training"]
    assert training["stage"] == "dpo" and training["reference_model_id"] == sl.model_id == summary["reference_model_id"]
    assert training["beta"] == 2.5 and training["beta_t"] == 2.5 * sl.diffusion_config.train_steps
    assert training["loss_form"] == "sigmoid" and summary["model_id"] == dpo.model_id
    assert summary["epochs"] == 2 and summary["resumed_from_epoch"] is None
    assert summary["states_train"] + summary["states_val"] + summary["states_without_pairs"] == 8
    assert (out / "dpo.png").stat().st_size > 1000 and (out / "train_state.safetensors").is_file()

    # The same command with more epochs continues; another β is refused naming the field.
    more, err = run_json([*base, "--epochs", "3", "--beta", "2.5", "--loss", "paper"], capsys)
    assert more["resumed_from_epoch"] == 2 and more["epochs"] == 3 and more["history"][:2] == summary["history"]
    assert "resumed from epoch 2" in err
    assert main([*base, "--epochs", "4", "--loss", "paper"]) == 2
    assert "field 'config.beta'" in capsys.readouterr().err
    fresh, _ = run_json([*base, "--epochs", "1", "--no-resume"], capsys)
    assert fresh["resumed_from_epoch"] is None and fresh["epochs"] == 1 and fresh["loss_form"] == "logsigmoid"


def test_train_reward_writes_a_head_on_the_sl_model(sl_dir, tmp_path, capsys):
    fill(tmp_path / "store")[0].close()
    out = tmp_path / "reward"
    summary, _ = run_json(["train", "reward", "--task", "rope", "--sl", str(sl_dir), "--data", str(tmp_path / "store"),
                           "--out", str(out), "--epochs", "2", "--lr", "0.01", "--max-pairs", "3", "--device", "cpu",
                           "--json"], capsys)
    head = ExplicitRewardModel.load(out, device="cpu")
    assert head.sl_model_id == load_policy(sl_dir, device="cpu").model_id == summary["sl_model_id"]
    assert head.model_id == summary["model_id"] and summary["epochs"] == 2
    assert summary["config"]["lr"] == 0.01 and summary["config"]["pairs"]["max_per_state"] == 3
    groups = summary["pair_groups"]
    assert 0 < groups["ranked"] + groups["ranked>unrankable"] + groups["a0"] <= 3 * summary["states_train"]
    assert (out / "reward.png").stat().st_size > 1000


@pytest.mark.parametrize("stage", ["dpo", "reward"])
def test_no_ranked_states_is_a_clear_error(stage, sl_dir, tmp_path, capsys):
    fill(tmp_path / "store", mode="guided", annotate=False)[0].close()
    rc = main(["train", stage, "--task", "rope", "--sl", str(sl_dir), "--data", str(tmp_path / "store"),
               "--out", str(tmp_path / "out"), "--device", "cpu"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "no ranked 'rope' states" in err and "--mode ranking" in err
    assert not (tmp_path / "out").exists()


def test_an_sl_checkpoint_of_another_task_is_refused(sl_dir, tmp_path, capsys):
    fill(tmp_path / "store", task="tshirt")[0].close()
    rc = main(["train", "dpo", "--task", "tshirt", "--sl", str(sl_dir), "--data", str(tmp_path / "store"),
               "--out", str(tmp_path / "out")])
    assert rc == 2 and "is a 'rope' policy, not a 'tshirt' one" in capsys.readouterr().err


@pytest.mark.parametrize("stage,words", [("dpo", ["reference", "resum", "sigmoid", "torchrun"]),
                                         ("reward", ["Bradley-Terry", "encoder", "Not resumable"])])
def test_help_explains(stage, words, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", stage, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for w in [*words, "--sl", "--data", "--out", "--max-pairs"]:
        assert w in out, w


def test_train_heatmap_dpo_finetunes_a_heatmap_head_and_refuses_a_diffusion_one(sl_dir, tmp_path, capsys):
    from policy.heatmap import HeatmapTrainConfig, train_heatmap

    hm = tmp_path / "hm"
    train_heatmap(toy_states("rope", 4, n_points=300, seed=0), "rope", hm,
                  HeatmapTrainConfig(epochs=1, batch_size=4, model=ModelConfig.tiny(), val_fraction=0.0,
                                     progress=False, device="cpu"))
    fill(tmp_path / "store")[0].close()
    summary, _ = run_json(["train", "heatmap-dpo", "--task", "rope", "--sl", str(hm), "--data", str(tmp_path / "store"),
                           "--out", str(tmp_path / "dpo"), "--epochs", "1", "--json"], capsys)
    dpo = load_policy(tmp_path / "dpo", device="cpu")
    assert summary["stage"] == "dpo" and summary["head"] == "heatmap" and summary["steps"] >= 1
    assert dpo.checkpoint_meta["training"]["sl_model_id"] == load_policy(hm, device="cpu").model_id
    rc = main(["train", "heatmap-dpo", "--task", "rope", "--sl", str(sl_dir), "--data", str(tmp_path / "store"),
               "--out", str(tmp_path / "dpo2")])
    assert rc == 2 and "is a diffusion policy" in capsys.readouterr().err
