"""The shared argument checks: what they accept, what they refuse, and the error they raise."""

import numpy as np
import pytest

from deadbeat import _checks as ck
from deadbeat.errors import ArgumentError, DeadbeatError, ExportError, ModelError


def test_argument_error_is_bad_input_everywhere_it_is_caught():
    assert issubclass(ArgumentError, DeadbeatError)
    assert issubclass(ArgumentError, ValueError)  # the command line exits 2
    assert issubclass(ArgumentError, ModelError)  # callers that caught ModelError still do
    assert not issubclass(ArgumentError, OSError)


def test_as_vector():
    assert ck.as_vector(np.array([[1], [2]]), 2, "x0").tolist() == [1.0, 2.0]
    with pytest.raises(ArgumentError, match=r"x0 must have 4 entries \(one per state\), got 3"):
        ck.as_vector([1, 2, 3], 4, "x0")
    with pytest.raises(ArgumentError, match="x0 must be finite"):
        ck.as_vector([1, np.nan], 2, "x0")
    with pytest.raises(ArgumentError, match="x0 must be 2 numbers"):
        ck.as_vector(["a", "b"], 2, "x0")
    with pytest.raises(ExportError, match="target must have 2 entries"):
        ck.as_vector([1], 2, "target", error=ExportError)


def test_as_matrix_and_as_gain():
    assert ck.as_matrix([[1, 2], [3, 4]], "A", square=True).dtype == float
    with pytest.raises(ArgumentError, match="A must be a square matrix"):
        ck.as_matrix([[1, 2]], "A", square=True)
    with pytest.raises(ArgumentError, match="A must be a matrix"):
        ck.as_matrix([1, 2], "A")
    with pytest.raises(ArgumentError, match=r"B must have 3 columns"):
        ck.as_matrix([[1, 2]], "B", shape=(None, 3))
    with pytest.raises(ArgumentError, match=r"must be finite, got inf at \[0, 1\]"):
        ck.as_matrix([[1, np.inf]], "A")
    assert ck.as_gain([1, 2], 1, 2).shape == (1, 2)
    with pytest.raises(ArgumentError, match=r"G must be 2x2 \(inputs x states\), got 1x2"):
        ck.as_gain([1, 2], 2, 2)
    with pytest.raises(ArgumentError, match="G must be finite"):
        ck.as_gain([[np.nan, 1]], 1, 2)


def test_as_limits():
    assert ck.as_limits(3, 2).tolist() == [3.0, 3.0]
    assert ck.as_limits(None, 2) is None
    assert ck.as_limits([1, np.inf], 2, "limit", infinite="channel").tolist() == [1.0, np.inf]
    assert ck.as_limits(np.inf, 3, infinite="all") is None
    for bad in (0, -1, np.nan, np.inf):
        with pytest.raises(ArgumentError, match="umax must be positive"):
            ck.as_limits(bad, 1)
    with pytest.raises(ArgumentError, match="or inf for every input"):
        ck.as_limits([1, np.inf], 2, infinite="all")
    with pytest.raises(ArgumentError, match=r"umax must be one number or 2 \(one per input\)"):
        ck.as_limits([1, 2, 3], 2)
    with pytest.raises(ArgumentError, match="infinite must be one of"):
        ck.as_limits(1, 1, infinite="some")


@pytest.mark.parametrize("bad", [True, 2.0, "3", None, 2.5])
def test_as_count_refuses_what_is_not_a_whole_number(bad):
    with pytest.raises(ArgumentError, match="steps must be a whole number"):
        ck.as_count(bad, "steps")


def test_as_count_bounds():
    assert ck.as_count(np.int32(4), "steps", minimum=4) == 4
    with pytest.raises(ArgumentError, match="terminal_horizon must be at least 4, got 3"):
        ck.as_count(3, "terminal_horizon", minimum=4)
    with pytest.raises(ArgumentError, match=r"steps must be at most 10 \(MAX_STEPS\), got 11"):
        ck.as_count(11, "steps", maximum=10, why="(MAX_STEPS)")


def test_numbers():
    assert ck.as_positive("2.5", "dt") == 2.5
    assert ck.as_positive(np.inf, "tol", finite=False) == np.inf
    for bad in (0, -1, np.nan, np.inf, "x", None):
        with pytest.raises(ArgumentError, match="tol must be a positive number"):
            ck.as_positive(bad, "tol")
    assert ck.as_fraction(0, "f") == 0.0
    for bad in (1.0, -0.1, np.nan):
        with pytest.raises(ArgumentError, match=r"f must be .*\[0, 1\)"):
            ck.as_fraction(bad, "f")
    assert ck.as_positive_vector(0.1, "dts").tolist() == [0.1]
    with pytest.raises(ArgumentError, match="dts must be positive numbers"):
        ck.as_positive_vector([], "dts")
    with pytest.raises(ArgumentError, match=r"x must be in \(0, 2\]"):
        ck.as_number(0, "x", low=0, high=2, low_open=True)


def test_one_of():
    assert ck.one_of("zv", ("zv", "zvd"), "kind") == "zv"
    with pytest.raises(ArgumentError, match="kind must be one of zv, zvd, got 'pid'"):
        ck.one_of("pid", ("zv", "zvd"), "kind")
    with pytest.raises(ArgumentError, match="kind must be one of"):
        ck.one_of(["zv"], {"zv"}, "kind")  # unhashable


def test_a_check_names_its_argument_for_the_command_line():
    with pytest.raises(ArgumentError) as info:
        ck.as_count(0, "draws")
    assert info.value.argument == "draws" and str(info.value).startswith("draws ")
    with pytest.raises(ExportError) as info:  # a layer's own error type carries it too
        ck.as_vector([1.0], 2, "target", error=ExportError)
    assert info.value.argument == "target"
