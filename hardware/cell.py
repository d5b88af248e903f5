"""The cell description: arms, tools, table, camera, clearances, read from one TOML file.

Everything that differs between two physical cells lives in the cell file, so the safety
checker, the fake robot, the real drivers and the camera all read the same numbers. The
default cell ships as ``hardware/cells/default.toml``; ``load_cell()`` reads it, or any path.
A session records ``CellConfig.to_dict()`` so a run can be replayed against its own cell.
"""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from hardware.camera_spec import CameraSpec, look_at
from hardware.cloud import CameraIntrinsics
from hardware.errors import CellConfigError
from hardware.geometry import Box
from hardware.primitives import PrimitiveKind

DEFAULT_CELL_NAME = "default"


@dataclass(frozen=True)
class TableConfig:
    """The table top: ``size`` (x, y) metres centred on the world origin, top at ``top_z``.
    ``thickness`` is the collision slab under the top; ``height`` is the top above the floor."""

    size: tuple[float, float] = (1.6, 1.2)
    top_z: float = 0.0
    thickness: float = 0.04
    height: float = 0.75

    @property
    def box(self) -> Box:
        """The top as a flat box (z = top_z)."""
        hx, hy = self.size[0] / 2, self.size[1] / 2
        return Box((-hx, -hy, self.top_z), (hx, hy, self.top_z))


@dataclass(frozen=True)
class Clearances:
    """Minimum distances (m) the checker keeps along every trajectory.

    arm_table: arm links (the tool excluded) above the table; ``arm_table_by_task`` overrides
    it per task name (the rope's 6 cm). arm_arm: anything of one arm to anything of the other.
    self_collision: non-adjacent links of one arm. tool_table_free / tool_table_contact: the tool above
    the table in free space / on straight-line contact moves (0 = may touch, never penetrate).
    """

    arm_table: float = 0.04
    arm_arm: float = 0.06
    self_collision: float = 0.005
    tool_table_free: float = 0.02
    tool_table_contact: float = 0.0
    arm_table_by_task: dict[str, float] = field(default_factory=lambda: {"rope": 0.06})

    def arm_table_for(self, task_name: str | None) -> float:
        return float(self.arm_table_by_task.get(task_name or "", self.arm_table))


@dataclass(frozen=True)
class Limits:
    """Kinematic limits: joint margin (rad), IK tolerances (m, rad), speed, Cartesian step (m)."""

    joint_margin: float = 0.05
    ik_position_tolerance: float = 0.002
    ik_orientation_tolerance: float = 0.035
    velocity_scale: float = 0.5
    acceleration: float = 2.0
    cartesian_step: float = 0.03


@dataclass(frozen=True)
class PlannerConfig:
    """OMPL settings: algorithm, margin (m) added to the clearances while planning (so the certified
    re-check of the path rarely fails), attempts, RNG seed, and the budget of one query.

    max_checks: validity checks per query; a query that has not found a path by then fails. The budget
    is counted in work, not seconds, so a verdict is the same on a busy machine as on a quiet one (with a
    2 s limit a loaded machine refused plans a quiet one found). Every path the fuzz test planned took
    at most ~2,000 checks (docs/BENCHMARKS.md). time_limit (s): only a guard against a hang."""

    algorithm: str = "RRTConnect"
    time_limit: float = 60.0
    validity_margin: float = 0.01
    attempts: int = 3
    seed: int = 0
    max_checks: int = 10_000


@dataclass(frozen=True)
class ToolConfig:
    """An end-of-arm tool. kind: "gripper" or "board".

    tcp_offset: metres from the hand frame along its z axis to the tool centre point (the
    fingertips' lowest point; the board's bottom edge). grasp_depth: how far below an action
    point's z the gripper closes. size: the board's (width, thickness, height), metres.
    """

    name: str
    kind: str
    tcp_offset: float
    grasp_depth: float = 0.0
    size: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ArmConfig:
    """One arm: URDF (relative to pybullet_data or absolute), base pose, the hand link, the
    seven arm joints and the finger joints by name, the home configuration (rad) and the
    box (world frame) its tool centre point must stay in."""

    name: str
    urdf: str
    base_xyz: tuple[float, float, float]
    base_rpy: tuple[float, float, float]
    ee_link: str
    joints: tuple[str, ...]
    fingers: tuple[str, ...]
    home: tuple[float, ...]
    workspace: Box
    serial: str = ""

    @property
    def base_quaternion(self) -> tuple[float, float, float, float]:
        """Base orientation as an (x, y, z, w) quaternion, the pybullet convention."""
        return _quat_from_rpy(self.base_rpy)


