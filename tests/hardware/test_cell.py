"""The cell file: the shipped default, its schema and its errors."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

import hardware
from hardware.cell import cell_from_dict, default_cell_path, load_cell
from hardware.errors import CellConfigError
from hardware.primitives import PrimitiveKind
from hardware.sim.camera import DEFAULT_CAMERA_SPEC
from hardware.tasks import TABLE


def raw() -> dict:
    with open(default_cell_path(), "rb") as f:
        return tomllib.load(f)


def test_default_cell_ships_inside_the_package():
    path = default_cell_path()
    assert path.exists() and path.suffix == ".toml"
    assert Path(hardware.__file__).parent in path.parents


def test_default_cell_describes_two_pandas_a_table_and_the_fake_camera():
    cell = load_cell()
    assert cell.arm_names == ("left", "right")
    left, right = cell.arms
    assert left.base_xyz[0] < 0 < right.base_xyz[0]
    assert left.base_xyz[1] < 0 and right.base_xyz[1] < 0  # the robots' (and camera's) -y half
    assert left.urdf == right.urdf == "franka_panda/panda.urdf"
    assert len(left.joints) == len(left.home) == 7
    assert cell.table.size == (TABLE.size[0], TABLE.size[1]) and cell.table.top_z == TABLE.hi[2]
    assert cell.camera.spec == DEFAULT_CAMERA_SPEC
    assert cell.robot_driver == "fake" and cell.camera.driver == "fake"


def test_clearances_and_tools_follow_the_paper():
    cell = load_cell()
    c = cell.clearance
    assert c.arm_table == 0.04 and c.arm_table_for("rope") == 0.06 and c.arm_table_for("tshirt") == 0.04
    assert c.arm_arm == 0.06
    assert cell.tool_for(PrimitiveKind.SWEEP).kind == "board"
    assert cell.tool_for(PrimitiveKind.PICK_PLACE).kind == "gripper"
    assert cell.tool_for(PrimitiveKind.FLING).kind == "gripper"


def test_round_trip_through_toml_gives_an_equal_cell():
    cell = load_cell()
    again = cell_from_dict(tomllib.loads(cell.to_toml()))
    assert again == cell


def test_a_cell_file_path_is_read_like_the_default(tmp_path):
    d = raw()
    d["arms"][0]["base_xyz"] = [-0.65, -0.1, 0.0]
    import tomli_w

    p = tmp_path / "mine.toml"
    p.write_text(tomli_w.dumps(d))
    cell = load_cell(p)
    assert cell.arm("left").base_xyz == (-0.65, -0.1, 0.0) and cell.source == str(p)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda d: d.pop("arms"), "missing key 'arms'"),
    (lambda d: d["arms"].pop(), "exactly two"),
    (lambda d: d["primitive_tools"].update(sweep="broom"), "unknown tool 'broom'"),
    (lambda d: d["tools"]["board"].update(kind="spatula"), "'gripper' or 'board'"),
    (lambda d: d["arms"][0]["workspace"].update(lo=[1, 1, 1]), "lo < hi"),
    (lambda d: d["clearance"].update(arm_arm=-0.01), "clearance.arm_arm"),
    (lambda d: d["arms"][0].update(home=[0.0, 1.0]), "must be 7 finite numbers"),
    (lambda d: d["camera"].update(camera_to_world=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
     "orthonormal"),
])
def test_bad_cell_files_name_the_problem(edit, message):
    d = raw()
    edit(d)
    with pytest.raises(CellConfigError, match=message):
        cell_from_dict(d)


def test_missing_or_broken_files_are_cell_errors(tmp_path):
    with pytest.raises(CellConfigError, match="not found"):
        load_cell(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("this is = = not toml")
    with pytest.raises(CellConfigError, match="not valid TOML"):
        load_cell(bad)
