"""Onset of sustained oscillation: vectorized multisection and plain bisection."""

from __future__ import annotations

import numpy as np
import pytest

from deadbeat.analysis import (
    DEFAULT_ONSET_RTOL,
    bisect_onset,
    find_onset,
    saturated_deadbeat,
    simulate_closed_loop,
)
from deadbeat.errors import ModelError
from deadbeat.models import DiscreteModel
from deadbeat.synthesis import LinearFeedback

E0 = np.array([-30.0, -10.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def onset(experiment):
    m, G = experiment
    return find_onset(m, G, E0)


def test_onset_between_paper_levels(onset):
    # the paper brackets the onset between 183,550 (oscillates) and 184,000 (settles)
    assert 183_550 < onset.lower < onset.upper < 184_000
    assert (onset.upper - onset.lower) <= DEFAULT_ONSET_RTOL * onset.upper
    assert onset.lower <= onset.onset <= onset.upper
    assert onset.monotone and onset.note == ""


def _independent_run(m, level, steps):
    """``e+ = A e + B sat(g e)`` by a plain loop, with the gain from python-control's
    Ackermann formula (all poles at 0): no deadbeat code but the model's numbers."""
    import control

    g = -np.asarray(control.acker(m.A, m.B, np.zeros(m.n))).reshape(1, -1)
    e = E0.copy()
    E = np.empty((steps + 1, m.n))
    E[0] = e
    for k in range(steps):
        e = m.A @ e + m.B @ np.clip(g @ e, -level, level)
        E[k + 1] = e
    return E


def test_reported_bracket_ends_by_an_independent_simulation(experiment, onset):
    m, _ = experiment
    steps = 6000
    above = _independent_run(m, onset.upper, steps)
    assert np.abs(above[-200:]).max() <= 1e-3 * np.abs(E0).max()  # settled, stays settled
    below = _independent_run(m, onset.lower, steps)
    late = np.abs(below[-1000:, 0]).max()
    earlier = np.abs(below[2000:3000, 0]).max()
    # sustained: thousands of samples later the swing is as wide (not decaying toward 0)
    # and far outside any settling band
    assert late >= 0.5 * earlier and late > 1e3 * np.abs(E0).max()


def test_bracket_ends_behave_as_reported(experiment, onset):
    m, G = experiment
    assert saturated_deadbeat(m, G, E0, umax=onset.upper).settled
    low = saturated_deadbeat(m, G, E0, umax=onset.lower)
    assert not low.settled and low.limit_cycle


def test_vectorized_agrees_with_plain_bisection(experiment, onset):
    m, G = experiment

    def settles(level):
        return simulate_closed_loop(m, LinearFeedback(G, umax=level), E0, steps=400).settled

    plain = bisect_onset(settles, 150_000, 240_000, rtol=1e-5)
    assert plain.lower <= onset.upper and onset.lower <= plain.upper
    assert plain.onset == pytest.approx(onset.onset, rel=1e-5)


def test_levels_per_round_one_is_bisection_like(experiment, onset):
    m, G = experiment
    r = find_onset(m, G, E0, lower=150_000, upper=240_000, rtol=1e-4, levels_per_round=1)
    assert r.evaluations == 2 + r.rounds
    assert r.lower <= onset.upper and onset.lower <= r.upper


def test_no_onset_when_it_always_settles():
    m = DiscreteModel([[0.5]], [[1.0]], 0.1)  # stable: any level settles
    r = find_onset(m, [[-0.5]], [1.0])
    assert r.onset is None and "settles at every level" in r.note


def test_no_onset_when_it_never_settles():
    m = DiscreteModel([[2.0]], [[1.0]], 0.1)
    r = find_onset(m, [[0.0]], [1.0])  # no feedback on an unstable plant
    assert r.onset is None and "does not settle even without saturation" in r.note


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rtol": 0.0}, "rtol must be in"),
        ({"lower": 5.0, "upper": 1.0}, "bracket must satisfy"),
        ({"levels_per_round": 0}, "levels_per_round must be at least 1"),
        ({"weights": [-1.0]}, "weights must be positive"),
    ],
)
def test_find_onset_bad_input(experiment, kwargs, match):
    m, G = experiment
    with pytest.raises(ModelError, match=match):
        find_onset(m, G, E0, **kwargs)


def test_bisect_onset_needs_a_bracket():
    with pytest.raises(ModelError, match="settles at the lower level"):
        bisect_onset(lambda s: True, 1.0, 2.0)
    with pytest.raises(ModelError, match="does not settle at the upper level"):
        bisect_onset(lambda s: False, 1.0, 2.0)
