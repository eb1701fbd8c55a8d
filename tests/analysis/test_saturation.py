"""Saturated closed loop: the saturation study (docs/paper-notes.md) and the run classification."""

from __future__ import annotations

import numpy as np
import pytest

from deadbeat.analysis import (
    DEFAULT_TOL_FRACTION,
    saturated_deadbeat,
    simulate_closed_loop,
)
from deadbeat.errors import ModelError
from deadbeat.models import DiscreteModel
from deadbeat.synthesis import LinearFeedback

E0 = np.array([-30.0, -10.0, 0.0, 0.0])


# ------------------------------------------------------------------ the paper's study
def test_unsaturated_peak_command_and_four_steps(experiment):
    m, G = experiment
    run = saturated_deadbeat(m, G, E0)
    assert run.peak_command == pytest.approx(240_979, rel=1e-3)
    assert np.max(np.abs(run.states[4:])) < 1.0  # every error under 1 count after 4 steps
    assert run.settled_step == 4
    assert not run.limit_cycle


@pytest.mark.parametrize("level", [240_000, 230_000])
def test_high_levels_settle_within_six_steps(experiment, level):
    m, G = experiment
    run = saturated_deadbeat(m, G, E0, umax=level)
    assert run.settled_step is not None and run.settled_step <= 6
    assert np.max(np.abs(run.commands)) <= level
    assert np.any(run.saturated)  # the level does bite


@pytest.mark.parametrize("level", [200_000, 190_000, 184_000])
def test_lower_levels_still_settle(experiment, level):
    m, G = experiment
    run = saturated_deadbeat(m, G, E0, umax=level)
    assert run.settled and run.outcome == "settled"
    assert not run.limit_cycle


@pytest.mark.parametrize("level", [183_550, 150_000])
def test_below_onset_limit_cycle(experiment, level):
    m, G = experiment
    run = saturated_deadbeat(m, G, E0, umax=level)
    assert run.limit_cycle and run.outcome == "limit-cycle"
    assert run.settled_step is None


def test_limit_cycle_period_and_swing_at_150000(experiment):
    m, G = experiment
    run = saturated_deadbeat(m, G, E0, umax=150_000)
    assert 29 <= run.period_samples <= 33
    assert run.period_s == pytest.approx(run.period_samples * m.dt)
    # paper-notes.md: g^T x swings to about 730 S.
    assert run.command_amplitude[0] / 150_000 == pytest.approx(730, rel=0.1)
    assert run.amplitude.shape == (4,) and np.all(run.amplitude > 0)


def test_settled_step_is_first_step_staying_within_tol(experiment):
    m, G = experiment
    run = saturated_deadbeat(m, G, E0, umax=190_000)
    k = run.settled_step
    err = np.max(np.abs(run.states), axis=1)
    assert np.all(err[k:] <= run.tol) and err[k - 1] > run.tol
    assert run.tol == pytest.approx(DEFAULT_TOL_FRACTION * 30)


def test_tol_changes_settled_step_under_model_error(experiment):
    m, G = experiment
    plant = m.replace(B=m.B * 1.02)  # geometric, not exact, convergence
    loose = saturated_deadbeat(m, G, E0, tol=1.0, plant=plant)
    tight = saturated_deadbeat(m, G, E0, tol=1e-6, plant=plant)
    assert loose.settled and tight.settled
    assert tight.settled_step > loose.settled_step


# ------------------------------------------------------------------ general controllers
def test_simulate_closed_loop_matches_fast_path(experiment):
    m, G = experiment
    for level in (184_000, 150_000):
        slow = simulate_closed_loop(m, LinearFeedback(G, umax=level), E0, steps=300)
        fast = saturated_deadbeat(m, G, E0, umax=level, steps=300)
        # Same loop, different summation order (the fast path forms x @ [A^T | G^T]); the
        # rounding difference grows with the unstable mode (1.018/step) to ~1e-9 in 300 steps.
        np.testing.assert_allclose(slow.states, fast.states, rtol=1e-8, atol=1e-9)
        assert slow.settled_step == fast.settled_step
        assert slow.limit_cycle == fast.limit_cycle
        np.testing.assert_array_equal(slow.saturated, fast.saturated)
        assert len(slow.statuses) == 300


def test_statuses_and_plant_are_used(experiment):
    m, G = experiment

    class Counting:
        umax = None

        def reset(self):
            self.k = 0
            self.status = "ok"

        def make_step(self, e):
            self.k += 1
            self.status = "fallback" if self.k % 2 else "ok"
            return G @ e

    plant = m.replace(A=m.A * 1.001)
    run = simulate_closed_loop(m, Counting(), E0, steps=6, plant=plant)
    assert run.statuses == ("fallback", "ok") * 3
    expected = plant.A @ E0 + plant.B @ (G @ E0)
    np.testing.assert_allclose(run.states[1], expected)


