"""console.judgement: every transition of the operator's judgement, and every refusal with its reason."""

from __future__ import annotations

import numpy as np
import pytest

from console.judgement import Judgement, Refusal
from sessions import SafetyRecord

A0 = np.array([[0.0, 0.0, 0.01], [0.1, 0.0, 0.01]], np.float32)


def fields(j: Judgement) -> tuple:
    return j.n, j.ranking, j.unrankable, j.open, j.a0 is None, j.a0_better, j.aux, dict(j.checks)


def refused(fn, match: str) -> Refusal:
    """``fn`` raises a Refusal whose reason matches; returns it."""
    with pytest.raises(Refusal, match=match) as info:
        fn()
    assert info.value.reason == str(info.value)
    return info.value


def test_cleared_is_nothing_judged_and_opens_the_ranking_only_when_asked_and_possible():
    j = Judgement.cleared(4)
    assert fields(j) == (4, (), (), False, True, False, (), {})
    assert Judgement.cleared(4, ranking=True).open
    assert not Judgement.cleared(0, ranking=True).open  # nothing to rank
    assert not j.ranking_done and j.unjudged == (0, 1, 2, 3) and not j.can_undo
    assert Judgement().n == 0


def test_the_value_is_frozen_and_a_transition_leaves_it_as_it_was():
    j = Judgement.cleared(3, ranking=True)
    with pytest.raises(AttributeError):
        j.ranking = (1,)  # type: ignore[misc]
    with pytest.raises(TypeError):
        j.checks[0] = "x"  # type: ignore[index]
    k = j.rank(1)
    assert j.ranking == () and k.ranking == (1,) and k is not j


def test_construction_refuses_inconsistent_fields_naming_them():
    with pytest.raises(ValueError, match="ranking has candidate index 4, outside 0..3"):
        Judgement(n=4, ranking=(4,))
    with pytest.raises(ValueError, match=r"candidate 2 appears twice \(in ranking and unrankable\)"):
        Judgement(n=4, ranking=(1, 2), unrankable=(2,))
    with pytest.raises(ValueError, match="appears twice"):
        Judgement(n=4, ranking=(1, 1))
    with pytest.raises(ValueError, match="a0_better is set but there is no a0"):
        Judgement(n=4, a0_better=True)
    with pytest.raises(ValueError, match="aux must hold distinct"):
        Judgement(n=2, aux=(0, 0))
    with pytest.raises(ValueError, match="aux must hold distinct"):
        Judgement(n=2, aux=(2,))
    with pytest.raises(ValueError, match="checks has a candidate index outside"):
        Judgement(n=2, checks={5: object()})
    with pytest.raises(ValueError, match="n must be >= 0"):
        Judgement(n=-1)
    # Indices are normalised to ints.
    assert Judgement(n=3, ranking=[np.int64(2)]).ranking == (2,)


def test_start_ranking_begins_afresh_and_keeps_a0():
    j = Judgement(n=3, ranking=(2,), unrankable=(0,), a0=A0, a0_better=True).start_ranking()
    assert j.open and j.ranking == () and j.unrankable == () and j.a0 is A0 and j.a0_better
    r = refused(Judgement.cleared(0).start_ranking, "there are no candidates to rank")
    assert r.candidate is None


def test_rank_appends_best_first_and_ranking_the_last_closes_it():
    j = Judgement.cleared(3, ranking=True).rank(2).rank(0)
    assert j.ranking == (2, 0) and j.open and j.rank_of(2) == 1 and j.rank_of(0) == 2 and j.rank_of(1) is None
    j = j.rank(1)
    assert j.ranking_done and not j.open and j.unjudged == ()


def test_rank_refuses_a_repeat_an_unknown_index_and_a_set_aside_candidate_naming_the_candidate():
    j = Judgement.cleared(4, ranking=True).rank(2).rank(1)
    r = refused(lambda: j.rank(2), r"^candidate 2 is already ranked #1$")
    assert r.candidate == 2
    r = refused(lambda: j.rank(9), r"^there is no candidate 9: candidates are 0..3$")
    assert r.candidate == 9
    refused(lambda: j.rank(-1), "there is no candidate -1")
    k = Judgement(n=4, ranking=(1,), unrankable=(3,), open=True)
    r = refused(lambda: k.rank(3), r"^candidate 3 is set aside as unrankable; undo first$")
    assert r.candidate == 3


def test_rank_refuses_a_closed_ranking_whatever_the_candidate():
    r = refused(lambda: Judgement.cleared(3).rank(0), r"^not ranking now: start a ranking first$")
    assert r.candidate is None
    done = Judgement.cleared(2, ranking=True).rank(0).rank(1)
    r = refused(lambda: done.rank(0), "not ranking now: every candidate is ranked or set aside")
    assert r.candidate is None


