import numpy as np
import pytest

from hardware.annotation import RankingAnnotation
from hardware.primitives import SWEEP, Action


def test_valid_annotation_lists_unjudged():
    ann = RankingAnnotation(5, ranking=(3, 1), unrankable=(0,))
    assert ann.unjudged == (2, 4)


@pytest.mark.parametrize(
    ("ranking", "unrankable", "msg"),
    [((1, 1), (), "appears twice"), ((0,), (0,), "appears twice"), ((5,), (), "outside 0..3"), ((), (-1,), "outside")],
)
def test_malformed_annotation_is_refused(ranking, unrankable, msg):
    with pytest.raises(ValueError, match=msg):
        RankingAnnotation(4, ranking=ranking, unrankable=unrankable)


def test_a0_better_needs_a0():
    with pytest.raises(ValueError, match="no a0"):
        RankingAnnotation(2, (0,), (1,), a0=None, a0_better=True)
    RankingAnnotation(2, (0,), (1,), a0=Action(SWEEP, np.zeros((2, 3))), a0_better=True)
