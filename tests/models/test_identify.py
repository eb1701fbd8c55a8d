"""Identification from test runs (issue 3)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deadbeat.errors import IdentificationError
from deadbeat.models import (
    DiscreteModel,
    LogWriter,
    TestLog,
    identify,
    load_model,
    prbs,
    step_override,
)

EXPERIMENT = load_model("experiment")
PD = np.array([0.5, 0.0, 3.0, 0.0])  # the paper's PD: 0.5 on motor position, 3 on its difference
TARGET = (9000.0, 3000.0)


def experiment_run(
    *, steps=41, v0=(20.0, 6.7), target=TARGET, override=True, quantize=True, plant=EXPERIMENT
):
    """The paper's identification run, simulated on the experiment model.

    Counters zeroed with the motor turning (20 counts per sample, the load at a third:
    the belt ratio); the command is +448 for the first 6 steps, then the PD law
    ``u = 0.5 e1 + 3 e3`` on the error from the target. The paper's sign: B is negative
    (positive DAC counts decelerate the motor), so the positive PD gains stabilize the
    loop. Encoders and the DAC work in whole counts; velocities are differences of the
    measured positions.
    """
    A, B = plant.A, plant.B.ravel()
    q = np.round if quantize else (lambda v: v)
    signal = step_override(steps)
    x = np.array([0.0, 0.0, *v0])
    t = np.array([*target, 0.0, 0.0])
    prev = q(x[:2] - x[2:])
    rows = []
    for k in range(steps):
        meas = q(x[:2])
        e = np.r_[meas, meas - prev] - t
        u = q(PD @ e)
        if override:
            u = signal.apply(k, [u])[0]
        rows.append([meas[0], meas[1], u])
        prev = meas
        x = A @ x + B * u
    meta = {"dt": 0.005, "inputs": ["dac"], "positions": ["motor", "load"],
            "target": list(target)}
    return TestLog(["motor", "load", "dac"], rows, meta)


def rel(a, b):
    return float(np.linalg.norm(np.asarray(a) - b) / np.linalg.norm(b))


def settled_step(Acl, e0, *, tol=0.5, steps=400):
    """First step after which every error stays below ``tol`` counts, or None."""
    E = [np.asarray(e0, float)]
    for _ in range(steps):
        E.append(Acl @ E[-1])
    big = np.flatnonzero(np.max(np.abs(E), axis=1) >= tol)
    k = 0 if big.size == 0 else int(big[-1]) + 1
    return k if k < steps else None


@pytest.fixture(scope="module")
def paper_run():
    return experiment_run()


@pytest.fixture(scope="module")
def paper_fit(paper_run):
    return identify(paper_run)


# ---------------------------------------------------------------- the paper's experiment
def test_experiment_pd_sign_is_stable():
    Acl = EXPERIMENT.A + EXPERIMENT.B @ PD[None, :]
    assert max(abs(np.linalg.eigvals(Acl))) < 0.99


def test_experiment_eigenvalues(paper_fit):
    true = EXPERIMENT.eigenvalues()
    fit = paper_fit.eigenvalues
    belt_true = true[np.argmax(true.imag)]
    belt_fit = fit[np.argmax(fit.imag)]
    assert abs(belt_fit - belt_true) / abs(belt_true) < 0.01
    assert abs(belt_fit.conjugate() - fit[np.argmin(fit.imag)]) < 1e-12  # a conjugate pair
    for lam in true:  # every eigenvalue within 2%
        assert np.min(np.abs(fit - lam)) / abs(lam) < 0.02
    # the states as the experiment had them: 41 samples, 40 states, 39 transitions
    assert paper_fit.samples == 39 and paper_fit.runs == 1
    assert paper_fit.model.states == ("motor", "load", "motor_diff", "load_diff")


def test_experiment_difference_rows_are_exact(paper_fit):
    A, B = paper_fit.A, paper_fit.B
    np.testing.assert_array_equal(A[2], A[0] - [1, 0, 0, 0])
    np.testing.assert_array_equal(A[3], A[1] - [0, 1, 0, 0])
    np.testing.assert_array_equal(B[2], B[0])
    np.testing.assert_array_equal(paper_fit.residual_rms[2:], paper_fit.residual_rms[:2])


def test_experiment_fit_gain_settles_true_model_without_quantization():
    """With exact measurements the fitted model's deadbeat gain settles the true model
    (not in 4 steps: the experiment model is not exactly a differenced-state model, its
    b3 differs from b1 by the rounding of the printed A)."""
    from deadbeat.synthesis import deadbeat_gain

    res = identify(experiment_run(quantize=False))
    G = deadbeat_gain(res.A, res.B).G
    Acl = EXPERIMENT.A + EXPERIMENT.B @ G
    assert max(abs(np.linalg.eigvals(Acl))) < 0.6
    k = settled_step(Acl, [-30, -10, 0, 0])
    assert k is not None and k <= 40


def test_black_box_of_the_papers_run_does_not_settle_the_true_model(paper_fit):
    """The finding of issue 3, kept as a measurement (it was a strict xfail of the test
    below): from 41 whole-count samples the load row is known only to ~18% (A[1,0] =
    0.00184 +/- 0.00032, b2 = -0.00065 +/- 0.00013), while the deadbeat gain (load gains
    ~1e4) needs ~1%; the fit's gain gives the true loop spectral radius 1.41 here, < 1 for
    12-17% of random initial states and for 6% of draws from the estimate's own LS
    distribution. The fit's own covariance says how little it knows that row."""
    from deadbeat.synthesis import deadbeat_gain

    G = deadbeat_gain(paper_fit.A, paper_fit.B).G
    Acl = EXPERIMENT.A + EXPERIMENT.B @ G
    assert max(abs(np.linalg.eigvals(Acl))) == pytest.approx(1.41, abs=0.02)
    assert settled_step(Acl, [-30, -10, 0, 0]) is None
    se = np.sqrt(np.diag(paper_fit.covariance)).reshape(2, 5)  # [fitted row, coefficient]
    assert se[1, 0] / abs(paper_fit.A[1, 0]) == pytest.approx(0.18, abs=0.03)
    assert se[1, 4] / abs(paper_fit.B[1, 0]) == pytest.approx(0.2, abs=0.04)


