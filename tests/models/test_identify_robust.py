"""The robust mode on short quantized runs with glitches the feedback used (issue 18, item 2).

The runs: the paper's experiment model under the paper's protocol (pre-move velocity, +448
for six samples, then the PD law) or under the PD law with a PRBS of +-448 added, 41 to 100
samples, whole counts, the command within the DAC range and the plant's torque saturated at
1300 counts (the log records the limit, as the rig's test run does). Glitches: on up to a
fifth of the transitions, at random rows (the run's first and last included), of random
sign and size 50 to 5000 counts (log-uniform), on a random position column; the PD law
computes its command from the glitched reading, so the plant's motion depends on them.
"""

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from deadbeat.models import IdentificationWarning, TestLog, identify, load_model, prbs

EXPERIMENT = load_model("experiment")
PD = np.array([0.5, 0.0, 3.0, 0.0])
UMAX = 1300.0
#: The design point of the robust mode: glitches on up to a fifth of the transitions.
GLITCH_SHARE = 0.2


def glitched_run(seed: int, *, share: float = GLITCH_SHARE):
    """(log with glitches, the same log without them, the glitched samples)."""
    rng = np.random.default_rng(seed)
    T = int(rng.integers(41, 101))
    protocol = "paper" if rng.random() < 0.5 else "prbs"
    A, B = EXPERIMENT.A, EXPERIMENT.B.ravel()
    v0 = rng.uniform(10, 40)
    x = np.array([0.0, 0.0, v0, v0 / 3])
    aim = rng.uniform(3000, 9000)
    target = np.array([aim, aim / 3, 0.0, 0.0])
    k = int(rng.integers(1, max(1, math.floor(share * (T - 1))) + 1))
    rows = rng.choice(T, k, replace=False)
    cols = rng.integers(0, 2, k)
    sizes = np.round(np.exp(rng.uniform(np.log(50), np.log(5000), k)) * rng.choice([-1, 1], k))
    glitch = np.zeros((T, 2))
    glitch[rows, cols] = sizes
    dither = prbs(T, amplitude=448.0, hold=int(rng.integers(1, 4)),
                  seed=int(rng.integers(1, 1000))).values[:, 0]
    prev = np.round(x[:2] - x[2:])
    measured, true, commands = [], [], []
    for t in range(T):
        p = np.round(x[:2])
        seen = p + glitch[t]
        u = np.round(PD @ (np.r_[seen, seen - prev] - target))  # the feedback uses the glitch
        u = 448.0 if protocol == "paper" and t < 6 else (u + (dither[t] if protocol == "prbs"
                                                              else 0.0))
        u = float(np.clip(u, -2048, 2047))
        measured.append(seen)
        true.append(p)
        commands.append(u)
        prev = seen
        x = A @ x + B * np.clip(u, -UMAX, UMAX)  # the plant's torque saturates
    meta = {"dt": 0.005, "inputs": ["dac"], "positions": ["motor", "load"], "umax": [UMAX]}

    def log(P):
        return TestLog(["motor", "load", "dac"], np.c_[np.array(P), commands], meta)

    names = ("motor", "load")
    return log(measured), log(true), sorted((int(r), names[c]) for r, c in zip(rows, cols,
                                                                               strict=True))


def scaled_change(fit, clean) -> float:
    """Relative change of the fitted rows of [A B], each column scaled by the RMS of its
    regressor (units cancel: the change in the one-step prediction per unit of data)."""
    s = clean.column_scale
    T = np.c_[fit.A, fit.B][:2] * s
    T0 = np.c_[clean.A, clean.B][:2] * s
    return float(np.linalg.norm(T - T0) / np.linalg.norm(T0))


