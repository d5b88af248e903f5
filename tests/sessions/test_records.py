"""Records refuse malformed content at construction, with a message naming the field."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hardware.annotation import RankingAnnotation
from hardware.cloud import PointCloud
from hardware.errors import InvalidCloudError
from hardware.primitives import Action, PrimitiveKind
from hardware.tasks import get_task
from sessions import (
    Decision,
    DecisionKind,
    ExecutionRecord,
    InvalidRecordError,
    Observation,
    SafetyRecord,
    Stage1Annotation,
    StepRecord,
)
from sessions.synthetic import synthetic_step

ROPE = get_task("rope")


@pytest.fixture
def step() -> StepRecord:
    return synthetic_step("rope", 0, 0, seed=3, n_points=200)


def replace(step, **kw):
    return dataclasses.replace(step, **kw)


def test_nan_in_a_cloud_is_refused_before_it_reaches_a_record():
    pts = np.zeros((10, 3), np.float32)
    pts[4, 1] = np.nan
    with pytest.raises(InvalidCloudError, match="non-finite"):
        Observation(PointCloud(pts))


def test_an_empty_cloud_is_refused():
    with pytest.raises(InvalidCloudError, match="empty"):
        Observation(PointCloud(np.zeros((0, 3), np.float32)))


def test_rewards_must_match_the_candidates(step):
    with pytest.raises(InvalidRecordError, match="rewards has 3 values for 8 candidates"):
        replace(step, rewards=(0.0, 1.0, 2.0))


def test_rewards_must_be_finite(step):
    bad = list(step.rewards)
    bad[5] = float("nan")
    with pytest.raises(InvalidRecordError, match="reward of candidate 5 is not finite"):
        replace(step, rewards=tuple(bad))


def test_rewards_need_a_scorer_identity(step):
    with pytest.raises(InvalidRecordError, match="scorer"):
        replace(step, scorer=None)


def test_decision_index_must_name_a_candidate(step):
    with pytest.raises(InvalidRecordError, match="names candidate 8, but there are 8 candidates"):
        replace(step, decision=Decision.selected(8))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"kind": "approved"}, "names a candidate index"),
        ({"kind": "overridden", "candidate": 1}, "carries the operator's action"),
        ({"kind": "skipped", "candidate": 0}, "neither candidate nor action"),
        ({"kind": "teleport"}, "decision kind must be one of"),
        ({"kind": "selected", "candidate": -1}, ">= 0"),
    ],
)
def test_malformed_decisions_are_refused(kwargs, match):
    with pytest.raises(InvalidRecordError, match=match):
        Decision(**kwargs)


def test_override_is_the_executed_action(step):
    own = ROPE.make_action([[0.1, 0.1, 0.01], [0.2, 0.0, 0.01]])
    rec = replace(step, decision=Decision.overridden(own))
    assert rec.executed_action is own
    assert replace(step, decision=Decision.selected(3)).executed_action is step.candidates[3]
    assert replace(step, decision=Decision.done()).executed_action is None
    assert Decision.done().kind is DecisionKind.DONE


def test_ranking_must_judge_the_steps_candidates(step):
    with pytest.raises(InvalidRecordError, match="ranking judges 5 candidates, the step has 8"):
        replace(step, ranking=RankingAnnotation(5, (0, 1), (2,)))


def test_actions_of_one_step_share_a_primitive(step):
    sweep = Action(PrimitiveKind.SWEEP, np.zeros((2, 3)))
    with pytest.raises(InvalidRecordError, match="share one primitive"):
        replace(step, decision=Decision.overridden(sweep))
    with pytest.raises(InvalidRecordError, match="share one primitive"):
        Stage1Annotation(step.candidates[0], (sweep,))


def test_safety_record_must_be_json_and_name_a_candidate(step):
    with pytest.raises(InvalidRecordError, match="JSON"):
        SafetyRecord(False, ("arm-table 2 cm",), {"distance": float("nan")})
    with pytest.raises(InvalidRecordError, match="JSON"):
        SafetyRecord(False, (), {"plan": object()})
    with pytest.raises(InvalidRecordError, match="safety\\[0\\] checked candidate 9"):
        replace(step, safety=(SafetyRecord(True, candidate=9),))
    with pytest.raises(InvalidRecordError, match="ok must be a bool"):
        SafetyRecord("yes")


def test_timings_are_non_negative_seconds(step):
    with pytest.raises(InvalidRecordError, match="timing 'execute'"):
        replace(step, timings={"execute": -1.0})
    with pytest.raises(InvalidRecordError, match="timing 'score'"):
        replace(step, timings={"score": "fast"})


def test_indices_are_non_negative_integers(step):
    with pytest.raises(InvalidRecordError, match="trial must be >= 0"):
        replace(step, trial=-1)
    with pytest.raises(InvalidRecordError, match="step index must be an integer"):
        replace(step, index=1.5)
    with pytest.raises(InvalidRecordError, match="step index must be an integer"):
        replace(step, index=True)


def test_metrics_after_must_be_metrics(step):
    with pytest.raises(InvalidRecordError, match="metrics_after"):
        replace(step, metrics_after={"iou": 0.5})


def test_verdict_like_objects_convert():
    @dataclasses.dataclass
    class Verdict:  # the shape the hardware issue's Verdict will have
        ok: bool
        reasons: list

        def to_dict(self):
            return {"ok": self.ok, "reasons": self.reasons, "waypoint": 3, "distance_m": 0.021}

    rec = SafetyRecord.from_verdict(Verdict(False, ["arm-table clearance 2.1 cm < 4 cm at waypoint 3"]), candidate=2)
    assert rec == SafetyRecord(False, ("arm-table clearance 2.1 cm < 4 cm at waypoint 3",),
                               {"waypoint": 3, "distance_m": 0.021}, 2)

    @dataclasses.dataclass
    class Result:
        ok: bool
        error: str
        duration_s: float

    ex = ExecutionRecord.from_result(Result(False, "lost connection", 1.25))
    assert (ex.ok, ex.reasons, ex.duration_s) == (False, ("lost connection",), 1.25)


def test_a_safety_record_says_why_the_check_was_made_and_older_rows_read_as_the_decisions(step):
    from sessions import codec

    survey = SafetyRecord(False, ("arm-arm 4 cm < 6 cm",), candidate=3, source="check_all")
    decided = SafetyRecord(True, candidate=0)
    assert decided.source == "decision"
    stored = codec.safety_to_json((survey, decided))
    assert codec.safety_from_json(stored) == (survey, decided)
    old = [{k: v for k, v in s.items() if k != "source"} for s in stored]  # written before "source" existed
    assert [s.source for s in codec.safety_from_json(old)] == ["decision", "decision"]
    with pytest.raises(InvalidRecordError, match="safety source must be one of"):
        SafetyRecord(True, source="h")