def test_experiment_fit_gain_settles_true_model(tmp_path):
    """The acceptance line the black-box fit above misses, met by the grey-box path (issue
    18, item 3): a designed 2 s run on the simulated rig, the rig joint's energy model
    fitted to it (five physical parameters, not 20 numbers), and the deadbeat gain of that
    model on the rig's true linear model settles a 30/10-count error."""
    import math

    from deadbeat.hardware import SimRig, load_simrig_config, test_run
    from deadbeat.models import ContinuousModel, identify_greybox
    from deadbeat.synthesis import deadbeat_gain

    rig = load_simrig_config()
    with SimRig(rig) as sim:
        run = test_run(sim, tmp_path / "designed.csv", excitation="prbs", assess=False)
    fit = identify_greybox(run.path, "rig-joint", free="k,c,J2,b1,b2", offset=True)
    true = ContinuousModel(*rig.linear_model()).discretize(fit.physical.dt)
    rad = rig.encoder_sign * 2 * math.pi / rig.counts_per_rev  # the file is in counts
    K = deadbeat_gain(fit.physical.A, fit.physical.B).G / rad
    Acl = true.A + true.B @ K
    assert max(abs(np.linalg.eigvals(Acl))) < 0.5
    k = settled_step(Acl, np.array([-30, 0, -10, 0]) * rad, tol=0.5 * abs(rad))
    assert k is not None and k <= 40


def test_pd_only_run_is_the_excitation_error():
    log = experiment_run(override=False)
    with pytest.raises(IdentificationError, match=r"not enough excitation: input 'dac'") as info:
        identify(log)
    msg = str(info.value)
    assert "PD" in msg and "override the controller" in msg and "+448 counts for 6 steps" in msg
    # in error coordinates the PD law is exactly linear in the state: the same error
    with pytest.raises(IdentificationError, match="override the controller"):
        identify(log, target="log")


def test_excitation_measure(paper_fit):
    # six override steps in forty leave most of the input unexplained by the state
    assert paper_fit.excitation.shape == (1,)
    assert 0.3 < paper_fit.excitation[0] <= 1.0


# ---------------------------------------------------------------- spurious points
SPURIOUS_CASES = {
    # row, column, offset: two encoder glitches of the paper's "clearly spurious" kind
    "load and motor glitches": [(12, "load", 700.0), (25, "motor", -3000.0)],
    "glitch and DAC spike": [(12, "motor", 500.0), (25, "dac", 2000.0)],
    "adjacent rows": [(12, "motor", 500.0), (13, "load", -300.0)],
}


@pytest.mark.parametrize("case", sorted(SPURIOUS_CASES))
def test_robust_mode_finds_exactly_the_spurious_rows(paper_run, paper_fit, case):
    data = paper_run.data.copy()
    for row, col, offset in SPURIOUS_CASES[case]:
        data[row, paper_run.index(col)] += offset
    bad = TestLog(paper_run.columns, data, paper_run.meta)
    robust = identify(bad, robust=True)
    plain = identify(bad)
    rows = sorted(r for r, _, _ in SPURIOUS_CASES[case])
    assert robust.outliers == tuple(rows)
    for (row, col, offset), found in zip(sorted(SPURIOUS_CASES[case]), robust.spurious,
                                         strict=True):
        assert (found.row, found.column) == (row, col)
        assert found.error == pytest.approx(offset, rel=0.05)
    # the robust estimate is within 1% of the clean one; the plain fit is far off
    assert rel(robust.A, paper_fit.A) < 0.01
    assert rel(robust.B, paper_fit.B) < 0.01
    assert rel(plain.A, paper_fit.A) > 0.5  # 0.94 to 1.40 in these cases
    assert max(abs(plain.eigenvalues)) > 1.2 or min(abs(plain.eigenvalues)) < 0.7
    assert plain.outliers == ()


def test_robust_mode_leaves_clean_data_unchanged(paper_run, paper_fit):
    res = identify(paper_run, robust=True)
    assert res.outliers == () and res.spurious == ()
    np.testing.assert_array_equal(res.A, paper_fit.A)
    np.testing.assert_array_equal(res.B, paper_fit.B)


def test_robust_mode_states_columns_and_runs():
    rng = np.random.default_rng(5)
    true = DiscreteModel([[0.9, 0.2], [-0.3, 0.8]], [[0.1], [0.5]], 0.1)
    runs = []
    for _ in range(2):
        U = rng.normal(size=(60, 1))
        X = true.simulate([0, 0], U) + 1e-3 * rng.normal(size=(61, 2))
        runs.append((X, U))
    runs[1][0][30, 1] += 5.0  # row 61 + 30 of the stacked rows
    res = identify(runs, dt=0.1, robust=True)
    assert res.outliers == (91,)
    assert res.spurious[0].column == "x2" and res.spurious[0].error == pytest.approx(5, rel=0.01)
    np.testing.assert_allclose(res.A, true.A, atol=5e-3)


