import json
import pickle

import numpy as np
import pytest
import torch

from deformpam_toys import toy_states
from policy.checkpoint import CheckpointError, load_policy
from policy.config import ModelConfig
from policy.model import DiffusionPolicy


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    pol = DiffusionPolicy("rope", ModelConfig.tiny(), device="cpu", seed=5)
    with torch.no_grad():
        for p in pol.net.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    pol.refresh_id()
    d = tmp_path_factory.mktemp("ckpt")
    mid = pol.save(d, training={"note": "test"})
    return pol, d, mid


@pytest.fixture(scope="module")
def cloud():
    return toy_states("rope", 1, seed=4)[0].points


def _copy(src, dst):
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def test_round_trip_gives_identical_samples(saved, cloud, monkeypatch):
    pol, d, mid = saved
    # Loading must never unpickle.
    def refuse(*a, **k):
        raise AssertionError("unpickling during load")
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    back = DiffusionPolicy.load(d, "rope", device="cpu")
    assert back.model_id == mid == pol.model_id
    a, b = pol.propose(cloud, 8, seed=7), back.propose(cloud, 8, seed=7)
    np.testing.assert_array_equal(a.points, b.points)
    assert a.model_id == b.model_id
    assert back.checkpoint_meta["training"] == {"note": "test"}


def test_checkpoint_files_and_fields(saved):
    _, d, mid = saved
    assert sorted(p.name for p in d.iterdir()) == ["model.safetensors", "policy.json"]
    meta = json.loads((d / "policy.json").read_text())
    for key in ("task", "primitive", "model", "diffusion", "normalization", "weights", "training", "code_version"):
        assert key in meta
    assert meta["model_id"] == mid
    assert meta["normalization"] == {"voxel_size": 0.0035, "xy_scale": 0.4, "n_points": 256, "canonical_yaw": False}


def test_another_task_is_refused(saved):
    _, d, _ = saved
    with pytest.raises(CheckpointError, match="task 'rope', not 'tshirt'.*field 'task'"):
        load_policy(d, task="tshirt")


def test_another_shape_is_refused_naming_the_field(saved):
    _, d, _ = saved
    with pytest.raises(CheckpointError, match=r"field 'model\.d_model' is 32 in the checkpoint, expected 64"):
        load_policy(d, task="rope", model=ModelConfig.tiny(d_model=64))


def test_changed_normalisation_is_refused(saved, tmp_path):
    _, d, _ = saved
    c = _copy(d, tmp_path / "c")
    meta = json.loads((c / "policy.json").read_text())
    meta["normalization"]["voxel_size"] = 0.006
    (c / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"field 'normalization\.voxel_size'"):
        load_policy(c, task="rope")


