"""What a run of the cell loop is launched with, as one frozen value: ``RunConfig``.

``deformpam run`` and ``deformpam demo`` build it from their flags; the Textual console
(``console.tui.run``) and the headless run start from it, never from an argparse ``Namespace``.
It is validated once, when it is made: a mode that needs proposals needs a policy checkpoint, a
method needs its checkpoints and no others. The checkpoints load in ``build_method``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from console.runtime.loop import session_mode
from hardware.errors import UsageError
from sessions import SessionMode

if TYPE_CHECKING:
    from policy.methods import Method

#: The modes whose decisions are made on a policy's proposals (the console refuses them without one).
PROPOSING_MODES = (SessionMode.RANKING, SessionMode.AUTONOMOUS)


@dataclass(frozen=True)
class RunConfig:
    """One run of the cell loop on the simulated cell.

    task: the task's name. mode: the session's mode (a ``SessionMode`` or its value). policy, dpo,
    reward, sl_sl, heatmap, heatmap_dpo: checkpoint folders by role (SL proposer, DPO model, explicit reward
    head, SL+SL, the heatmap head and its DPO finetune); method: the method by name (default: deformpam with
    ``dpo``, sl+explicit-ras with ``reward``, sl+sl with only ``sl_sl``, heatmap-pam with ``heatmap_dpo``,
    heatmap with only ``heatmap``, else sl). seed: the first trial's initial state.
    n_candidates: proposals per step. sessions: the store's root (None: the default root).
    host, port: the viewer's address. object_name: the object whose target the console's ``t``
    captures (default: the task's name). record_frames: store each step's RGB-D frame as well as its
    cloud (about 1 MB a step; the LeRobot export turns the colour frames into video)."""

    task: str
    mode: SessionMode
    policy: Path | None = None
    dpo: Path | None = None
    reward: Path | None = None
    sl_sl: Path | None = None
    heatmap: Path | None = None
    heatmap_dpo: Path | None = None
    method: str | None = None
    seed: int = 0
    n_candidates: int = 8
    sessions: Path | None = None
    host: str = "127.0.0.1"
    port: int = 8080
    object_name: str | None = None
    record_frames: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", session_mode(str(self.mode)))
        ckpts = self.checkpoints
        if not ckpts:
            if self.method is not None:
                raise UsageError(f"--method {self.method} needs checkpoints (--policy, and --dpo/--reward/--sl-sl as "
                                 "it requires)")
            if self.mode in PROPOSING_MODES:
                raise UsageError(f"--mode {self.mode} needs --policy CKPT (a policy that proposes candidates)")
            return
        from policy.methods import method_spec  # deferred: policy.methods loads torch

        need = method_spec(self.method_name).requires
        unused = sorted(set(ckpts) - set(need))
        if unused:
            raise UsageError(f"method {self.method_name!r} uses the checkpoints {list(need)}; also given: {unused} "
                             "(drop them or pick another --method)")

    @property
    def checkpoints(self) -> dict[str, Path]:
        """The checkpoint folders given, by ``policy.methods`` role."""
        ckpts = {"sl": self.policy, "dpo": self.dpo, "reward": self.reward, "sl+sl": self.sl_sl,
                 "heatmap": self.heatmap, "heatmap-dpo": self.heatmap_dpo}
        return {k: v for k, v in ckpts.items() if v is not None}

    @property
    def method_name(self) -> str | None:
        """The method that runs: ``method``, else the one the checkpoints name (None without any)."""
        ckpts = self.checkpoints
        if not ckpts:
            return None
        if self.method is None and set(ckpts) <= {"heatmap", "heatmap-dpo"}:
            return "heatmap-pam" if "heatmap-dpo" in ckpts else "heatmap"
        return self.method or ("deformpam" if "dpo" in ckpts else "sl+explicit-ras" if "reward" in ckpts else
                               "sl+sl" if "sl" not in ckpts else "sl")

    def build_method(self) -> Method | None:
        """The ``policy.methods.Method`` the checkpoints make (loaded here; None without any checkpoint)."""
        if not self.checkpoints:
            return None
        from policy.methods import build_method  # deferred: torch

        method = build_method(self.method_name, self.checkpoints)
        if method.proposer.task.name != self.task:
            raise UsageError(f"the checkpoint is for task {method.proposer.task.name!r}, not {self.task!r}")
        return method