# ---------------------------------------------------------------- rigid-body eigenvalue
def test_unit_eigenvalue_on_the_paper_run(paper_run, paper_fit):
    res = identify(paper_run, unit_eigenvalue=True)
    assert np.min(np.abs(res.eigenvalues - 1.0)) < 1e-12
    assert np.min(np.abs(np.linalg.eigvals(res.A) - 1.0)) < 1e-12  # a simple eigenvalue here
    v = res.eigenvector
    np.testing.assert_allclose(res.A @ v, v, atol=1e-12)
    assert v[2] == 0 and v[3] == 0  # constant positions: no differences
    # structural rows still exact
    np.testing.assert_array_equal(res.A[2], res.A[0] - [1, 0, 0, 0])
    np.testing.assert_array_equal(res.B[2], res.B[0])
    # residual within 5% of the unconstrained fit, which is reported beside it
    assert np.all(res.residual_rms <= 1.05 * res.unconstrained_residual_rms)
    assert np.all(res.residual_rms >= res.unconstrained_residual_rms * (1 - 1e-12))
    np.testing.assert_array_equal(res.unconstrained.A, paper_fit.A)
    np.testing.assert_allclose(res.unconstrained_residual_rms, paper_fit.residual_rms)


def test_unit_eigenvalue_residual_is_the_constrained_least_squares():
    """The closed-form constrained fit beats every other model with A v = v."""
    rng = np.random.default_rng(2)
    true = DiscreteModel([[1.0, 0.1], [0.0, 0.95]], [[0.0], [0.1]], 0.1)  # A e1 = e1
    U = rng.normal(size=(80, 1))
    X = true.simulate([0, 0], U) + 1e-2 * rng.normal(size=(81, 2))
    res = identify((X, U), dt=0.1, unit_eigenvalue=[1.0, 0.0])
    np.testing.assert_allclose(res.A[:, 0], [1.0, 0.0], atol=1e-14)
    Z, Y = np.c_[X[:-1], U], X[1:]

    def sse(A, B):
        return np.sum((Y - Z @ np.r_[A.T, B.T]) ** 2, axis=0)

    best = sse(res.A, res.B)
    np.testing.assert_allclose(np.sqrt(best / 80), res.residual_rms, rtol=1e-10)
    for _ in range(20):  # perturb only the free entries (column 0 of A is fixed)
        dA = np.c_[np.zeros(2), 1e-3 * rng.normal(size=2)]
        assert np.all(sse(res.A + dA, res.B + 1e-3 * rng.normal(size=(2, 1))) > best)


def test_unit_eigenvalue_finds_the_belt_drive_rigid_body():
    """On a plant with a true rigid-body mode the derived eigenvector is the belt ratio."""
    plant = load_model("belt-drive")  # states theta3, theta3_dot, theta4, theta4_dot
    rng = np.random.default_rng(3)
    steps = 200
    U = prbs(steps, amplitude=5.0, hold=2, seed=1).values.copy()
    X = np.zeros((steps + 1, 4))
    for k in range(steps):
        U[k] = U[k] - 20.0 * X[k, 0] - 2.0 * X[k, 1]  # a PD keeps it near the endpoint
        X[k + 1] = plant.A @ X[k] + plant.B @ U[k]
    X += 1e-6 * np.std(X, axis=0) * rng.normal(size=X.shape)
    res = identify((X, U), dt=plant.dt, states=plant.states, unit_eigenvalue=True)
    v = res.eigenvector
    np.testing.assert_allclose(v / v[2], [2.0, 0.0, 1.0, 0.0], atol=1e-4)  # r4/r3 = 2
    np.testing.assert_allclose(res.A @ v, v, atol=1e-12)
    # the rigid body is a double, defective eigenvalue (position and velocity): eigvals
    # resolves it only to ~sqrt(eps); the result deflates the imposed 1 exactly
    assert np.min(np.abs(res.eigenvalues - 1)) < 1e-12
    assert np.min(np.abs(np.linalg.eigvals(res.A) - 1)) < 1e-7
    assert np.all(res.residual_rms <= 1.05 * res.unconstrained_residual_rms)
    # the plain fit is near the plant; the constrained one puts its eigenvalue exactly at 1
    plain_ev = res.unconstrained.eigenvalues()
    assert np.min(np.abs(plain_ev - 1)) < 1e-3
    np.testing.assert_allclose(res.A, plant.A, atol=1e-3)


def test_unit_eigenvalue_errors(paper_run):
    with pytest.raises(IdentificationError, match="difference entries must be 0"):
        identify(paper_run, unit_eigenvalue=[1, 0.3, 1, 0])
    with pytest.raises(IdentificationError, match="expected 4 finite numbers, not all 0"):
        identify(paper_run, unit_eigenvalue=[1, 0.3])


