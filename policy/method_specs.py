"""The paper's methods as plain data (name, proposing role, scorer kind, default rule), apart from
``policy.methods`` so that ``deformpam run --help`` can list them without importing torch."""

from __future__ import annotations

from dataclasses import dataclass

ROLES = ("sl", "dpo", "sl+sl", "reward", "heatmap", "heatmap-dpo")


@dataclass(frozen=True)
class MethodSpec:
    """What a method name means: the proposing role, the scorer kind and the default selection rule."""

    name: str
    proposer: str
    scorer: str
    rule: str
    description: str

    @property
    def requires(self) -> tuple[str, ...]:
        """The checkpoint roles ``build_method`` needs for this method."""
        need = {self.proposer}
        if self.scorer == "implicit":
            need |= {"dpo", "sl"}
        elif self.scorer == "explicit":
            need |= {"reward"}
        elif self.scorer == "heatmap-implicit":
            need |= {"heatmap", "heatmap-dpo"}
        return tuple(r for r in ROLES if r in need)


METHODS: dict[str, MethodSpec] = {m.name: m for m in (
    MethodSpec("sl", "sl", "none", "first", "stage-1 SL policy alone (its samples in proposal order)"),
    MethodSpec("sl+sl", "sl+sl", "none", "first", "SL retrained with the stage-2 optimal actions, alone"),
    MethodSpec("dpo+implicit-ras", "dpo", "implicit", "argmax", "DPO model proposes, implicit reward selects"),
    MethodSpec("sl+explicit-ras", "sl", "explicit", "argmax", "SL proposes, Bradley-Terry reward head selects"),
    MethodSpec("deformpam", "sl", "implicit", "argmax", "SL proposes, implicit reward (DPO vs SL) selects"),
    MethodSpec("random", "sl", "none", "random", "SL proposes, one candidate chosen at random"),
    MethodSpec("heatmap", "heatmap", "none", "first",
               "stage-1 heatmap head alone (not the paper's; policy/heatmap.py): its most likely sample first"),
    MethodSpec("heatmap-pam", "heatmap", "heatmap-implicit", "argmax",
               "heatmap head proposes, the implicit reward of its DPO finetune selects (policy/heatmap_dpo.py)"),
)}
