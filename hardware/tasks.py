"""Task specifications: an object, a target, a primitive and the limits of a trial.

A ``TaskSpec`` is the single place that says where actions may go (its workspace)
and how a state is scored (its metric frame and disc radius), so the simulator,
the experts, the policy's normalisation and the console all agree.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hardware.errors import ConfigError, InvalidActionError
from hardware.geometry import Box, Frame2D
from hardware.primitives import Action, PrimitiveKind, PrimitiveParams
from hardware.targets import circle_points, letter_t_points, tshirt_points

# The default cell's table top: 1.6 m x 1.2 m at z = 0, centred on the world origin.
TABLE = Box((-0.80, -0.60, 0.0), (0.80, 0.60, 0.0))


@dataclass(frozen=True)
class TaskSpec:
    """Everything that is fixed about a task.

    workspace: where both action points must lie (metres, world frame).
    metric_frame: the 100 x 100 top-down grid that IoU and coverage use.
    disc_radius: radius (m) of the disc each object point paints on that grid.
    coverage: "overlap" = |state ∩ target| / |target| (shaping tasks);
        "area" = |state| / |flat target| (cloth unfolding).
    align: "none" = the target is fixed on the table; "centroid" = the target moves
        with the object's centroid (the object may be shaped anywhere).
    rotations: extra target rotations (radians) tried by rotation-tolerant metrics.
    success_metric / success_threshold: the trial ends successfully once reached.
    voxel_size: de-duplication voxel of the policy's input cloud (m).
    xy_scale: the policy divides re-centred xy by this (m), so inputs are about unit size.
    min_grasp_separation: for a dual-arm fling, the least xy distance (m) between the two grasps; closer
        grasps put the two hands in each other's way (measured on the default cell: none of 122 random
        fling pairs under 15 cm passed the full check, 34 % at 15-20 cm, 90 % at 25-30 cm). 0 = no limit.
        The safety checker's geometric pre-check refuses closer ones before any PyBullet work.
    mirror_x: the task is unchanged by a mirror x -> -x: a target fixed on the table (align "none") and the
        workspace symmetric about the table's y axis (the pile's T), or a target that goes with the object
        (align "centroid") whose shape is mirror-symmetric (the rope's circle). A state and its labels
        mirrored are then a state and labels of the same task, which stage-1 training may use as an
        augmentation (``AugmentConfig.mirror_x``).
    """

    name: str
    primitive: PrimitiveKind
    params: PrimitiveParams
    workspace: Box
    metric_frame: Frame2D
    disc_radius: float
    coverage: str
    align: str
    max_steps: int
    success_metric: str
    success_threshold: float
    voxel_size: float
    xy_scale: float
    target_fn: Callable[[], np.ndarray] = field(repr=False, compare=False, default=lambda: np.zeros((0, 3)))
    rotations: tuple[float, ...] = (0.0,)
    description: str = ""
    min_grasp_separation: float = 0.0
    mirror_x: bool = False

    def target_points(self) -> np.ndarray:
        """The canonical target as points (M, 3) float32 on the table."""
        return self.target_fn()

    def __reduce__(self):
        """A registered task pickles by its name (its ``target_fn`` is a lambda, which pickle cannot carry),
        so simulated cells, which hold their task, can be sent to worker processes."""
        if TASKS.get(self.name) is not self:
            raise TypeError(f"task spec '{self.name}' is not the registered one (a modified copy): only the "
                            "registered tasks can be pickled, by name")
        return (get_task, (self.name,))

    def validate_action(self, action: Action) -> Action:
        """Return ``action`` if it belongs to this task; raise a ``ValueError`` naming what is wrong."""
        if action.primitive is not self.primitive:
            raise InvalidActionError(
                f"task '{self.name}' uses primitive '{self.primitive.value}', got '{action.primitive.value}'"
            )
        lo, hi = np.asarray(self.workspace.lo), np.asarray(self.workspace.hi)
        for i, role in enumerate(self.primitive.roles):
            p = action.points[i]
            for j, axis in enumerate("xyz"):
                if not (lo[j] - 1e-6 <= p[j] <= hi[j] + 1e-6):
                    where = "off the table" if axis != "z" else "outside the workspace height"
                    raise InvalidActionError(
                        f"action point '{role}' {axis}={p[j]:+.3f} m is {where}: "
                        f"task '{self.name}' allows {axis} in [{lo[j]:+.3f}, {hi[j]:+.3f}] m"
                    )
        return action

    def make_action(self, points) -> Action:
        """Build and validate an action of this task's primitive from two points (2, 3)."""
        return self.validate_action(Action(self.primitive, np.asarray(points), self.params))

    def clip_to_workspace(self, points: np.ndarray) -> np.ndarray:
        return self.workspace.clip(np.asarray(points, dtype=np.float64)).astype(np.float32)


GRANULAR = TaskSpec(
    name="granular",
    primitive=PrimitiveKind.SWEEP,
    params=PrimitiveParams(board_width=0.10, contact_height=0.004, approach_height=0.10),
    workspace=Box((-0.35, -0.35, -0.02), (0.35, 0.35, 0.15)),
    metric_frame=Frame2D((0.0, 0.0), 0.70),
    disc_radius=0.006,
    coverage="overlap",
    align="none",
    max_steps=15,
    success_metric="iou",
    success_threshold=0.55,
    voxel_size=0.006,
    xy_scale=0.35,
    target_fn=lambda: letter_t_points(2000, seed=0),
    description="sweep a disordered pile of nuts into the letter T",
    mirror_x=True,  # the T and the workspace are symmetric about x = 0
)

ROPE = TaskSpec(
    name="rope",
    primitive=PrimitiveKind.PICK_PLACE,
    # A low carry (4 cm): lifting higher drags slack into a knob at the place point (measured:
    # expert IoU 0.47 at 10 cm, 0.71 at 5 cm, 0.77 at 4 cm over the same seeds).
    params=PrimitiveParams(contact_height=0.01, lift_height=0.04, approach_height=0.10),
    workspace=Box((-0.40, -0.40, -0.02), (0.40, 0.40, 0.15)),
    metric_frame=Frame2D((0.0, 0.0), 0.80),
    disc_radius=0.012,
    coverage="overlap",
    align="centroid",
    max_steps=20,
    success_metric="iou",
    success_threshold=0.70,
    voxel_size=0.0035,
    xy_scale=0.40,
    target_fn=lambda: circle_points(600),
    description="shape a looped rope into a circle",
    mirror_x=True,  # a circle, placed where the rope is: a mirrored rope is a rope of the same task
)

TSHIRT = TaskSpec(
    name="tshirt",
    primitive=PrimitiveKind.FLING,
    params=PrimitiveParams(lift_height=0.55, max_grasp_distance=0.70, fling_distance=0.30, lay_distance=0.25),
    workspace=Box((-0.50, -0.45, -0.02), (0.50, 0.45, 0.30)),
    metric_frame=Frame2D((0.0, 0.0), 1.0),
    disc_radius=0.02,
    coverage="area",
    align="centroid",
    max_steps=10,
    success_metric="coverage",
    success_threshold=0.90,
    voxel_size=0.0035,
    xy_scale=0.50,
    target_fn=lambda: tshirt_points(3000, seed=0),
    rotations=tuple(np.deg2rad(a) for a in (0, 90, 180, 270)),
    description="unfold a crumpled T-shirt flat",
    min_grasp_separation=0.15,
)

TASKS: dict[str, TaskSpec] = {t.name: t for t in (GRANULAR, ROPE, TSHIRT)}


def get_task(name: str) -> TaskSpec:
    """The task called ``name``; a clear error lists the known ones."""
    try:
        return TASKS[name]
    except KeyError:
        raise ConfigError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}") from None