# ---------------------------------------------------------------- runs, aim point, formats
def test_runs_are_not_crossed():
    rng = np.random.default_rng(0)
    true = DiscreteModel([[0.8, 0.3], [-0.2, 0.9]], [[1.0], [0.2]], 0.05)
    runs = []
    for _ in range(3):
        U = rng.normal(size=(5, 1))
        runs.append((true.simulate(rng.normal(size=2) * 10, U), U))
    res = identify(runs, dt=0.05)  # 3 runs of 5 transitions; each alone still fits
    np.testing.assert_allclose(res.A, true.A, atol=1e-12)
    np.testing.assert_allclose(res.B, true.B, atol=1e-12)
    assert res.samples == 15 and res.runs == 3
    # as one log with a run column: the same; without it, the boundary pairs spoil the fit
    rows = [[i, *x, *u] for i, (X, U) in enumerate(runs) for x, u in
            zip(X, np.r_[U, [[np.nan]]], strict=True)]
    log = TestLog(["run", "a", "b", "u"], rows, {"dt": 0.05, "inputs": ["u"],
                                                 "states": ["a", "b"]})
    with_col = identify(log, run_column="run")
    np.testing.assert_allclose(with_col.A, res.A, atol=1e-12)
    assert with_col.samples == 15
    with pytest.raises(IdentificationError, match=r"not finite.*data row\(s\) 5, 11"):
        identify(log)  # without the run column the runs' last inputs are used: not finite
    crossed = TestLog(log.columns, np.nan_to_num(log.data), log.meta)
    assert rel(identify(crossed).A, true.A) > 0.01


def test_run_column_in_metadata_and_contiguity(tmp_path):
    path = tmp_path / "runs.csv"
    rng = np.random.default_rng(1)
    with LogWriter(path, ["run", "x", "u"], {"dt": 0.1, "inputs": ["u"], "states": ["x"],
                                             "run_column": "run"}) as w:
        for run in (0, 1, 0):
            x = 0.0
            for _ in range(6):
                u = rng.normal()
                w.append([run, x, u])
                x = 0.5 * x + u
    with pytest.raises(IdentificationError, match=r"run 0 comes back at data row 12"):
        identify(path)


def test_aim_point_both_ways_agree_when_the_target_is_a_rest_point():
    """Identify in error coordinates, or identify then apply u = G (x - x_target): the
    same model when the target is a rest point (A t = t), e.g. a rigid-body position."""
    rng = np.random.default_rng(4)
    A = np.array([[1.0, 0.1, 0.0], [0.0, 0.9, 0.05], [0.0, -0.1, 0.95]])
    true = DiscreteModel(A, [[0.0], [0.1], [0.2]], 0.1)
    U = rng.normal(size=(100, 1))
    X = true.simulate([500.0, 0, 0], U)
    absolute = identify((X, U), dt=0.1)
    error = identify((X, U), dt=0.1, target=[520.0, 0, 0])
    np.testing.assert_allclose(error.A, absolute.A, atol=1e-9)
    np.testing.assert_allclose(error.B, absolute.B, atol=1e-9)
    assert error.model.meta["coordinates"] == "error"
    assert error.model.meta["target"] == [520.0, 0, 0]
    assert absolute.model.meta["coordinates"] == "absolute"


def test_target_from_the_log_and_positions(paper_run):
    res = identify(paper_run, target="log")
    np.testing.assert_array_equal(res.target, [9000, 3000, 0, 0])
    res2 = identify(paper_run, target=[9000, 3000])
    np.testing.assert_array_equal(res2.A, res.A)
    absolute = identify(paper_run)
    assert absolute.target is None and absolute.model.meta["target"] == [9000, 3000]
    with pytest.raises(IdentificationError, match=r"target must have 2 \(one per position\)"):
        identify(paper_run, target=[1, 2, 3])


def test_log_file_with_metadata_needs_no_column_arguments(tmp_path, paper_run, paper_fit):
    path = paper_run.write(tmp_path / "run.csv")
    res = identify(path)
    np.testing.assert_array_equal(res.A, paper_fit.A)
    assert res.model.meta["source"] == str(path)
    assert res.model.meta["state_definition"].startswith("motor_diff = motor(k) - motor(k-1)")
    # the same log without metadata: name the columns
    plain = tmp_path / "plain.csv"
    plain.write_text("motor,load,dac\n" + "\n".join(",".join(f"{v:g}" for v in r)
                                                   for r in paper_run.data) + "\n")
    res2 = identify(plain, inputs=["dac"], positions="motor,load", dt=0.005)
    np.testing.assert_allclose(res2.A, paper_fit.A, rtol=1e-12)