def test_rest_unrankable_sets_the_rest_aside_and_closes():
    j = Judgement.cleared(5, ranking=True).rank(4).rank(1).rest_unrankable()
    assert j.ranking == (4, 1) and j.unrankable == (0, 2, 3) and j.ranking_done and not j.open
    refused(j.rest_unrankable, "not ranking now: start a ranking first")
    refused(Judgement.cleared(5).rest_unrankable, "not ranking now")


def test_finished_is_the_judgement_as_recorded_and_never_refused():
    open_ = Judgement.cleared(4, ranking=True).rank(2)
    assert (open_.finished().ranking, open_.finished().unrankable, open_.finished().open) == ((2,), (0, 1, 3), False)
    assert open_.ranking == (2,) and open_.open  # a query: the judgement itself stays open
    done = Judgement.cleared(2, ranking=True).rank(1).rank(0)
    assert done.finished().unrankable == ()  # a complete ranking finishes as it is
    assert Judgement.cleared(0).finished().unrankable == ()  # no candidates: nothing to set aside


def test_undo_takes_back_the_rest_unrankable_first_then_the_last_rank():
    j = Judgement.cleared(5, ranking=True).rank(4).rank(1).rest_unrankable()
    assert j.can_undo
    j = j.undo_rank()
    assert j.ranking == (4, 1) and j.unrankable == () and j.open
    j = j.undo_rank()
    assert j.ranking == (4,) and j.open
    done = Judgement.cleared(1, ranking=True).rank(0)
    assert not done.open and done.undo_rank().open and done.undo_rank().ranking == ()
    empty = j.undo_rank()
    assert not empty.can_undo
    r = refused(empty.undo_rank, r"^nothing to undo: no candidate is ranked yet$")
    assert r.candidate is None


def test_with_ranking_adopts_a_ranking_given_whole():
    j = Judgement(n=4, unrankable=(1,), a0=A0).with_ranking([3, 0])
    assert j.ranking == (3, 0) and j.unrankable == () and j.open and j.a0 is A0
    assert not Judgement.cleared(2).with_ranking((1, 0)).open  # everything ranked: closed
    assert Judgement.cleared(2, ranking=True).rank(0).with_ranking(()).ranking == ()
    r = refused(lambda: Judgement.cleared(4).with_ranking((3, 1, 3)), "candidate 3 is already ranked #1")
    assert r.candidate == 3
    refused(lambda: Judgement.cleared(4).with_ranking((4,)), "there is no candidate 4")


def test_toggle_aux_marks_and_unmarks_in_the_order_marked():
    j = Judgement.cleared(4).toggle_aux(2).toggle_aux(0)
    assert j.aux == (2, 0) and j.is_aux(2) and not j.is_aux(1)
    assert j.toggle_aux(2).aux == (0,)
    r = refused(lambda: j.toggle_aux(4), "there is no candidate 4: candidates are 0..3")
    assert r.candidate == 4
    refused(lambda: Judgement.cleared(0).toggle_aux(0), "there is no candidate 0: there are no candidates")


def test_set_a0_keeps_the_action_as_given_and_none_clears_it_with_a0_better():
    action = object()  # the console's Action, the viewer's points: the judgement does not look inside
    j = Judgement.cleared(3).set_a0(action)
    assert j.a0 is action and not j.a0_better
    j = j.toggle_a0_better()
    assert j.a0_better and j.set_a0(A0).a0_better  # a new a0 keeps the judgement that a0 is better
    cleared = j.set_a0(None)
    assert cleared.a0 is None and not cleared.a0_better


def test_toggle_a0_better_needs_a0():
    j = Judgement.cleared(3).set_a0(A0).toggle_a0_better()
    assert j.a0_better and not j.toggle_a0_better().a0_better
    r = refused(Judgement.cleared(3).toggle_a0_better, "there is no a0 to judge: annotate a0 first")
    assert r.candidate is None


def test_with_check_keeps_the_latest_check_of_each_candidate():
    bad = SafetyRecord(ok=False, reasons=("arm-arm distance 3 cm",), candidate=1, source="check_all")
    good = SafetyRecord(ok=True, reasons=(), candidate=1, source="check_all")
    j = Judgement.cleared(3).with_check(1, bad)
    assert j.check_of(1) is bad and j.check_of(0) is None and dict(j.checks) == {1: bad}
    assert j.with_check(1, good).check_of(1) is good and j.check_of(1) is bad
    r = refused(lambda: j.with_check(3, good), "there is no candidate 3: candidates are 0..2")
    assert r.candidate == 3


def test_a_refusal_is_a_value_error_and_the_viewers_input_error():
    from console.viewer import ViewerInputError

    assert issubclass(Refusal, ValueError) and ViewerInputError is Refusal
