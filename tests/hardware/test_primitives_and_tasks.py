import numpy as np
import pytest

from hardware.errors import InvalidActionError
from hardware.primitives import FLING, PICK_PLACE, SWEEP, Action
from hardware.tasks import TASKS, get_task


def test_roles_and_symmetry():
    assert SWEEP.roles == ("start", "end") and PICK_PLACE.roles == ("pick", "place")
    assert FLING.roles == ("left", "right") and not FLING.ordered and SWEEP.ordered


def test_task_limits_from_the_paper():
    assert {n: t.max_steps for n, t in TASKS.items()} == {"granular": 15, "rope": 20, "tshirt": 10}
    assert get_task("granular").primitive is SWEEP
    assert get_task("rope").primitive is PICK_PLACE
    assert get_task("tshirt").primitive is FLING


def test_unknown_task_lists_the_known_ones():
    with pytest.raises(ValueError, match="granular, rope, tshirt"):
        get_task("dough")


def test_action_is_immutable_float32():
    a = Action(SWEEP, [[0, 0, 0], [0.1, 0, 0]])
    assert a.points.dtype == np.float32
    with pytest.raises(ValueError):
        a.points[0, 0] = 1.0


@pytest.mark.parametrize("coord", [np.nan, np.inf, -np.inf])
def test_non_finite_action_names_role_and_axis(coord):
    pts = np.zeros((2, 3))
    pts[1, 2] = coord
    with pytest.raises(InvalidActionError, match="'end' has a non-finite z"):
        Action(SWEEP, pts)


@pytest.mark.parametrize("shape", [(3,), (2, 2), (3, 3), (1, 2, 3)])
def test_wrong_shape_action(shape):
    with pytest.raises(ValueError, match=r"shape \(2, 3\)"):
        Action(SWEEP, np.zeros(shape))


def test_unknown_primitive():
    with pytest.raises(ValueError, match="primitive must be one of"):
        Action("poke", np.zeros((2, 3)))


def test_action_off_the_table_is_refused_with_the_limits():
    task = get_task("rope")
    with pytest.raises(ValueError, match=r"'place' x=\+0.900 m is off the table.*\[-0.400, \+0.400\]"):
        task.make_action([[0, 0, 0.01], [0.9, 0, 0.01]])


def test_action_of_the_wrong_primitive_is_refused():
    with pytest.raises(ValueError, match="uses primitive 'fling'"):
        get_task("tshirt").validate_action(Action(SWEEP, np.zeros((2, 3))))


def test_valid_action_carries_the_task_parameters():
    task = get_task("granular")
    a = task.make_action([[0, 0, 0], [0.1, 0.1, 0]])
    assert a.params.board_width == task.params.board_width


def test_swapped_reverses_roles():
    a = Action(FLING, [[-0.2, 0, 0], [0.2, 0, 0]])
    np.testing.assert_array_equal(a.swapped().points, a.points[::-1])
