"""What every identification says about itself (issue 18, items 1 and 4; issue 13, logs).

The actuator limit, rows logged twice, the offset term, the standard errors of the modes,
and the sentences that say a model is not physical or not supported by the data.
"""

import math
import warnings

import numpy as np
import pytest

from deadbeat.errors import IdentificationError
from deadbeat.models import (
    DiscreteModel,
    IdentificationWarning,
    TestLog,
    identify,
    load_model,
    prbs,
)
from deadbeat.models._identify_checks import EXCITATION_RSE_WARN

EXPERIMENT = load_model("experiment")
#: The experiment model made an exact differenced-state model (its printed b3 differs from
#: b1 by rounding): data from it fit without any residual.
_A, _B = EXPERIMENT.A.copy(), EXPERIMENT.B.copy()
_A[2:], _B[2:] = _A[:2] - np.c_[np.eye(2), np.zeros((2, 2))], _B[:2]
DIFFERENCED = DiscreteModel(_A, _B, 0.005, EXPERIMENT.states)
META = {"dt": 0.005, "inputs": ["dac"], "positions": ["motor", "load"]}


def quiet_identify(*args, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        return identify(*args, **kw)


def run_of(model, U, x0=(0.0, 0.0, 20.0, 6.7), *, plant_limit=None, quantize=True):
    """Positions (whole counts) of ``model`` (differenced counts) under ``U``; the plant
    receives ``U`` clipped at ``plant_limit``."""
    q = np.round if quantize else (lambda v: v)
    x = np.array(x0, dtype=float)
    P = []
    for u in U:
        P.append(q(x[:2]))
        v = u if plant_limit is None else np.clip(u, -plant_limit, plant_limit)
        x = model.A @ x + model.B[:, 0] * v
    P.append(q(x[:2]))
    return np.array(P)


# ---------------------------------------------------------------- item 1: the input the plant got
def test_inputs_are_clipped_at_the_actuator_limit_of_the_log():
    U = prbs(80, amplitude=2000.0, seed=2).values[:, 0]
    P = run_of(EXPERIMENT, U, plant_limit=1300.0)
    logged = TestLog(["motor", "load", "dac"], np.c_[P, np.r_[U, 0.0]], {**META, "umax": 1300})
    received = TestLog(["motor", "load", "dac"], np.c_[P, np.r_[np.clip(U, -1300, 1300), 0.0]],
                       META)
    res = quiet_identify(logged)
    ref = quiet_identify(received)
    np.testing.assert_array_equal(res.A, ref.A)
    np.testing.assert_array_equal(res.B, ref.B)
    assert res.clipped == int(np.count_nonzero(np.abs(U[1:]) > 1300))  # row 0: no state
    assert res.model.meta["umax"] == [1300.0] and res.umax.tolist() == [1300.0]
    assert res.model.recorded_limits().tolist() == [1300.0]  # the saturating controller's
    # the command as logged (2000) is not what the plant received: that fit is off
    raw = quiet_identify(logged, umax=math.inf)
    assert raw.clipped == 0
    assert np.abs(raw.B - ref.B).max() > 0.05 * np.abs(ref.B).max()
    # an argument overrides the log's
    np.testing.assert_array_equal(quiet_identify(received, umax=1300).A, ref.A)


@pytest.mark.parametrize("umax, match", [
    (-1, "expected the actuator limit as one positive number or 1"),
    ([1, 2], "one positive number or 1"),
    ("x", "one positive number"),
    (True, "one positive number"),
])
def test_a_bad_actuator_limit_is_named(umax, match):
    U = prbs(40, amplitude=400.0, seed=1).values[:, 0]
    log = TestLog(["motor", "load", "dac"], np.c_[run_of(EXPERIMENT, U), np.r_[U, 0]],
                  {**META, "umax": umax}, source="t.csv")
    with pytest.raises(IdentificationError, match="t.csv: field 'umax' of the log's metadata"):
        identify(log)
    with pytest.raises(IdentificationError, match=match):
        identify(TestLog(log.columns, log.data, META), umax=umax)


# ---------------------------------------------------------------- issue 13: rows logged twice
def test_a_log_whose_every_row_is_duplicated_is_warned_about():
    U = prbs(41, amplitude=448.0, seed=3).values[:, 0]
    rows = np.c_[run_of(EXPERIMENT, U), np.r_[U, 0]]
    doubled = TestLog(["motor", "load", "dac"], np.repeat(rows, 2, axis=0), META,
                      source="twice.csv")
    with pytest.warns(IdentificationWarning, match=r"twice.csv: data row\(s\) 3, 5, 7, .* "
                      r"repeat the row before them exactly .* while the plant was moving"):
        res = identify(doubled)
    assert res.duplicates == tuple(range(3, 82, 2))  # every copy after the first pair
    assert any("logged twice" in w for w in res.warnings)
    # the same run once: no such warning; a rest stretch (rows equal, not moving) is no repeat
    single = quiet_identify(TestLog(doubled.columns, rows, META))
    assert single.duplicates == ()
    rest = np.r_[rows, np.tile(rows[-1], (5, 1))]
    rest[-6:, 2] = 0.0
    assert quiet_identify(TestLog(doubled.columns, rest, META)).duplicates == ()


# ---------------------------------------------------------------- issue 13: excitation resolved
def test_a_pd_only_run_that_saturates_is_warned_about(tmp_path):
    """Issue 13: the simulated rig's test run without the override saturates its PD law and
    was accepted at 11% excitation without a word."""
    from deadbeat.hardware import SimRig, test_run

    with SimRig() as rig:
        run = test_run(rig, tmp_path / "pd.csv", override_steps=0, umax=2047, assess=False)
    with pytest.warns(IdentificationWarning, match=r"input 'dac' is not excited enough"):
        res = identify(run.path, umax=math.inf)
    assert 0.05 < res.excitation[0] < 0.2  # the fixed share accepts it (EXCITATION_TOL 1%)
    assert res.input_rse[0] > EXCITATION_RSE_WARN  # what the fit resolves does not


def test_input_resolution_is_the_relative_standard_error_of_b():
    rng = np.random.default_rng(4)
    true = DiscreteModel([[0.9, 0.2], [-0.2, 0.9]], [[0.5], [1.0]], 0.01)
    U = rng.normal(size=(400, 1))
    X = true.simulate([0, 0], U)
    X = X + 0.02 * rng.normal(size=X.shape)
    res = quiet_identify((X, U), dt=0.01)
    # the standard errors of B from the covariance, against least squares done by hand
    Z = np.c_[X[:-1], U]
    resid = X[1:] - Z @ np.c_[res.A, res.B].T
    sigma2 = np.sum(resid**2, axis=0) / (Z.shape[0] - 3)
    var_b = np.linalg.inv(Z.T @ Z)[2, 2] * sigma2
    expect = math.sqrt(var_b.sum()) / np.linalg.norm(res.B)
    assert res.input_rse[0] == pytest.approx(expect, rel=1e-6)


# ---------------------------------------------------------------- the offset term
def test_an_offset_carries_a_constant_disturbance():
    """Coulomb friction in a one-directional run is a constant torque: with the offset term
    the fit is exact; without it, biased."""
    friction = -320.0
    U = 700.0 + prbs(120, amplitude=250.0, seed=5).values[:, 0]
    P = run_of(DIFFERENCED, U + friction, x0=(0.0, 0.0, 0.0, 0.0), quantize=False)
    log = TestLog(["motor", "load", "dac"], np.c_[P, np.r_[U, 0]], {**META, "offset": True})
    res = quiet_identify(log)  # the log's 'offset' turns it on
    assert res.offset is not None
    np.testing.assert_allclose(res.A, DIFFERENCED.A, atol=1e-9)
    np.testing.assert_allclose(res.offset[:2], DIFFERENCED.B[:2, 0] * friction, rtol=1e-7)
    plain = quiet_identify(log, offset=False)
    assert plain.offset is None
    assert np.abs(plain.A - DIFFERENCED.A).max() > 1e-4
    with pytest.raises(IdentificationError, match="field 'offset' of the log's metadata"):
        identify(TestLog(log.columns, log.data, {**META, "offset": "yes"}))


# ---------------------------------------------------------------- item 4: not physical
def test_the_rigid_body_pair_of_the_rigs_default_run_is_said(tmp_path):
    """Issue 18: from the simulated rig's own 41-sample test run the fit put the rigid-body
    poles as a complex pair and nothing said so."""
    from deadbeat.hardware import SimRig, test_run

    with SimRig() as rig:
        run = test_run(rig, tmp_path / "t.csv", assess=False)
    with pytest.warns(IdentificationWarning, match="the eigenvalue nearest 1 is a complex pair"):
        res = identify(run.path)
    near = res.eigenvalues[np.argmin(np.abs(res.eigenvalues - 1))]
    assert abs(near.imag) > 0.01
    imposed = quiet_identify(run.path, unit_eigenvalue=True)
    assert not any("complex pair" in w for w in imposed.warnings)
    assert np.min(np.abs(imposed.eigenvalues - 1)) < 1e-12


def test_an_unstable_eigenvalue_beyond_its_uncertainty_is_said():
    """The paper's own identified model has a real eigenvalue at 1.018: data from it say
    so, with many standard errors; data from a stable model near the circle do not."""
    U = prbs(400, amplitude=448.0, seed=6).values[:, 0]
    P = run_of(EXPERIMENT, U)
    with pytest.warns(IdentificationWarning, match=r"eigenvalue 1\.01\d+ lies outside the unit "
                      r"circle .* standard errors outside"):
        identify(TestLog(["motor", "load", "dac"], np.c_[P, np.r_[U, 0]], META))
    rng = np.random.default_rng(7)
    stable = DiscreteModel([[0.999, 0.05], [0.0, 0.5]], [[0.0], [1.0]], 0.01)
    U = rng.normal(size=(60, 1))
    X = stable.simulate([1.0, 0.0], U) + 0.05 * rng.normal(size=(61, 2))
    res = quiet_identify((X, U), dt=0.01)
    assert not any("outside the unit circle" in w for w in res.warnings)


def test_modes_outside_the_sampled_band_are_said():
    rng = np.random.default_rng(8)
    slow = DiscreteModel(0.999 * np.array([[math.cos(0.01), math.sin(0.01)],
                                           [-math.sin(0.01), math.cos(0.01)]]),
                         [[0.0], [1.0]], 0.01)  # period 2 pi / 0.01 samples: 6.3 s
    U = rng.normal(size=(100, 1))
    X = slow.simulate([1.0, 0.0], U)
    with pytest.warns(IdentificationWarning, match=r"period of 6.2\d s, longer than the longest "
                      r"run \(1.01 s\)"):
        identify((X, U), dt=0.01)
    flip = DiscreteModel([[-0.6, 0.0], [0.3, 0.8]], [[1.0], [0.5]], 0.01)
    X = flip.simulate([0.0, 0.0], U)
    with pytest.warns(IdentificationWarning, match=r"eigenvalue -0.6 is negative: an "
                      "oscillation at the Nyquist frequency"):
        identify((X, U), dt=0.01)


def test_a_clean_rich_run_gets_no_warning():
    U = prbs(200, amplitude=448.0, seed=9).values[:, 0]
    model = DiscreteModel(EXPERIMENT.A * 0.98, EXPERIMENT.B, 0.005, EXPERIMENT.states)
    X = model.simulate([0.0, 0.0, 0.0, 0.0], U.reshape(-1, 1))
    with warnings.catch_warnings():
        warnings.simplefilter("error", IdentificationWarning)
        res = identify((X, U), dt=0.005, states=list(EXPERIMENT.states))
    assert res.warnings == ()


def test_the_standard_errors_of_a_mode_are_its_spread():
    """The period and damping standard errors from the fit's covariance against their spread
    over 200 draws of the equation noise of the same run (first-order propagation of the
    least-squares covariance: within 20%)."""
    true = load_model("belt-drive")
    U = prbs(300, amplitude=2.0, hold=2, seed=10).values
    rng = np.random.default_rng(11)
    periods, dampings, se_p, se_d = [], [], [], []
    for _ in range(200):
        X = np.zeros((301, 4))
        for k in range(300):
            X[k + 1] = true.A @ X[k] + true.B @ U[k] + 1e-4 * rng.normal(size=4)
        m = quiet_identify((X, U), dt=true.dt, states=list(true.states)).modes[0]
        periods.append(m.period)
        dampings.append(m.damping)
        se_p.append(m.period_se)
        se_d.append(m.damping_se)
    assert np.std(periods) == pytest.approx(np.mean(se_p), rel=0.2)
    assert np.std(dampings) == pytest.approx(np.mean(se_d), rel=0.2)


# ------------------------------------------------------------------------------ late samples
def _late_run(late_at, U, x0=(0.0, 0.0, 20.0, 6.7)):
    """Positions of DIFFERENCED under ``U``, where each sample in ``late_at`` was taken one
    period late by a host-paced loop: the command before it acted for two periods, and the
    loop, catching up with its schedule, took the next sample at once (the sample loop's
    ``late`` case), so that no model explains the transitions around it."""
    x = np.asarray(x0, dtype=float)
    P = [x[:2].copy()]
    for k in range(U.size - 1):
        if k not in late_at:  # a late sample's command acts for no time before the next
            x = DIFFERENCED.A @ x + DIFFERENCED.B[:, 0] * U[k]
            if k + 1 in late_at:
                x = DIFFERENCED.A @ x + DIFFERENCED.B[:, 0] * U[k]  # held a period longer
        P.append(x[:2].copy())
    return np.array(P)


def test_late_samples_are_left_out_and_their_runs_split():
    U = prbs(81, amplitude=448.0, seed=5).values[:, 0]
    late_at = {20, 45}
    P = _late_run(late_at, U)
    n = P.shape[0]
    late = np.zeros(n)
    for r in late_at:
        late[r] = 1.0
    rows = np.c_[P, U[:n], late]
    flagged = TestLog(["motor", "load", "dac", "late"], rows, META, source="busy.csv")
    with pytest.warns(IdentificationWarning, match=r"busy.csv: data row\(s\) 20, 45 were "
                      r"sampled late .* left out, their runs split there"):
        res = identify(flagged)
    assert res.late == (20, 45)
    assert res.summary()["late_rows"] == [20, 45]
    # every transition left is the model's: the fit is exact
    np.testing.assert_allclose(res.model.A, DIFFERENCED.A, atol=1e-8)
    np.testing.assert_allclose(res.model.B, DIFFERENCED.B, atol=1e-10)
    # the same log read without its late column: the held commands bias the fit
    blind = quiet_identify(TestLog(["motor", "load", "dac"], rows[:, :3], META))
    assert blind.late == ()
    assert np.abs(blind.model.B - DIFFERENCED.B).max() > 1e-3 * np.abs(DIFFERENCED.B).max()


def test_a_late_column_that_is_not_a_flag_is_refused():
    U = prbs(41, amplitude=448.0, seed=3).values[:, 0]
    rows = np.c_[run_of(EXPERIMENT, U), np.r_[U, 0], np.zeros(42)]
    rows[7, 3] = 2.0
    with pytest.raises(IdentificationError, match=r"bad.csv: column 'late' must be 0 or 1 .* "
                       r"got 2.0 in data row\(s\) 7"):
        identify(TestLog(["motor", "load", "dac", "late"], rows, META, source="bad.csv"))
