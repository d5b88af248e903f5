"""policy.config.to_dict / from_dict: the one (de)serialiser of every config dataclass."""

from __future__ import annotations

import dataclasses
import json

import pytest

from policy.config import LEGACY_VALUES, DiffusionConfig, ModelConfig, from_dict, read_config, to_dict
from policy.data import AugmentConfig
from policy.dpo import DPOConfig
from policy.explicit import RewardConfig
from policy.normalize import Normalizer
from policy.pairs import PairConfig
from policy.train_sl import TrainConfig

CONFIGS = [
    ModelConfig.tiny(grid=(8, 8, 4)),
    DiffusionConfig(inference_steps=20, timestep_spacing="trailing"),
    TrainConfig(epochs=3, lr=1e-3, betas=(0.8, 0.9), model=ModelConfig.small(), diffusion=DiffusionConfig(),
                augment=AugmentConfig(rotate_deg=0.0), init_from="runs/sl"),
    TrainConfig(),
    DPOConfig(epochs=5, pairs=PairConfig(max_per_state=4), augment=AugmentConfig(translate_m=0.02)),
    RewardConfig(pairs=PairConfig(), augment=AugmentConfig(), grad_clip=None),
]


def old_form(cfg) -> str:
    """What the earlier writers put on disk: dataclasses.asdict, top-level tuples as lists, json.dumps."""
    return json.dumps({k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()},
                      indent=2)


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: type(c).__name__)
def test_every_config_round_trips_through_json_and_writes_what_it_always_wrote(cfg):
    text = json.dumps(to_dict(cfg), indent=2)
    assert text == old_form(cfg)  # on disk, byte for byte
    assert from_dict(type(cfg), json.loads(text)) == cfg  # nested configs and tuples rebuilt


def test_the_normalizer_is_written_as_before():
    n = Normalizer(voxel_size=0.0035, xy_scale=0.3, n_points=1024, canonical_yaw=True)
    assert to_dict(n) == {"voxel_size": 0.0035, "xy_scale": 0.3, "n_points": 1024, "canonical_yaw": True}


def test_a_field_added_later_reads_as_the_value_the_old_code_behaved_as_at_every_level():
    model = to_dict(ModelConfig.tiny())
    for k in LEGACY_VALUES["ModelConfig"]:
        model.pop(k)
    train = to_dict(TrainConfig(model=ModelConfig.tiny()))
    for k in LEGACY_VALUES["TrainConfig"]:
        train.pop(k)
    train["model"] = model
    cfg = from_dict(TrainConfig, train)
    assert cfg.noise_draws == 1 and cfg.low_noise_weight == 1.0
    assert cfg.model.local_k == 0 and cfg.model.prediction == "epsilon" and cfg.model.canonical_yaw is False
    assert isinstance(cfg.model.grid, tuple) and isinstance(cfg.betas, tuple)


def test_unknown_fields_are_refused_and_a_strict_read_names_missing_ones():
    with pytest.raises(ValueError, match=r"DPOConfig does not have field\(s\) \['temperature'\]"):
        from_dict(DPOConfig, {"temperature": 1.0})
    with pytest.raises(ValueError, match=r"PairConfig does not have field\(s\) \['x'\]"):
        from_dict(DPOConfig, {"pairs": {"x": 1}})
    data = to_dict(ModelConfig())
    data.pop("local_k")
    with pytest.raises(ValueError, match=r"section 'model' lacks field\(s\) \['local_k'\]"):
        read_config(ModelConfig, data, "model", legacy=False)
    cfg, used = read_config(ModelConfig, data, "model", legacy=True)
    assert cfg.local_k == 0 and used == {"local_k": 0}