# ---------------------------------------------------------------- diagnostics
def test_diagnostics_match_direct_computation(paper_run, paper_fit):
    P = paper_run.select(["motor", "load"])
    U = paper_run.select(["dac"])
    X = np.c_[P[1:], P[1:] - P[:-1]]
    Z = np.c_[X[:-1], U[1:-1]]
    Y = X[1:]
    theta, *_ = np.linalg.lstsq(Z / np.sqrt(np.mean(Z**2, axis=0)), Y, rcond=None)
    AB = (theta / np.sqrt(np.mean(Z**2, axis=0))[:, None]).T
    np.testing.assert_allclose(paper_fit.A, AB[:, :4], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(paper_fit.B, AB[:, 4:], rtol=1e-9)
    resid = Y - Z @ np.r_[paper_fit.A.T, paper_fit.B.T]
    np.testing.assert_allclose(paper_fit.residual_rms, np.sqrt(np.mean(resid**2, axis=0)),
                               rtol=1e-9)
    scaled = Z / np.sqrt(np.mean(Z**2, axis=0))
    np.testing.assert_allclose(paper_fit.singular_values,
                               np.linalg.svd(scaled, compute_uv=False), rtol=1e-10)
    assert paper_fit.condition == pytest.approx(np.linalg.cond(scaled), rel=1e-10)
    assert paper_fit.condition_unscaled == pytest.approx(np.linalg.cond(Z), rel=1e-8)
    assert paper_fit.rank == 5
    # scaling matters: counts and DAC units make the raw regressor 20x worse conditioned
    assert paper_fit.condition_unscaled > 10 * paper_fit.condition
    np.testing.assert_allclose(paper_fit.eigenvalues, np.linalg.eigvals(paper_fit.A)[
        np.argsort(np.linalg.eigvals(paper_fit.A))][np.argsort(np.argsort(
            paper_fit.eigenvalues))], rtol=1e-12)


def test_free_run_fit(paper_run, paper_fit):
    (data, sim), = paper_fit.free_run()
    assert data.shape == sim.shape == (40, 4)
    np.testing.assert_array_equal(sim[0], data[0])  # from the run's second sample
    expect = np.sqrt(np.mean((sim - data) ** 2, axis=0)) / np.std(data, axis=0)
    np.testing.assert_allclose(paper_fit.fit, expect, rtol=1e-12)
    assert np.all(paper_fit.fit < 0.05)  # Figs. 4-7: the free run follows the data


def test_summary_keys(paper_fit):
    s = paper_fit.summary()
    for key in "states inputs dt A B residual_rms rank condition outliers eigenvalues".split():
        assert key in s


# ---------------------------------------------------------------- bad data
def _log(rows, **meta):
    base = {"dt": 0.1, "inputs": ["u"], "states": ["x", "y"]}
    base.update(meta)
    return TestLog(["x", "y", "u"], rows, base, source="t.csv")


def _good_rows(n=12, seed=0):
    rng = np.random.default_rng(seed)
    true = DiscreteModel([[0.9, 0.1], [0.0, 0.8]], [[0.0], [1.0]], 0.1)
    U = rng.normal(size=(n - 1, 1))
    X = true.simulate([1, 0], U)
    return np.c_[X, np.r_[U, [[0.0]]]]


@pytest.mark.parametrize(
    "mutate, kwargs, match",
    [
        (lambda d: d[:3], {}, r"t\.csv: too short: 2 states and 1 input\(s\) need at least 3 "
                              r"transitions .* got 2"),
        (lambda d: _set(d, [(4, 0, np.nan), (7, 2, np.inf)]), {},
         r"not finite .* data row\(s\) 4, 7 \(column\(s\) u, x\)"),
        (lambda d: _set(d, [(i, 1, 2.5) for i in range(12)]), {},
         r"constant column\(s\) 'y' \(= 2\.5\)"),
        (lambda d: np.c_[d[:, 0], d[:, 0], d[:, 2]], {},
         r"rank 2 < 3 .* states are linearly dependent"),
        (lambda d: d, {"dt": None}, r"sample time is not known"),
        (lambda d: d, {"inputs": None}, r"which columns are the inputs"),
        (lambda d: d, {"states": None}, r"which columns are the states"),
        (lambda d: d, {"positions": ["x"]}, r"name both 'positions' and 'states'"),
    ],
)
def test_bad_data_errors(mutate, kwargs, match):
    meta = {k: v for k, v in kwargs.items() if v is not None}
    base = {"dt": 0.1, "inputs": ["u"], "states": ["x", "y"], **meta}
    for key, value in kwargs.items():
        if value is None:
            base.pop(key)
    log = TestLog(["x", "y", "u"], mutate(_good_rows()), base, source="t.csv")
    with pytest.raises(IdentificationError, match=match):
        identify(log)


def _set(d, cells):
    d = d.copy()
    for r, c, v in cells:
        d[r, c] = v
    return d


def test_last_input_of_a_run_may_be_missing():
    d = _good_rows()
    d[-1, 2] = np.nan  # the command after the last sample is never used
    res = identify(_log(d))
    assert res.samples == 11


def test_argument_errors():
    d = _good_rows()
    with pytest.raises(IdentificationError, match="positions .* or states .* not both"):
        identify(_log(d), positions=["x"], states=["y"])
    with pytest.raises(IdentificationError, match=r"t\.csv: no column named 'z'"):
        identify(_log(d), states=["x", "z"])
    with pytest.raises(IdentificationError, match="named as state and input"):
        identify(_log(d), states=["x", "u"])
    with pytest.raises(IdentificationError, match="U must have one row per sample"):
        identify((d[:, :2], d[:5, 2:]), dt=0.1)
    with pytest.raises(IdentificationError, match="dt must be a positive number"):
        identify((d[:, :2], d[:, 2:]), dt=-1)
    with pytest.raises(TypeError):
        identify(_log(d), robustness=True)  # unknown keywords are refused


# ---------------------------------------------------------------- test signals
def test_step_override_is_the_papers():
    s = step_override(41)
    assert s.steps == 41 and s.m == 1
    assert s.active.tolist() == [True] * 6 + [False] * 35
    assert s.values[:6, 0].tolist() == [448.0] * 6
    assert s.apply(5, [-4500]).tolist() == [448.0]
    assert s.apply(6, [-4500]).tolist() == [-4500.0]
    assert s.apply(100, [7]).tolist() == [7.0]
    s2 = step_override(20, level=[1, -2], duration=3, start=4)
    assert s2.active.nonzero()[0].tolist() == [4, 5, 6] and s2.values[5].tolist() == [1, -2]
    assert s2.to_meta()["active_steps"] == [4, 7]


def test_prbs_is_a_maximum_length_sequence():
    s = prbs(63, amplitude=3.0, offset=1.0, nbits=6)
    v = s.values[:, 0]
    assert set(np.unique(v)) == {-2.0, 4.0}
    bits = (v - 1.0) / 3.0
    assert bits.sum() == 1  # one more +1 than -1 over a period
    # two-valued periodic autocorrelation: N at lag 0, -1 at every other lag
    ac = [np.dot(bits, np.roll(bits, k)) for k in range(63)]
    assert ac[0] == 63 and set(ac[1:]) == {-1.0}
    held = prbs(40, hold=4, nbits=5)
    assert np.all(held.values[::4] == held.values[3::4])
    two = prbs(100, inputs=2, nbits=7)
    corr = np.corrcoef(two.values.T)[0, 1]
    assert abs(corr) < 0.25
    window = prbs(30, start=10, duration=5)
    assert window.active.nonzero()[0].tolist() == [10, 11, 12, 13, 14]
    assert not np.array_equal(prbs(50, seed=1).values, prbs(50, seed=2).values)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: step_override(41, duration=6.5), "duration must be a whole number"),
        (lambda: step_override(5, duration=6), r"must fit in 5 steps"),
        (lambda: step_override(0), "steps must be at least 1"),
        (lambda: step_override(10, level=np.nan), "level must be finite"),
        (lambda: prbs(10, nbits=40), "nbits must be at most 32"),
        (lambda: prbs(10, amplitude=[1, 2]), r"one number or 1 \(one per input\)"),
        (lambda: prbs(10, hold=0), "hold must be at least 1"),
    ],
)
def test_signal_errors(call, match):
    with pytest.raises(IdentificationError, match=match):
        call()