@pytest.mark.filterwarnings("ignore::deadbeat.models.IdentificationWarning")
@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_every_glitch_found_by_row_and_the_fit_is_the_clean_one(seed):
    bad, clean, glitches = glitched_run(seed)
    res = identify(bad, robust=True)
    ref = identify(clean)
    assert sorted((s.row, s.column) for s in res.spurious) == glitches
    assert list(res.outliers) == sorted({r for r, _ in glitches})
    assert scaled_change(res, ref) < 0.01
    # the errors are the glitches, to within the estimate's own error (measured over 1234
    # glitches: median 0.3 count, 99th percentile 1.1, largest 2.1; the quantization is
    # 0.29 count RMS)
    for s in res.spurious:
        col = bad.index(s.column)
        assert s.error == pytest.approx(bad.data[s.row, col] - clean.data[s.row, col], abs=3.0)


@pytest.mark.filterwarnings("ignore::deadbeat.models.IdentificationWarning")
@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1))
@example(24223286)  # a start whose repair left the regressors rank-deficient (was LinAlgError)
def test_clean_runs_give_exactly_the_plain_fit(seed):
    _, clean, _ = glitched_run(seed)
    res = identify(clean, robust=True)
    plain = identify(clean)
    assert res.spurious == () and res.outliers == ()
    np.testing.assert_array_equal(res.A, plain.A)
    np.testing.assert_array_equal(res.B, plain.B)


def test_the_issues_case_two_glitches_the_feedback_used():
    """The issue's failure: 41 whole-count samples (PD 0.5/3 with the +448 override), two
    glitches of several hundred counts that the PD feedback also reacted to. The old robust
    mode started from the plain fit, reported nothing and returned a real pole at 1.03."""
    rng_rows = [(14, "motor", 600.0), (27, "load", -400.0)]
    T = 41
    A, B = EXPERIMENT.A, EXPERIMENT.B.ravel()
    x = np.array([0.0, 0.0, 20.0, 6.7])
    prev = np.round(x[:2] - x[2:])
    glitch = np.zeros((T, 2))
    for r, c, v in rng_rows:
        glitch[r, ("motor", "load").index(c)] = v
    P, Pc, U = [], [], []
    for t in range(T):
        p = np.round(x[:2])
        seen = p + glitch[t]
        u = 448.0 if t < 6 else float(np.round(PD @ (np.r_[seen, seen - prev]
                                                    - [9000, 3000, 0, 0])))
        P.append(seen)
        Pc.append(p)
        U.append(u)
        prev = seen
        x = A @ x + B * u
    meta = {"dt": 0.005, "inputs": ["dac"], "positions": ["motor", "load"]}
    bad = TestLog(["motor", "load", "dac"], np.c_[P, U], meta)
    clean = TestLog(["motor", "load", "dac"], np.c_[Pc, U], meta)
    with pytest.warns(IdentificationWarning):
        plain = identify(bad)
    assert np.max(np.abs(plain.eigenvalues)) > 1.01 or np.min(np.abs(plain.eigenvalues)) < 0.8
    res = identify(bad, robust=True)
    assert [(s.row, s.column) for s in res.spurious] == [(r, c) for r, c, _ in rng_rows]
    ref = identify(clean)
    np.testing.assert_allclose(res.eigenvalues, ref.eigenvalues, atol=2e-3)
    assert scaled_change(res, ref) < 0.01


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_beyond_the_design_point_the_fit_is_not_silent(seed):
    """Glitches on 30% of the rows, all the same +500 counts: two thirds of the equations
    spoiled, beyond what any estimator can sort out from 80 samples. Whatever robust mode
    returns then, it says that the model is not one to trust."""
    rng = np.random.default_rng(seed)
    U = rng.normal(size=(80, 1))
    X = np.round(EXPERIMENT.simulate(np.zeros(4), U * 300)[:, :2])
    X[rng.choice(81, 24, replace=False), 0] += 500
    with pytest.warns(IdentificationWarning):
        res = identify((X, U), dt=0.005, positions=["m", "l"], robust=True)
    assert res.warnings