# ------------------------------------------------------------------ classification
def _rotation(period: int, radius: float = 1.0) -> DiscreteModel:
    th = 2 * np.pi / period
    A = radius * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return DiscreteModel(A, [[0.0], [1.0]], 0.01)


def test_sustained_linear_oscillation_is_a_limit_cycle_with_its_period():
    m = _rotation(20)
    run = saturated_deadbeat(m, np.zeros((1, 2)), [1.0, 0.0])
    assert run.limit_cycle and run.period_samples == pytest.approx(20, rel=1e-3)


def test_decaying_oscillation_not_settled_is_not_a_limit_cycle():
    m = _rotation(20, radius=0.995)  # 10% decay per period, still above tol after 200 steps
    run = saturated_deadbeat(m, np.zeros((1, 2)), [1.0, 0.0], steps=200, tol=1e-6)
    assert not run.settled and not run.limit_cycle
    assert run.outcome == "decaying"


def test_growing_oscillation_is_diverging():
    m = _rotation(20, radius=1.01)
    run = saturated_deadbeat(m, np.zeros((1, 2)), [1.0, 0.0])
    assert run.outcome == "diverging" and not run.limit_cycle


def test_exact_periodic_saturation_pattern_gives_integer_period():
    # x+ = -2x + sat(1.5 x): the orbit +-1 alternates saturation signs exactly (period 2).
    m = DiscreteModel([[-2.0]], [[1.0]], 0.01)
    run = saturated_deadbeat(m, [[1.5]], [1.0], umax=1.0, steps=200)
    assert run.limit_cycle and run.period_samples == 2.0
    assert run.saturated[-4:, 0].tolist() == [1, -1, 1, -1]
    assert run.command_amplitude[0] == pytest.approx(1.5)


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"x0": [1.0, 2.0, 3.0]}, "x0 must have 4 entries"),
        ({"x0": [np.nan, 0, 0, 0]}, "x0 must be finite"),
        ({"umax": -5.0}, "umax must be positive"),
        ({"umax": [1.0, 2.0]}, r"umax must be one number or 1 \(one per input\)"),
        ({"tol": 0.0}, "tol must be a positive number"),
        ({"steps": 0}, "steps must be at least 1"),
        ({"G": np.ones((1, 3))}, "G must be 1x4"),
        ({"plant": DiscreteModel([[1.0]], [[1.0]], 0.005)}, "plant must have 4 states"),
    ],
)
def test_bad_input_raises(experiment, kwargs, match):
    m, G = experiment
    args = {"G": G, "x0": E0, **kwargs}
    G_, x0 = args.pop("G"), args.pop("x0")
    with pytest.raises(ModelError, match=match):
        saturated_deadbeat(m, G_, x0, **args)


def test_plant_with_another_sample_time_is_refused(experiment):
    m, G = experiment
    plant = m.replace(dt=0.01)
    with pytest.raises(ModelError, match=r"plant must have the model's sample time 0\.005 s, "
                       r"got 0\.01 s"):
        saturated_deadbeat(m, G, E0, plant=plant)
    with pytest.raises(ModelError, match="plant must have the model's sample time"):
        simulate_closed_loop(m, LinearFeedback(G), E0, plant=plant)

def test_controller_must_be_a_controller(experiment):
    m, _ = experiment
    with pytest.raises(ModelError, match="controller must have a reset"):
        simulate_closed_loop(m, object(), E0)


def test_controller_returning_wrong_size_raises(experiment):
    m, _ = experiment
    bad = LinearFeedback(np.ones((2, 4)))
    with pytest.raises(ModelError, match="controller returned 2 command"):
        simulate_closed_loop(m, bad, E0)


def test_constant_error_is_an_offset_not_an_oscillation():
    m = DiscreteModel([[1.0]], [[0.0]], 0.01)  # the input cannot move the state
    run = saturated_deadbeat(m, [[1.0]], [1.0], umax=0.5)
    assert run.outcome == "offset" and not run.limit_cycle and not run.settled


# ------------------------------------------------------------------ renamed: limit -> umax
def test_limit_is_the_deprecated_name_of_umax(experiment):
    m, G = experiment
    run = saturated_deadbeat(m, G, E0, umax=150_000)
    with pytest.warns(DeprecationWarning, match="use SaturationRun.umax"):
        np.testing.assert_array_equal(run.limit, run.umax)
    with pytest.warns(DeprecationWarning, match="umax"):
        old = saturated_deadbeat(m, G, E0, limit=150_000)  # still accepted, with a warning
    assert old.limit_cycle and old.period_samples == run.period_samples
    with pytest.raises(ModelError, match="give umax= only"):
        saturated_deadbeat(m, G, E0, umax=150_000, limit=150_000)
