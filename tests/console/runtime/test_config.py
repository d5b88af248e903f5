"""``RunConfig``: what ``deformpam run`` and ``demo`` launch the console or a headless run with, checked once."""

import dataclasses
from pathlib import Path

import pytest

from console.runtime.config import PROPOSING_MODES, RunConfig
from sessions import SessionMode


def test_the_mode_is_the_session_mode_and_the_config_is_frozen():
    cfg = RunConfig(task="rope", mode="guided")
    assert cfg.mode is SessionMode.GUIDED and cfg.checkpoints == {} and cfg.method_name is None
    assert cfg.build_method() is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3  # type: ignore[misc]
    with pytest.raises(ValueError, match="unknown mode 'sideways'"):
        RunConfig(task="rope", mode="sideways")


@pytest.mark.parametrize("mode", PROPOSING_MODES)
def test_a_mode_that_decides_on_proposals_needs_a_policy(mode):
    with pytest.raises(ValueError, match=f"--mode {mode} needs --policy CKPT"):
        RunConfig(task="rope", mode=mode)


def test_a_method_needs_its_checkpoints_and_no_others():
    with pytest.raises(ValueError, match="--method random needs checkpoints"):
        RunConfig(task="rope", mode="guided", method="random")
    with pytest.raises(ValueError, match=r"method 'sl' uses the checkpoints \['sl'\]; also given: \['reward'\]"):
        RunConfig(task="rope", mode="autonomous", policy=Path("sl"), reward=Path("r"), method="sl")


def test_the_checkpoints_name_the_method_when_none_is_given():
    sl = Path("sl")
    assert RunConfig(task="rope", mode="ranking", policy=sl).method_name == "sl"
    assert RunConfig(task="rope", mode="ranking", policy=sl, dpo=Path("d")).method_name == "deformpam"
    assert RunConfig(task="rope", mode="ranking", policy=sl, reward=Path("r")).method_name == "sl+explicit-ras"
    assert RunConfig(task="rope", mode="ranking", sl_sl=Path("s")).method_name == "sl+sl"
    cfg = RunConfig(task="rope", mode="autonomous", policy=sl, dpo=Path("d"), method="dpo+implicit-ras")
    assert cfg.method_name == "dpo+implicit-ras" and cfg.checkpoints == {"sl": sl, "dpo": Path("d")}