@dataclass(frozen=True)
class CameraConfig:
    """The camera: driver name, serial, and its ``CameraSpec`` (intrinsics + extrinsics)."""

    driver: str = "fake"
    serial: str = ""
    spec: CameraSpec = CameraSpec()


@dataclass(frozen=True)
class CellConfig:
    """A whole cell. ``arms`` are ordered left (-x) then right (+x)."""

    name: str
    arms: tuple[ArmConfig, ...]
    tools: dict[str, ToolConfig]
    primitive_tools: dict[PrimitiveKind, str]
    table: TableConfig = TableConfig()
    clearance: Clearances = Clearances()
    limits: Limits = Limits()
    planner: PlannerConfig = PlannerConfig()
    robot_driver: str = "fake"
    camera: CameraConfig = CameraConfig()
    source: str = field(default="", compare=False)

    def arm(self, name: str) -> ArmConfig:
        for a in self.arms:
            if a.name == name:
                return a
        raise CellConfigError(f"cell '{self.name}' has no arm {name!r}; arms: {[a.name for a in self.arms]}")

    @property
    def arm_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.arms)

    def tool_for(self, primitive: PrimitiveKind) -> ToolConfig:
        return self.tools[self.primitive_tools[PrimitiveKind(primitive)]]

    def to_dict(self) -> dict[str, Any]:
        """A TOML-serialisable dict that ``cell_from_dict`` reads back to an equal config."""
        cam = self.camera.spec
        return {
            "name": self.name,
            "version": 1,
            "table": {"size": list(self.table.size), "top_z": self.table.top_z,
                      "thickness": self.table.thickness, "height": self.table.height},
            "clearance": {k: v for k, v in asdict(self.clearance).items()},
            "limits": asdict(self.limits),
            "planner": asdict(self.planner),
            "robot": {"driver": self.robot_driver},
            "camera": {"driver": self.camera.driver, "serial": self.camera.serial,
                       **{k: getattr(cam.intrinsics, k) for k in ("width", "height", "fx", "fy", "cx", "cy")},
                       "camera_to_world": [list(r) for r in cam.camera_to_world]},
            "primitive_tools": {k.value: v for k, v in self.primitive_tools.items()},
            "tools": {n: {"kind": t.kind, "tcp_offset": t.tcp_offset, "grasp_depth": t.grasp_depth,
                          "size": list(t.size)} for n, t in self.tools.items()},
            "arms": [{"name": a.name, "urdf": a.urdf, "base_xyz": list(a.base_xyz), "base_rpy": list(a.base_rpy),
                      "ee_link": a.ee_link, "joints": list(a.joints), "fingers": list(a.fingers),
                      "home": list(a.home), "workspace": {"lo": list(a.workspace.lo), "hi": list(a.workspace.hi)},
                      "serial": a.serial} for a in self.arms],
        }

    def to_toml(self) -> str:
        import tomli_w

        return tomli_w.dumps(self.to_dict())


