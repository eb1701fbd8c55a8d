"""The move judgement on the shared definitions: settled, limit cycle, the belt mode."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from deadbeat.errors import ArgumentError
from deadbeat.hardware import detect_limit_cycle, oscillation_period, rig_terminal_horizon, settling
from deadbeat.hardware._judge import judge_move
from deadbeat.hardware._onboard import board_umax
from deadbeat.models import DiscreteModel, load_model

TARGET = np.array([3000.0, 1000.0])


def _settled_by_hand(counts, target, tol, rate_tol, hold):
    """The first k from which every later sample is inside both bands, the stretch >= hold,
    by a loop over candidate starts (independent of the vectorized scan)."""
    c = np.asarray(counts, dtype=float)
    for k in range(len(c)):
        ok = True
        for j in range(k, len(c)):
            rate = 0.0 if j == 0 else np.max(np.abs(c[j] - c[j - 1]))
            if np.max(np.abs(c[j] - target)) > tol or rate > rate_tol:
                ok = False
                break
        if ok:
            return k if len(c) - k >= hold else None
    return None


@given(arrays(float, st.tuples(st.integers(1, 25), st.just(2)),
              elements=st.integers(-6, 6).map(float)),
       st.integers(1, 6))
def test_settling_is_the_band_on_positions_and_differences_held(offsets, hold):
    counts = TARGET + np.cumsum(offsets, axis=0)
    assert settling(counts, TARGET, tol=5.0, rate_tol=2.0, hold=hold) == _settled_by_hand(
        counts, TARGET, 5.0, 2.0, hold)


def test_a_run_that_stopped_itself_is_not_asked_to_hold_again():
    # at the target from sample 1, still from sample 2 (the jump into it is sample 1's
    # difference): settled from 2 with the 2 samples the loop saw, not the 10 asked
    counts = np.r_[[[0.0, 0.0]], np.tile(TARGET, (3, 1))]
    assert judge_move(counts, TARGET, tol=25, rate_tol=2, hold=10, reason="stopped",
                      dt=0.005) == (2, False)
    assert judge_move(counts, TARGET, tol=25, rate_tol=2, hold=10, reason="done",
                      dt=0.005) == (None, False)


def _ring(rho_per_period, amplitude=80.0, period=22, samples=600):
    k = np.arange(samples)
    e = amplitude * rho_per_period ** (k / period) * np.sin(2 * np.pi * k / period)
    return np.c_[TARGET[0] + e, TARGET[1] + e / 3]


def test_a_sustained_ring_is_a_limit_cycle_and_a_decaying_one_is_not():
    assert detect_limit_cycle(_ring(1.0), TARGET, window=200)
    # 10 % per period: the old rig rule (second half of the window at least half as wide as
    # the first: 0.9^4.5 = 0.62 >= 0.5) called this a limit cycle; it is a decaying ring
    assert not detect_limit_cycle(_ring(0.9), TARGET, window=200)
    # a swing inside the settling band (encoder jitter held off target) is none either
    assert not detect_limit_cycle(_ring(1.0, amplitude=20.0), TARGET, tol=25.0, window=200)


def test_the_belt_mode_is_the_models_lightly_damped_mode():
    m = load_model("experiment")
    z = np.linalg.eigvals(m.A)
    belt = z[np.argmax(z.imag)]
    assert oscillation_period(m) == pytest.approx(2 * math.pi * m.dt / abs(np.angle(belt)))
    # a real negative eigenvalue (angle pi) and a heavily damped pair are no belt mode:
    # the old rule (largest angle) took the first for a 2-sample period
    A = np.diag([1.0, 0.95, -0.5, 0.3])
    A[2:, 2:] = [[0.2, 0.3], [-0.3, 0.2]]  # damping ratio ~0.8
    A[0, 0], A[1, 1] = 1.0, 0.95
    none = DiscreteModel(A, np.ones((4, 1)), 0.005)
    assert oscillation_period(none) == math.inf
    assert rig_terminal_horizon(none) == 16


def test_an_on_board_limit_must_be_positive():
    m = load_model("experiment")
    with pytest.raises(ArgumentError, match="umax must be positive"):
        board_umax(m, -900)
    assert board_umax(m, float("inf")) is None
