"""The small checkpoints shipped with the package (``policy/checkpoints/<task>/{sl,dpo}``) for the demo.

They were trained by the project's own pipeline (``deformpam bench pipeline``); docs/BENCHMARKS.md
gives the command and its figures. Only weights and JSON travel (``model.safetensors`` + ``policy.json``),
never an optimiser state or a pickle."""

from __future__ import annotations

import shutil
from pathlib import Path

from hardware.errors import UsageError

ROOT = Path(__file__).parent / "checkpoints"
SHIP_FILES = ("policy.json", "model.safetensors", "loss.png")


def shipped_tasks() -> list[str]:
    """Tasks with both an SL and a DPO checkpoint shipped."""
    return sorted(p.name for p in ROOT.glob("*") if (p / "sl" / "policy.json").exists()
                  and (p / "dpo" / "policy.json").exists()) if ROOT.exists() else []


def shipped_checkpoints(task: str) -> dict[str, Path]:
    """``{"sl": dir, "dpo": dir}`` for ``task``; a clear error naming what is shipped when it is not."""
    dirs = {role: ROOT / task / role for role in ("sl", "dpo")}
    missing = [str(d) for d in dirs.values() if not (d / "policy.json").exists()]
    if missing:
        have = ", ".join(shipped_tasks()) or "none"
        raise UsageError(f"no shipped checkpoint for task {task!r} (missing {', '.join(missing)}); shipped: {have}. "
                         f"Train one with: deformpam bench pipeline --task {task}")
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