def _quat_from_rpy(rpy) -> tuple[float, float, float, float]:
    r, p, y = (float(v) / 2 for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return (float(sr * cp * cy - cr * sp * sy), float(cr * sp * cy + sr * cp * sy),
            float(cr * cp * sy - sr * sp * cy), float(cr * cp * cy + sr * sp * sy))


# ------------------------------------------------------------------------------- parsing
def _get(d: dict, key: str, where: str, default: Any = ..., kind: type | tuple = object) -> Any:
    if key not in d:
        if default is ...:
            raise CellConfigError(f"cell file: missing key '{where}.{key}'" if where else f"cell file: missing key '{key}'")
        return default
    v = d[key]
    if kind is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if kind is not object and not isinstance(v, kind):
        raise CellConfigError(f"cell file: '{where}.{key}' must be {getattr(kind, '__name__', kind)}, got {v!r}")
    return v


def _vec(d: dict, key: str, where: str, n: int, default: Any = ...) -> tuple[float, ...]:
    v = _get(d, key, where, default)
    try:
        arr = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise CellConfigError(f"cell file: '{where}.{key}' must be a list of {n} numbers, got {v!r}") from None
    if len(arr) != n or not all(np.isfinite(arr)):
        raise CellConfigError(f"cell file: '{where}.{key}' must be {n} finite numbers, got {v!r}")
    return arr


def _positive(value: float, where: str, allow_zero: bool = False) -> float:
    if not np.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise CellConfigError(f"cell file: '{where}' must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return float(value)


def _parse_camera(d: dict) -> CameraConfig:
    k = CameraIntrinsics(
        width=int(_get(d, "width", "camera", 640, int)), height=int(_get(d, "height", "camera", 480, int)),
        fx=_get(d, "fx", "camera", 600.0, float), fy=_get(d, "fy", "camera", 600.0, float),
        cx=_get(d, "cx", "camera", 319.5, float), cy=_get(d, "cy", "camera", 239.5, float))
    if "camera_to_world" in d:
        pose = np.asarray(d["camera_to_world"], dtype=np.float64)
    else:
        pose = look_at(_vec(d, "eye", "camera", 3, (0.0, -0.95, 1.2)), _vec(d, "target", "camera", 3, (0.0, 0.0, 0.0)))
    try:
        spec = CameraSpec(k, pose)
    except ValueError as exc:
        raise CellConfigError(f"cell file: camera extrinsics: {exc}") from None
    return CameraConfig(str(_get(d, "driver", "camera", "fake", str)), str(_get(d, "serial", "camera", "", str)), spec)


def _parse_tool(name: str, d: dict) -> ToolConfig:
    where = f"tools.{name}"
    kind = _get(d, "kind", where, kind=str)
    if kind not in ("gripper", "board"):
        raise CellConfigError(f"cell file: '{where}.kind' must be 'gripper' or 'board', got {kind!r}")
    size = _vec(d, "size", where, 3, (0.0, 0.0, 0.0))
    if kind == "board":
        for v, n in zip(size, ("width", "thickness", "height"), strict=True):
            _positive(v, f"{where}.size {n}")
    return ToolConfig(name, kind, _positive(_get(d, "tcp_offset", where, kind=float), f"{where}.tcp_offset"),
                      _positive(_get(d, "grasp_depth", where, 0.0, float), f"{where}.grasp_depth", True), size)


def _parse_arm(i: int, d: dict) -> ArmConfig:
    where = f"arms[{i}]"
    joints = tuple(_get(d, "joints", where, kind=list))
    home = _vec(d, "home", where, len(joints))
    ws = _get(d, "workspace", where, kind=dict)
    lo, hi = _vec(ws, "lo", f"{where}.workspace", 3), _vec(ws, "hi", f"{where}.workspace", 3)
    if not all(a < b for a, b in zip(lo, hi, strict=True)):
        raise CellConfigError(f"cell file: '{where}.workspace' needs lo < hi on every axis, got lo={lo} hi={hi}")
    return ArmConfig(
        name=_get(d, "name", where, kind=str), urdf=_get(d, "urdf", where, kind=str),
        base_xyz=_vec(d, "base_xyz", where, 3), base_rpy=_vec(d, "base_rpy", where, 3, (0.0, 0.0, 0.0)),
        ee_link=_get(d, "ee_link", where, kind=str), joints=tuple(str(j) for j in joints),
        fingers=tuple(str(f) for f in _get(d, "fingers", where, [], list)), home=home,
        workspace=Box(lo, hi), serial=str(_get(d, "serial", where, "", str)))


def cell_from_dict(d: dict, source: str = "") -> CellConfig:
    """Build and validate a ``CellConfig`` from a parsed cell file."""
    t = _get(d, "table", "", {}, dict)
    table = TableConfig(_vec(t, "size", "table", 2, (1.6, 1.2)), _get(t, "top_z", "table", 0.0, float),
                        _positive(_get(t, "thickness", "table", 0.04, float), "table.thickness"),
                        _positive(_get(t, "height", "table", 0.75, float), "table.height"))
    c = _get(d, "clearance", "", {}, dict)
    by_task = {str(k): _positive(float(v), f"clearance.arm_table_by_task.{k}")
               for k, v in _get(c, "arm_table_by_task", "clearance", {}, dict).items()}
    clear = Clearances(*(_positive(_get(c, k, "clearance", getattr(Clearances(), k), float), f"clearance.{k}", True)
                         for k in ("arm_table", "arm_arm", "self_collision", "tool_table_free", "tool_table_contact")),
                       arm_table_by_task=by_task)
    lim_d = _get(d, "limits", "", {}, dict)
    limits = Limits(**{k: _positive(_get(lim_d, k, "limits", getattr(Limits(), k), float), f"limits.{k}", k == "joint_margin")
                       for k in Limits.__dataclass_fields__})
    p = _get(d, "planner", "", {}, dict)
    planner = PlannerConfig(str(_get(p, "algorithm", "planner", "RRTConnect", str)),
                            _positive(_get(p, "time_limit", "planner", 60.0, float), "planner.time_limit"),
                            _positive(_get(p, "validity_margin", "planner", 0.01, float), "planner.validity_margin", True),
                            int(_get(p, "attempts", "planner", 3, int)), int(_get(p, "seed", "planner", 0, int)),
                            int(_positive(_get(p, "max_checks", "planner", 10_000, int), "planner.max_checks")))
    if planner.algorithm != "RRTConnect":
        raise CellConfigError(f"cell file: 'planner.algorithm' supports 'RRTConnect' only, got {planner.algorithm!r}")
    tools = {str(n): _parse_tool(str(n), td) for n, td in _get(d, "tools", "", kind=dict).items()}
    pt_raw = _get(d, "primitive_tools", "", kind=dict)
    primitive_tools: dict[PrimitiveKind, str] = {}
    for kind in PrimitiveKind:
        name = _get(pt_raw, kind.value, "primitive_tools", kind=str)
        if name not in tools:
            raise CellConfigError(f"cell file: 'primitive_tools.{kind.value}' names unknown tool {name!r}; tools: {sorted(tools)}")
        primitive_tools[kind] = name
    arms = tuple(_parse_arm(i, a) for i, a in enumerate(_get(d, "arms", "", kind=list)))
    if len(arms) != 2:
        raise CellConfigError(f"cell file: exactly two [[arms]] are needed (left, right), got {len(arms)}")
    if len({a.name for a in arms}) != 2:
        raise CellConfigError(f"cell file: arm names must differ, got {[a.name for a in arms]}")
    arms = tuple(sorted(arms, key=lambda a: a.base_xyz[0]))
    return CellConfig(
        name=str(_get(d, "name", "", DEFAULT_CELL_NAME, str)), arms=arms, tools=tools,
        primitive_tools=primitive_tools, table=table, clearance=clear, limits=limits, planner=planner,
        robot_driver=str(_get(_get(d, "robot", "", {}, dict), "driver", "robot", "fake", str)),
        camera=_parse_camera(_get(d, "camera", "", {}, dict)), source=source)


def default_cell_path() -> Path:
    return Path(str(resources.files("hardware") / "cells" / f"{DEFAULT_CELL_NAME}.toml"))


def load_cell(path: str | Path | None = None) -> CellConfig:
    """Read a cell file (TOML); None reads the shipped default cell."""
    p = Path(path) if path is not None else default_cell_path()
    try:
        with open(p, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise CellConfigError(f"cell file not found: {p}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CellConfigError(f"cell file {p} is not valid TOML: {exc}") from None
    return cell_from_dict(data, source=str(p))
