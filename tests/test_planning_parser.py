"""Strict and lenient trajectory parsing (docs/data_format.md, "Parsing a model's answer")."""
import numpy as np
import pytest

from planning_eval import parse_trajectory, parse_trajectory_lenient
from planning_eval.parser import parse_answers

POINTS = "[(0.01,0.74), (0.03,1.58), (0.04,2.50), (-0.06,3.54), (-0.00,4.91), (0.10,6.31)]"
EXPECTED = np.array([[0.01, 0.74], [0.03, 1.58], [0.04, 2.50], [-0.06, 3.54], [-0.0, 4.91], [0.10, 6.31]])
ANSWER = (
    "Thoughts:\n - Notable Objects from Perception: None\n   Potential Effects from Prediction: None\n"
    "Meta Action: MOVE FORWARD WITH A CONSTANT SPEED\nTrajectory:\n" + POINTS
)


def test_valid_answer():
    out = parse_trajectory(ANSWER)
    assert out.dtype == np.float64 and out.shape == (6, 2)
    np.testing.assert_array_equal(out, EXPECTED)
    np.testing.assert_array_equal(parse_trajectory_lenient(ANSWER), EXPECTED)


@pytest.mark.parametrize("text", [
    ANSWER + "\n",
    "Trajectory: " + POINTS,
    "Trajectory:\n[(0.01, 0.74), (0.03,1.58),(0.04,2.50), (-0.06,3.54), (-0.00,4.91), (0.10,6.31)]",
    "Trajectory:\n[(1,2), (3,4), (5,6), (7,8), (9,10), (11,12)]",
])
def test_strict_accepts(text):
    assert parse_trajectory(text) is not None


@pytest.mark.parametrize("text", [
    ANSWER[:-20],  # truncated
    "Trajectory:\n[(0.01,0.74), (0.03,1.58), (0.04,2.50), (-0.06,3.54), (-0.00,4.91)]",  # 5 points
    "Trajectory:\n" + POINTS[:-1] + ", (0.1,7.0)]",  # 7 points
    ANSWER + "\nDone.",  # extra text after the block
    ANSWER.replace("(0.04,2.50)", "(nan,2.50)"),
    ANSWER.replace("(0.04,2.50)", "(inf,2.50)"),
    ANSWER.replace("(0.04,2.50)", "(1e999,2.50)"),  # overflows to inf
    POINTS,  # no Trajectory header
    "",
    "Trajectory:\n",
    "Trajectory:\n[(0.01,0.74,1.0), (0.03,1.58), (0.04,2.50), (-0.06,3.54), (-0.00,4.91), (0.10,6.31)]",
])
def test_strict_rejects(text):
    assert parse_trajectory(text) is None


def test_lenient_fallbacks():
    np.testing.assert_array_equal(parse_trajectory_lenient(POINTS), EXPECTED)  # last line literal_eval
    np.testing.assert_array_equal(parse_trajectory_lenient(ANSWER + "\nDone."), EXPECTED)  # last list anywhere
    np.testing.assert_array_equal(parse_trajectory_lenient("Plan: " + POINTS + " as above"), EXPECTED)
    # the last valid list wins; an invalid later one (5 points) is skipped
    other = POINTS.replace("0.01", "9.99")
    text = POINTS + "\n" + other + "\n[(1,2), (3,4)]"
    assert parse_trajectory_lenient(text)[0, 0] == 9.99
    assert parse_trajectory_lenient(ANSWER.replace("(0.04,2.50)", "(nan,2.50)")) is None
    assert parse_trajectory_lenient(ANSWER[:-20]) is None
    assert parse_trajectory_lenient("no numbers here") is None


def test_parse_answers_counts_separately():
    out = parse_answers({"a": ANSWER, "b": ANSWER + "\nDone.", "c": "garbage"})
    assert out["n"] == 3 and out["strict_errors"] == 2 and out["lenient_errors"] == 1
    assert out["strict"]["b"] is None and out["lenient"]["b"] is not None and out["lenient"]["c"] is None


def test_type_error():
    with pytest.raises(TypeError, match="text"):
        parse_trajectory(None)
