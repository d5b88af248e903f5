"""The small checkpoints shipped with the package (``policy/checkpoints/<task>/{sl,dpo}``, and where shipped
the heatmap head's ``{heatmap,heatmap-dpo}``) for the demo.

They were trained by the project's own pipeline (``deformpam bench pipeline``); docs/BENCHMARKS.md
gives the command and its figures. Only weights and JSON travel (``model.safetensors`` + ``policy.json``),
never an optimiser state or a pickle."""

from __future__ import annotations

import shutil
from pathlib import Path

from hardware.errors import UsageError

ROOT = Path(__file__).parent / "checkpoints"
SHIP_FILES = ("policy.json", "model.safetensors", "loss.png")
HEATMAP_FILES = ("heatmap.json", "heatmap.safetensors", "heatmap.png", "dpo.png")
#: The checkpoint roles each demo method needs, and the folder (under the task's) of each role.
METHOD_ROLES = {"deformpam": ("sl", "dpo"), "heatmap": ("heatmap",), "heatmap-pam": ("heatmap", "heatmap-dpo")}
META_OF = {"sl": "policy.json", "dpo": "policy.json", "heatmap": "heatmap.json", "heatmap-dpo": "heatmap.json"}


def shipped_tasks() -> list[str]:
    """Tasks with both an SL and a DPO checkpoint shipped."""
    return sorted(p.name for p in ROOT.glob("*") if (p / "sl" / "policy.json").exists()
                  and (p / "dpo" / "policy.json").exists()) if ROOT.exists() else []


def shipped_methods(task: str) -> list[str]:
    """The demo methods whose checkpoints are shipped for ``task``."""
    return [m for m, roles in METHOD_ROLES.items() if all((ROOT / task / r / META_OF[r]).exists() for r in roles)]


def shipped_checkpoints(task: str, method: str = "deformpam") -> dict[str, Path]:
    """Role -> folder of ``method``'s shipped checkpoints for ``task`` (``{"sl", "dpo"}`` for deformpam);
    a clear error naming what is shipped when they are not."""
    if method not in METHOD_ROLES:
        raise UsageError(f"the demo runs one of {sorted(METHOD_ROLES)}, not {method!r}")
    dirs = {role: ROOT / task / role for role in METHOD_ROLES[method]}
    missing = [str(d) for r, d in dirs.items() if not (d / META_OF[r]).exists()]
    if missing:
        if method == "deformpam":
            have = ", ".join(shipped_tasks()) or "none"
            raise UsageError(f"no shipped checkpoint for task {task!r} (missing {', '.join(missing)}); shipped: "
                             f"{have}. Train one with: deformpam bench pipeline --task {task}")
        raise UsageError(f"no shipped {method} checkpoints for task {task!r} (missing {', '.join(missing)}); "
                         f"shipped for {task}: {', '.join(shipped_methods(task)) or 'none'}")
    return dirs


def ship(task: str, run_dir: Path) -> dict[str, Path]:
    """Copy a pipeline run's SL and DPO checkpoints (weights + JSON only) into the package."""
    out = {}
    for role in ("sl", "dpo"):
        src, dst = Path(run_dir) / role, ROOT / task / role
        if not (src / "policy.json").exists():
            raise UsageError(f"{src} holds no checkpoint")
        dst.mkdir(parents=True, exist_ok=True)
        for name in SHIP_FILES:
            if (src / name).exists():
                shutil.copy2(src / name, dst / name)
        out[role] = dst
    return out


def ship_heatmap(task: str, heatmap_dir: Path, dpo_dir: Path | None = None) -> dict[str, Path]:
    """Copy a heatmap head (weights + JSON + plots) into the package as ``heatmap``, and its DPO finetune,
    when given, as ``heatmap-dpo`` (method ``heatmap`` needs the first, ``heatmap-pam`` both). A DPO
    finetune shipped earlier beside another head is removed: it would name the wrong reference."""
    out = {}
    pairs = [("heatmap", Path(heatmap_dir))] + ([("heatmap-dpo", Path(dpo_dir))] if dpo_dir is not None else [])
    for _, src in pairs:
        if not (src / "heatmap.json").exists():
            raise UsageError(f"{src} holds no heatmap checkpoint")
    if dpo_dir is None and (ROOT / task / "heatmap-dpo").exists():
        shutil.rmtree(ROOT / task / "heatmap-dpo")
    for role, src in pairs:
        dst = ROOT / task / role
        dst.mkdir(parents=True, exist_ok=True)
        for name in HEATMAP_FILES:
            if (src / name).exists():
                shutil.copy2(src / name, dst / name)
        out[role] = dst
    return out