def test_prbs_excites_what_the_pd_hides():
    """The same PD run with a PRBS override instead of the step: identifiable."""
    A, B = EXPERIMENT.A, EXPERIMENT.B.ravel()
    sig = prbs(41, amplitude=448.0, duration=8)
    x = np.array([0.0, 0, 20, 6.7])
    prev = np.round(x[:2] - x[2:])
    rows = []
    for k in range(41):
        meas = np.round(x[:2])
        e = np.r_[meas, meas - prev] - [9000, 3000, 0, 0]
        u = sig.apply(k, [np.round(PD @ e)])[0]
        rows.append([*meas, u])
        prev = meas
        x = A @ x + B * u
    res = identify(TestLog(["motor", "load", "dac"], rows,
                           {"dt": 0.005, "inputs": ["dac"], "positions": ["motor", "load"]}))
    true = EXPERIMENT.eigenvalues()
    for lam in true:
        assert np.min(np.abs(res.eigenvalues - lam)) / abs(lam) < 0.02


# ---------------------------------------------------------------- properties
@st.composite
def systems(draw):
    n = draw(st.integers(1, 4))
    m = draw(st.integers(1, 2))
    marginal = draw(st.booleans())
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    # eigenvalues: real or conjugate pairs inside the unit disc; one on the circle if marginal
    lams = []
    while len(lams) < n:
        if n - len(lams) >= 2 and rng.random() < 0.5:
            r, w = rng.uniform(0.2, 0.95), rng.uniform(0.1, 3.0)
            lams += [r * np.exp(1j * w), r * np.exp(-1j * w)]
        else:
            lams.append(complex(rng.uniform(-0.95, 0.95)))
    if marginal:
        lams[-1] = 1.0 if lams[-1].imag == 0 else lams[-1]
        if lams[-1].imag != 0:
            lams[-2:] = [np.exp(1j * 0.7), np.exp(-1j * 0.7)]
    D = np.zeros((n, n))
    i = 0
    while i < n:  # real block-diagonal form
        lam = lams[i]
        if lam.imag != 0:
            D[i:i + 2, i:i + 2] = [[lam.real, lam.imag], [-lam.imag, lam.real]]
            i += 2
        else:
            D[i, i] = lam.real
            i += 1
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    T = Q @ np.diag(rng.uniform(1, 3, n))
    A = T @ D @ np.linalg.inv(T)
    B = rng.normal(size=(n, m))
    return A, B, rng


@settings(max_examples=40, deadline=None)
@given(systems(), st.sampled_from([0.0, 1e-3, 1e-1]))
def test_random_systems_recovered_to_noise_level(system, sigma):
    A, B, rng = system
    n, m = B.shape
    N = 40 * (n + m)
    U = rng.normal(size=(N, m))  # rich input
    X = np.zeros((N + 1, n))
    X[0] = rng.normal(size=n)
    W = sigma * rng.normal(size=(N, n))
    for k in range(N):
        X[k + 1] = A @ X[k] + B @ U[k] + W[k]
    res = identify((X, U), dt=1.0)
    Z = np.c_[X[:-1], U]
    est = np.c_[res.A, res.B]
    true = np.c_[A, B]
    if sigma == 0:
        np.testing.assert_allclose(est, true, atol=1e-9 * max(1, np.abs(true).max()))
        return
    # each entry within 6 standard errors of the least-squares estimate
    se = sigma * np.sqrt(np.diag(np.linalg.inv(Z.T @ Z)))
    assert np.all(np.abs(est - true) <= 6 * se[None, :] + 1e-12)
    assert np.all(res.residual_rms < 1.5 * sigma)


