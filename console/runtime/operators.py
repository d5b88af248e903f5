"""Scripted stand-ins for the operator, one per session mode (``STAND_INS``): the simulated cell's expert
(guided: a0 and K auxiliary actions), its lookahead oracle (ranking: a0 and a ranking of the policy's
candidates), reward-guided action selection (autonomous)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from console.runtime.loop import Choice, Observed, Proposal, ranked_choice, ras_choice, session_mode
from console.runtime.wiring import SimSetup
from hardware.errors import UsageError
from hardware.sim.annotator import LookaheadAnnotator
from hardware.sim.registry import make_expert
from hardware.sim.vetted import LookaheadPool
from sessions import Decision, SessionMode, Stage1Annotation

ChooseFn = Callable[[SimSetup, Observed, Proposal, np.random.Generator], Choice]


#: What guided mode's stand-in executes after annotating: the expert's a0, or one of its labels at random.
EXECUTE = ("a0", "mixture")


def expert_choice(k_aux: int = 9, execute: str = "a0", pool: LookaheadPool | None = None) -> ChooseFn:
    """Guided mode's stand-in operator: a0 + K auxiliary are recorded; the expert's a0 is executed, or with
    ``execute="mixture"`` a uniformly random one of those labels (a0 included). ``pool``: a
    ``hardware.sim.vetted.LookaheadPool`` for the vetting's lookaheads (the labels are the same)."""
    if execute not in EXECUTE:
        raise UsageError(f"execute must be one of {EXECUTE}, got {execute!r}")

    def choose(setup: SimSetup, observed: Observed, proposal: Proposal, rng: np.random.Generator) -> Choice:
        ann = make_expert(setup.sim.task.name, pool=pool).annotate(setup.sim, k=k_aux, rng=rng)
        run = ann.a0
        if execute == "mixture":
            labels = (ann.a0, *ann.auxiliary)
            run = labels[int(rng.integers(len(labels)))]
        return Choice(Decision.overridden(run), run, stage1=Stage1Annotation(ann.a0, ann.auxiliary))
    return choose


def oracle_choice(k_expert: int = 9) -> ChooseFn:
    """Ranking mode's stand-in operator: the lookahead oracle ranks the candidates and gives a0."""
    def choose(setup: SimSetup, observed: Observed, proposal: Proposal, rng: np.random.Generator) -> Choice:
        if not proposal.candidates:
            raise UsageError("ranking mode needs a policy that proposes candidates (--policy CKPT)")
        oracle = LookaheadAnnotator(make_expert(setup.sim.task.name), k_expert=k_expert)
        res = oracle.annotate(setup.sim, list(proposal.candidates), rng=rng)
        return ranked_choice(proposal.candidates, res.annotation)
    return choose


def autonomous_choice() -> ChooseFn:
    def choose(setup: SimSetup, observed: Observed, proposal: Proposal, rng: np.random.Generator) -> Choice:
        return ras_choice(proposal)
    return choose


#: The stand-in operator of each mode that has one (the one table: run_headless and ``deformpam run``).
STAND_INS: dict[SessionMode, Callable[..., ChooseFn]] = {
    SessionMode.GUIDED: expert_choice, SessionMode.RANKING: oracle_choice, SessionMode.AUTONOMOUS: autonomous_choice,
}


def stand_in(mode: SessionMode | str, *, k_aux: int = 9) -> ChooseFn:
    """The stand-in operator of ``mode`` from ``STAND_INS``; ``k_aux``: the auxiliary actions guided mode
    records per state (the other modes' stand-ins keep their defaults)."""
    mode = session_mode(str(mode))
    make = STAND_INS[mode]
    return make(k_aux) if mode is SessionMode.GUIDED else make()