def test_weights_that_do_not_fit_the_config_are_named(saved, tmp_path):
    _, d, _ = saved
    c = _copy(d, tmp_path / "c")
    other = DiffusionPolicy("rope", ModelConfig.tiny(d_model=64), device="cpu")
    other.save(tmp_path / "o")
    meta = json.loads((c / "policy.json").read_text())
    meta["weights"] = json.loads((tmp_path / "o" / "policy.json").read_text())["weights"]
    (c / "policy.json").write_text(json.dumps(meta))
    (c / "model.safetensors").write_bytes((tmp_path / "o" / "model.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="tensor '.*' has shape"):
        load_policy(c)


def test_truncated_weights_give_a_clear_error(saved, tmp_path):
    _, d, _ = saved
    c = _copy(d, tmp_path / "c")
    blob = (c / "model.safetensors").read_bytes()
    (c / "model.safetensors").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_policy(c)


def test_flipped_byte_is_detected(saved, tmp_path):
    _, d, _ = saved
    c = _copy(d, tmp_path / "c")
    blob = bytearray((c / "model.safetensors").read_bytes())
    blob[-10] ^= 0xFF
    (c / "model.safetensors").write_bytes(bytes(blob))
    with pytest.raises(CheckpointError, match="corrupt: its sha256"):
        load_policy(c)


def test_corrupt_json_and_missing_folder(saved, tmp_path):
    _, d, _ = saved
    c = _copy(d, tmp_path / "c")
    text = (c / "policy.json").read_text()
    (c / "policy.json").write_text(text[: len(text) // 3])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_policy(c)
    with pytest.raises(CheckpointError, match="not a policy checkpoint"):
        load_policy(tmp_path / "nowhere")


def _edit_meta(c, edit):
    meta = json.loads((c / "policy.json").read_text())
    edit(meta)
    (c / "policy.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("ref", ["../../../../etc/hostname", "/etc/hostname", "sub/model.safetensors", "..", "",
                                 "..\\\\model.safetensors", 7])
def test_a_weights_reference_outside_the_folder_is_refused_before_opening(saved, tmp_path, monkeypatch, ref):
    from pathlib import Path

    _, d, _ = saved
    c = _copy(d, tmp_path / "c")
    _edit_meta(c, lambda m: m["weights"].__setitem__("file", ref))
    opened = []
    real = Path.read_bytes
    monkeypatch.setattr(Path, "read_bytes", lambda self: (opened.append(self), real(self))[1])
    with pytest.raises(CheckpointError, match=r"weights\.file.*not a plain file name"):
        load_policy(c)
    assert opened == []


def test_a_weights_link_that_leaves_the_folder_is_refused(saved, tmp_path):
    _, d, _ = saved
    c = _copy(d, tmp_path / "c")
    outside = tmp_path / "elsewhere.safetensors"
    outside.write_bytes((c / "model.safetensors").read_bytes())
    (c / "link.safetensors").symlink_to(outside)
    _edit_meta(c, lambda m: m["weights"].__setitem__("file", "link.safetensors"))
    with pytest.raises(CheckpointError, match="links outside the checkpoint folder"):
        load_policy(c)


@pytest.mark.parametrize("version", [1, 2])
def test_a_missing_model_field_is_refused_by_name(saved, tmp_path, version):
    _, d, _ = saved
    c = _copy(d, tmp_path / "c")

    def edit(m):
        m["format_version"] = version
        del m["model"]["n_tokens"]
    _edit_meta(c, edit)
    with pytest.raises(CheckpointError, match=r"section 'model' lacks field\(s\) \['n_tokens'\]"):
        load_policy(c)


def test_fields_added_later_take_their_legacy_value_only_in_old_files_and_it_is_recorded(tmp_path):
    pol = DiffusionPolicy("rope", ModelConfig.tiny(local_k=0, prediction="epsilon"), device="cpu", seed=1)
    d = tmp_path / "new"
    pol.save(d)
    later = ("local_k", "local_dim", "local_scale", "prediction", "self_condition")

    def strip(m):
        for k in later:
            del m["model"][k]
    _edit_meta(d, strip)
    with pytest.raises(CheckpointError, match="lacks field"):  # a version-2 file writes every field
        load_policy(d)
    _edit_meta(d, lambda m: m.__setitem__("format_version", 1))  # a first-format file predates them
    back = load_policy(d, device="cpu")
    used = back.checkpoint_meta["defaults_used"]["model"]
    assert sorted(used) == sorted(later) and used["local_k"] == 0 and used["prediction"] == "epsilon"
    assert back.model_config.local_k == 0 and back.model_config.prediction == "epsilon"


def test_new_checkpoints_are_written_in_the_current_format(saved):
    from policy.checkpoint import FORMAT_VERSION

    _, d, _ = saved
    meta = json.loads((d / "policy.json").read_text())
    assert meta["format_version"] == FORMAT_VERSION == 2
    assert "defaults_used" not in load_policy(d, device="cpu").checkpoint_meta


def test_the_code_digest_covers_the_model_and_training_modules_only():
    from hardware.version import CodeVersion
    from policy.checkpoint_io import code_version, model_sources

    names = {p.name for p in model_sources()}
    assert {"network.py", "model.py", "config.py", "diffusion.py", "normalize.py", "data.py", "train_sl.py", "dpo.py",
            "explicit.py", "checkpoint_io.py"} <= names
    assert not {n for n in names if n.startswith(("bench", "toy"))} and "__init__.py" not in names
    record = code_version().to_json()
    assert set(record) == {"package", "policy_sources_sha256"}  # the form policy.json has always had
    assert CodeVersion.from_json(record).sources == "policy"


def test_shipped_checkpoints_still_load_with_their_recorded_identity():
    from policy.shipped import shipped_checkpoints, shipped_tasks

    assert set(shipped_tasks()) == {"tshirt", "rope", "granular"}
    for task in ("tshirt", "rope", "granular"):
        for d in shipped_checkpoints(task).values():
            recorded = json.loads((d / "policy.json").read_text())
            pol = load_policy(d, task, device="cpu")
            assert pol.model_id == recorded["model_id"] and pol.checkpoint_meta["code_version"] == recorded["code_version"]


def test_shipped_heatmap_checkpoints_load_and_the_dpo_names_its_reference():
    from policy.heatmap import BEST_OF
    from policy.shipped import shipped_checkpoints, shipped_methods

    for task in ("tshirt", "rope", "granular"):
        methods = shipped_methods(task)
        if "heatmap" not in methods:
            continue
        dirs = shipped_checkpoints(task, "heatmap-pam" if "heatmap-pam" in methods else "heatmap")
        pols = {r: load_policy(d, task, device="cpu") for r, d in dirs.items()}
        for r, pol in pols.items():
            assert pol.head == "heatmap" and pol.model_id == json.loads((dirs[r] / "heatmap.json").read_text())["model_id"]
        if "heatmap-dpo" in pols:
            assert pols["heatmap-dpo"].checkpoint_meta["training"]["sl_model_id"] == pols["heatmap"].model_id
        assert pols["heatmap"].heatmap_config.best_of == BEST_OF.get(task, 0)  # what was measured for the task


def test_shipping_a_heatmap_head_alone_removes_a_dpo_finetune_of_another_head(tmp_path, monkeypatch):
    """A DPO finetune names its reference head: left beside a newly shipped head it would be refused at use."""
    import pytest

    from hardware.errors import UsageError
    from policy import shipped

    monkeypatch.setattr(shipped, "ROOT", tmp_path / "shipped")
    src = {}
    for name in ("hm", "dpo", "empty"):
        src[name] = tmp_path / name
        src[name].mkdir()
        if name != "empty":
            (src[name] / "heatmap.json").write_text("{}")
    shipped.ship_heatmap("rope", src["hm"], src["dpo"])
    assert shipped.shipped_methods("rope") == ["heatmap", "heatmap-pam"]
    shipped.ship_heatmap("rope", src["hm"])
    assert shipped.shipped_methods("rope") == ["heatmap"]
    with pytest.raises(UsageError, match="holds no heatmap checkpoint"):
        shipped.ship_heatmap("rope", src["hm"], src["empty"])
    assert shipped.shipped_methods("rope") == ["heatmap"]  # refused before anything was copied