# ---------------------------------------------------------------- numerics and large logs
@pytest.mark.parametrize("kappa", [1e1, 1e3, 1e5, 1e7])
def test_least_squares_matches_lstsq_on_either_path(kappa):
    from deadbeat.models._identify_lsq import GRAM_COND_LIMIT

    """Below GRAM_COND_LIMIT the Gram/Cholesky path with one correction, above it
    Householder QR: both as accurate as LAPACK's lstsq on the scaled regressor."""
    rng = np.random.default_rng(int(np.log10(kappa)))
    N, n, m = 500, 3, 1
    Q, _ = np.linalg.qr(rng.normal(size=(N, n + m)))
    V, _ = np.linalg.qr(rng.normal(size=(n, n)))
    # the states nearly dependent (condition ~kappa); the input independent of them
    states = Q[:, :n] @ np.diag(np.logspace(0, -np.log10(kappa), n)) @ V.T
    Z = np.c_[states, Q[:, n:]] * np.sqrt(N)
    Z *= [1e4, 1.0, 1e-2, 1e3]  # badly scaled columns, as counts and DAC units are
    theta = rng.normal(size=(n + m, n))
    Y = Z @ theta + 1e-9 * rng.normal(size=(N, n))
    # each equation its own two-sample run: x(0) = Z[k, :n], u(0) = Z[k, n:], x(1) = Y[k]
    res = identify([(np.vstack([Z[k, :n], Y[k]]), Z[k:k + 1, n:]) for k in range(N)], dt=1.0)
    s = np.sqrt(np.mean(Z**2, axis=0))
    cond = np.linalg.cond(Z / s)
    assert res.condition == pytest.approx(cond, rel=1e-6)
    assert (cond > GRAM_COND_LIMIT) == (kappa > 1e4)  # both paths are exercised
    ref = np.linalg.lstsq(Z / s, Y, rcond=None)[0] / s[:, None]
    err = np.abs((np.c_[res.A, res.B] - ref.T) * s).max() / np.abs(ref.T * s).max()
    assert err < 1e-15 * cond + 1e-14


def test_robust_mode_on_a_large_log():
    """Above LTS_SAMPLE equations the robust start runs on a subsample; every sample is
    still judged, and the glitches are found exactly."""
    from deadbeat.models._identify_robust import LTS_SAMPLE

    rng = np.random.default_rng(11)
    true = DiscreteModel([[0.95, 0.1], [-0.1, 0.9]], [[0.0], [0.3]], 0.01)
    N = 50 * LTS_SAMPLE
    U = rng.normal(size=(N, 1))
    X = np.zeros((N + 1, 2))
    for k in range(N):
        X[k + 1] = true.A @ X[k] + true.B @ U[k]
    X += 1e-3 * rng.normal(size=X.shape)
    rows = sorted(rng.choice(np.arange(5, N - 5), 5, replace=False).tolist())
    X[rows, 0] += 0.5  # 500 noise sigmas
    res = identify((X, U), dt=0.01, robust=True)
    assert list(res.outliers) == rows
    np.testing.assert_allclose(res.A, true.A, atol=1e-4)


# ---------------------------------------------------------------- the nonlinear two-link robot
@pytest.fixture(scope="module")
def two_link_run():
    """Fig. 3's manoeuvre on the nonlinear two-link belt robot (casadi simulation).

    A bang-bang torque pair (7 samples up, 7 down, ~0.5 s) moves the links by 0.25 and
    0.3 rad onto the endpoint, sized on the linear model and run on the nonlinear one,
    which leaves the belts vibrating; then the terminal-phase test run: 80 samples of a
    PRBS torque (0.5 and 0.4 N m) over a light PD that keeps the arm at the endpoint.
    """
    from deadbeat.models import library_path, load_energy_model

    mech = load_energy_model(library_path("two-link-belt"))
    dt = mech.default_dt
    lin = mech.to_discrete(dt)
    xs, us = mech.equilibrium_state, mech.holding_input
    delta = np.array([0.25, 0.3])

    def bang(T):
        return np.r_[np.tile(T, (7, 1)), np.tile(-np.asarray(T), (7, 1))]

    unit = np.array([lin.simulate(np.zeros(8), bang(e))[-1, [2, 6]] for e in np.eye(2)]).T
    T = np.linalg.solve(unit, delta)
    assert np.all(np.abs(T) <= mech.limits)  # within the torque limits
    start = xs.copy()
    start[[0, 2, 4, 6]] -= [2 * delta[0], delta[0], 2 * delta[1], delta[1]]  # belts unstretched
    Xm = mech.simulate(start, bang(T) + us, dt)
    step = mech.step_function(dt)
    sig = prbs(80, amplitude=[0.5, 0.4], inputs=2, seed=4).values
    x = Xm[-1].copy()
    X, U = [x], []
    for k in range(80):
        e = x - xs
        u = us + sig[k] - 20.0 * e[[0, 4]] - 4.0 * e[[1, 5]]
        U.append(u)
        x = np.asarray(step(x, u)).ravel()
        X.append(x)
    return mech, lin, Xm, np.array(X), np.array(U)


def test_two_link_identification_matches_the_linearization(two_link_run):
    mech, lin, _, X, U = two_link_run
    xs = mech.equilibrium_state
    assert np.abs(X - xs)[:, 0::2].max() < 0.05  # the data stay near the endpoint
    res = identify((X, U - mech.holding_input), dt=mech.default_dt, states=mech.state_names,
                   target=xs)
    # one-step prediction residual small against each state's range
    assert np.all(res.residual_rms < 1e-3 * np.ptp(X, axis=0))
    # close to the analytic linearization at the endpoint
    assert rel(res.A, lin.A) < 0.01
    assert rel(res.B, lin.B) < 0.01
    for lam in lin.eigenvalues():
        assert np.min(np.abs(res.eigenvalues - lam)) < 0.01


def test_two_link_deadbeat_from_the_fit_kills_the_vibration(two_link_run):
    """Fig. 3's second simulation: the fit's deadbeat gain switched on after the manoeuvre,
    on the nonlinear robot (not saturated)."""
    from deadbeat.synthesis import deadbeat_gain

    mech, _, Xm, X, U = two_link_run
    xs, us = mech.equilibrium_state, mech.holding_input
    res = identify((X, U - us), dt=mech.default_dt, states=mech.state_names, target=xs)
    G = deadbeat_gain(res.A, res.B).G
    step = mech.step_function(mech.default_dt)
    x = Xm[-1].copy()
    errors = [np.abs(x - xs).max()]
    for _ in range(8):
        x = np.asarray(step(x, us + G @ (x - xs))).ravel()
        errors.append(np.abs(x - xs).max())
    assert errors[-1] < 1e-3 * errors[0]


def test_free_run_of_long_logs():
    from deadbeat._linear import simulate

    rng = np.random.default_rng(8)
    stable = DiscreteModel(EXPERIMENT.A * 0.97, EXPERIMENT.B, 0.005)
    U = 100 * rng.normal(size=(3000, 1))
    for model in (stable, EXPERIMENT):  # modal recursion (fast path) vs the plain loop
        ref = model.simulate(np.ones(4), U)
        np.testing.assert_allclose(simulate(model.A, model.B, np.ones(4), U), ref, rtol=0,
                                   atol=1e-10 * np.abs(ref).max())
    # the fit of a long log uses it: free-run error of the stable model on its own data
    X = stable.simulate(np.zeros(4), U)
    res = identify((X + 1e-3 * rng.normal(size=X.shape), U), dt=0.005)
    assert np.all(res.fit < 0.01)


@settings(max_examples=25, deadline=None)
@given(systems(), st.integers(1, 4))
def test_robust_mode_finds_random_glitches(system, k):
    """Random systems, rich input, small noise, k state glitches of a few signal sizes at
    random interior rows (adjacent ones included): exactly those rows."""
    A, B, rng = system
    n, m = B.shape
    N = 60 * (n + m)
    U = rng.normal(size=(N, m))
    X = np.zeros((N + 1, n))
    X[0] = rng.normal(size=n)
    for i in range(N):
        X[i + 1] = A @ X[i] + B @ U[i] + 1e-3 * rng.normal(size=n)
    rows = np.sort(rng.choice(np.arange(3, N - 3), k, replace=False))
    size = 2 * np.std(X, axis=0).max() + 1
    for r in rows:
        X[r, rng.integers(0, n)] += size * rng.choice([-1, 1])
    res = identify((X, U), dt=1.0, robust=True)
    assert list(res.outliers) == rows.tolist()
    assert res.samples == N  # every equation kept: the spurious samples are repaired


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 2), st.integers(1, 2), st.integers(0, 2**32 - 1), st.integers(1, 4))
def test_robust_mode_finds_random_position_glitches(npos, m, seed, k):
    """The same with measured positions and differenced states (a glitch spoils three
    equations)."""
    rng = np.random.default_rng(seed)
    n = 2 * npos
    while True:  # a random stable model with the structure of differenced states
        Ap = np.c_[np.eye(npos) + 0.1 * rng.normal(size=(npos, npos)),
                   0.9 * np.eye(npos) + 0.1 * rng.normal(size=(npos, npos))]
        A = np.r_[Ap, Ap - np.c_[np.eye(npos), np.zeros((npos, npos))]]
        if max(abs(np.linalg.eigvals(A))) < 0.98:
            break
    bp = rng.normal(size=(npos, m))
    while np.linalg.svd(bp, compute_uv=False).min() < 0.1:
        # an input that barely moves the positions leaves them below the 1e-3 measurement
        # noise, and no method recovers A from that (seed 104 drew b = 5e-4)
        bp = rng.normal(size=(npos, m))
    B = np.r_[bp, bp]
    N = 80 * (n + m)
    U = rng.normal(size=(N, m))
    x = np.zeros(n)
    P = [x[:npos].copy()]
    for i in range(N):
        x = A @ x + B @ U[i]
        P.append(x[:npos].copy())
    P = np.array(P) + 1e-3 * rng.normal(size=(N + 1, npos))
    rows = np.sort(rng.choice(np.arange(3, N - 3), k, replace=False))
    size = 2 * np.std(P, axis=0).max() + 1
    for r in rows:
        P[r, rng.integers(0, npos)] += size * rng.choice([-1, 1])
    res = identify((P, U), dt=1.0, positions=[f"p{i}" for i in range(npos)], robust=True)
    assert list(res.outliers) == rows.tolist()
    np.testing.assert_allclose(res.A, A, atol=0.05)
